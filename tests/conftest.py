"""Shared test helpers. Fixtures from the official code live in ../shared/fixtures."""

from __future__ import annotations

import os
import pathlib
import shutil
import tempfile

import numpy as np
import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]


def _fixture_root() -> pathlib.Path:
    """$CFJAX_FIXTURES, else ../shared/fixtures next to the checkout, else /work/shared."""
    candidates = [os.environ.get("CFJAX_FIXTURES"), REPO.parent / "shared" / "fixtures"]
    candidates.append("/work/shared/fixtures")
    for c in candidates:
        if c and pathlib.Path(c).is_dir():
            return pathlib.Path(c)
    return REPO.parent / "shared" / "fixtures"


FIXTURES = _fixture_root()


def load_fixture(relpath: str) -> dict[str, np.ndarray]:
    """Load an official-code fixture; skip (with the path) when the folder is absent."""
    path = FIXTURES / relpath
    if not path.exists():
        pytest.skip(f"fixture {path} not available")
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


@pytest.fixture
def x64():
    """Run a test in float64 (parity and finite-difference checks)."""
    import jax

    with jax.enable_x64(True):
        yield


# Implicit rank promotion ((B, T) + (T,) broadcast by prepending axes) hides shape bugs, so
# the suite runs with it as an error. The variable is set here, before any test imports JAX,
# so that worker processes (real-model workers, notebook kernels, CLI runs) inherit it; the
# fixture also holds this process to it even if a plugin imported JAX first.
os.environ.setdefault("JAX_NUMPY_RANK_PROMOTION", "raise")


# One persistent XLA compilation cache for the whole session, in a temporary folder: the
# xdist workers and every process they start (CLI runs, training workers, notebook kernels)
# inherit the variable, so a program one process compiled (same program, shapes and XLA
# flags) is loaded by the next instead of compiled again. Set here, at import, so that it
# is in the environment before any JAX is imported and before xdist starts its workers; the
# process that made the folder removes it at the end. An explicit JAX_COMPILATION_CACHE_DIR
# is kept (and not removed).
_SESSION_CACHE = None
if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
    _SESSION_CACHE = tempfile.mkdtemp(prefix="cfjax-test-xla-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _SESSION_CACHE


# XLA flags of every test process. The suite is compile-bound (the tiny train step's XLA
# compile took ~55 s at XLA's defaults on a 2-core host), and XLA's CPU backend compiles its
# fused loops about 1.6x faster with the older elemental emitters than with the MLIR fusion
# emitters (37 s against 55-67 s for that step). They keep the float semantics: the PDM
# score's bitwise tests (culls against testing everything, edge tests against numpy's
# rounding) pass under them. LLVM at -O0 (`--xla_backend_optimization_level=0`), which cut
# the compile to 13 s together with them, does not: it flips edge tests against numpy's
# rounding and moves EP by one ulp between two culling settings; only the processes that the
# training, notebook and benchmark tests start, which compare runs with runs of the same
# flags, add it. CFJAX_TEST_XLA_FLAGS overrides these flags ("" runs the suite at XLA's
# defaults). They are appended to XLA_FLAGS here, at import, so that xdist workers and every
# process a test starts inherit them; a jaxlib that no longer knows a flag would abort every
# process, so they are tried once in a subprocess first and dropped with a warning if that
# fails.
FAST_COMPILE_FLAGS = "--xla_cpu_use_fusion_emitters=false"


def _apply_test_xla_flags() -> str:
    import subprocess
    import sys
    import warnings

    if os.environ.get("_CFJAX_TEST_XLA_FLAGS_DONE"):  # a worker: the controller did it
        return os.environ.get("XLA_FLAGS", "")
    os.environ["_CFJAX_TEST_XLA_FLAGS_DONE"] = "1"
    wanted = os.environ.get("CFJAX_TEST_XLA_FLAGS", FAST_COMPILE_FLAGS).split()
    have = os.environ.get("XLA_FLAGS", "").split()
    new = [f for f in wanted if f not in have]
    if not new:
        return " ".join(have)
    merged = " ".join(have + new)
    probe = "import jax.numpy as jnp; jnp.ones(2).sum().block_until_ready()"
    env = dict(os.environ, XLA_FLAGS=merged, JAX_PLATFORMS="cpu")
    try:
        ok = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True,
                            timeout=300).returncode == 0  # fmt: skip
    except subprocess.TimeoutExpired:
        ok = True  # a busy machine, not a bad flag (that aborts at once)
    if not ok:
        warnings.warn(f"this jaxlib rejects the test XLA flags {new}; running at its defaults",
                      stacklevel=1)  # fmt: skip
        return " ".join(have)
    os.environ["XLA_FLAGS"] = merged
    return merged


TEST_XLA_FLAGS = _apply_test_xla_flags()


def pytest_unconfigure(config):
    if _SESSION_CACHE is not None:
        shutil.rmtree(_SESSION_CACHE, ignore_errors=True)


@pytest.fixture(autouse=True)
def _rank_promotion():
    import jax

    with jax.numpy_rank_promotion(os.environ["JAX_NUMPY_RANK_PROMOTION"]):
        yield


# Files whose tests take longest, longest first (summed `--durations` of a full loaded run,
# 2026-12-16, in seconds): the packed-set training (~1,050), the real-model 8-device run
# (~900), the SIGKILL / 2-process runs (~870), the main job (~650), the bf16 train steps and
# the notebooks (~400 each), the PDM cull equivalences (~330), the oracle (~290) and the
# reduced GPU benchmark (~260). Under `--dist loadfile` each xdist worker takes the next file
# when it is free, so sorting by length (longest first) keeps one long file from starting
# last and ending the run on one worker while the other idles.
LONGEST = (
    "test_navsim_train.py", "test_real_multidevice.py", "test_real_training.py",
    "test_main_job.py", "test_bf16.py", "test_notebooks.py", "test_pdm_score.py",
    "test_pdm_oracle.py", "test_gpu_bench.py",
)  # fmt: skip


def pytest_collection_modifyitems(config, items):
    """Run the longest files first, then the other files with a `slow` test, then the rest
    (file order otherwise kept, and the order of tests within a file too). Under xdist
    (`make test` runs `-n 2 --dist loadfile --no-loadscope-reorder`) each file goes to one
    worker in this order, so the long files start at once rather than ending the run on one
    worker while the other idles."""
    slow = {item.path.name for item in items if item.get_closest_marker("slow")}

    def rank(item) -> int:
        name = item.path.name
        if name in LONGEST:
            return LONGEST.index(name)
        return len(LONGEST) + (name not in slow)

    items.sort(key=rank)
