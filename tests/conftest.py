"""Shared test helpers. Fixtures from the official code live in ../shared/fixtures."""

from __future__ import annotations

import os
import pathlib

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
# tests run with it as an error (JAX_NUMPY_RANK_PROMOTION=raise). The files below are not yet
# audited (their tests or the library code they reach still broadcast implicitly) and run
# with "allow" until they are; set CFJAX_RANK_PROMOTION=raise to run them strictly too.
RANK_PROMOTION_PENDING = frozenset(
    {
        "test_bf16.py",
        "test_chain.py",
        "test_chainflow.py",
        "test_data.py",
        "test_encoder.py",
        "test_experiments.py",
        "test_flow.py",
        "test_flow_remat.py",
        "test_losses.py",
        "test_multidevice_kinematics.py",
        "test_notebooks.py",
        "test_pdm_comfort.py",
        "test_pdm_geometry.py",
        "test_pdm_oracle.py",
        "test_real_multidevice.py",
        "test_real_training.py",
        "test_scorer.py",
        "test_training_infra.py",
        "test_training_loop.py",
        "test_world.py",
    }
)


@pytest.fixture(autouse=True)
def _rank_promotion(request):
    import jax

    pending = request.node.path.name in RANK_PROMOTION_PENDING
    strict = os.environ.get("CFJAX_RANK_PROMOTION", "").lower() == "raise"
    mode = os.environ.get("JAX_NUMPY_RANK_PROMOTION", "raise")
    with jax.numpy_rank_promotion("allow" if pending and not strict else mode):
        yield


# Files whose tests take longest (measured, `--durations`): the real-model SIGKILL /
# 2-process and 8-device runs, and the notebooks.
LONGEST = ("test_real_training.py", "test_real_multidevice.py", "test_notebooks.py")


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
