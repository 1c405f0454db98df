# The two commands: `make train` (the main job) and `make test`. Both install into .venv.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export JAX_PLATFORMS ?= cpu
# XLA's CPU runtime allocates each program's temporaries afresh on every call (hundreds of MB
# for a train step), and glibc maps them with 4 KiB pages: a stage-II step of the main job
# took ~37,000 page faults, ~18 % of its CPU time in the kernel. Transparent huge pages for
# malloc's mappings cut the faults ~80x; the computed numbers are unchanged. Ignored where
# glibc < 2.35 or the kernel has no transparent huge pages.
export GLIBC_TUNABLES ?= glibc.malloc.hugetlb=1

.PHONY: install test lint train clean

$(PY):
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need $(PYTHON) on PATH (or make PYTHON=python3)"; exit 1; }
	$(PYTHON) -m venv $(VENV)

# uv resolves and installs the same versions as pip in ~10 s instead of ~45 s on a 2-core
# machine; pip is the fallback wherever uv cannot be installed or fails.
$(STAMP): $(PY) pyproject.toml
	@{ $(PY) -m pip install --quiet uv && $(VENV)/bin/uv pip install --python $(PY) -e '.[dev]'; } \
		|| { echo "uv unavailable or failed: installing with pip"; \
		     $(PY) -m pip install --upgrade pip && $(PY) -m pip install -e '.[dev]'; }
	@touch $(STAMP)

install: $(STAMP)

lint: $(STAMP)
	$(VENV)/bin/ruff check cfjax experiments tests benchmarks notebooks
	$(VENV)/bin/ruff format --check cfjax experiments tests benchmarks notebooks

# The suite is compile-bound and mostly single-threaded: two xdist workers, one test file
# each at a time (module fixtures and jit caches stay in one process; tests/conftest.py puts
# the longest files first). The multidevice tests need 8 fake devices in their own process.
test: $(STAMP)
	$(MAKE) lint
	JAX_PLATFORMS=cpu JAX_NUMPY_RANK_PROMOTION=raise $(PY) -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder
	JAX_PLATFORMS=cpu JAX_NUMPY_RANK_PROMOTION=raise XLA_FLAGS=--xla_force_host_platform_device_count=8 \
		$(PY) -m pytest -q -m multidevice

train: $(STAMP)
	JAX_PLATFORMS=cpu $(PY) -m experiments.main

clean:
	rm -rf $(VENV) .pytest_cache
