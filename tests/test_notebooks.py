"""Every notebook (jupytext percent scripts in notebooks/) runs top to bottom.

The notebooks that train (03: the Flow, 04: stage I when no checkpoint exists) read their
step count from CFJAX_NOTEBOOK_STEPS (default: what the text describes); here they train for
a few steps, since this test checks that every cell runs, not how well the model plans.
For the same reason the kernels compile at XLA backend optimisation level 0, as the
real-model training workers do (about a third less compile time; the notebooks assert
nothing about the numbers they print).
"""

from __future__ import annotations

import os
import pathlib

import pytest

from tests.procs import O0_XLA_FLAGS

NOTEBOOKS = sorted((pathlib.Path(__file__).parents[1] / "notebooks").glob("[0-9]*.py"))
TRAINING = ("03_residual_ddim", "04_train_and_plan")  # tens of seconds of compiling each


@pytest.mark.parametrize(
    "path",
    [pytest.param(p, marks=[pytest.mark.slow] * (p.stem in TRAINING)) for p in NOTEBOOKS],
    ids=[p.stem for p in NOTEBOOKS],
)
def test_notebook_executes(path, tmp_path, monkeypatch):
    jupytext = pytest.importorskip("jupytext")
    nbclient = pytest.importorskip("nbclient")
    nb = jupytext.read(path)
    # The kernel inherits this process's environment.
    monkeypatch.setenv("JAX_PLATFORMS", os.environ.get("JAX_PLATFORMS", "cpu"))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.setenv("CFJAX_NOTEBOOK_STEPS", "3")
    monkeypatch.setenv("XLA_FLAGS", f"{os.environ.get('XLA_FLAGS', '')} {O0_XLA_FLAGS}".strip())
    client = nbclient.NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()
    errors = [
        o
        for cell in nb.cells
        if cell.cell_type == "code"
        for o in cell.get("outputs", [])
        if o.get("output_type") == "error"
    ]
    assert not errors
    if path.stem in TRAINING:
        # The step count reached the kernel: 03 prints "3 steps in", 04 "for 3 steps" (or
        # "loaded" when it found a trained run's checkpoint and did not train).
        text = "".join(
            o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs
        )
        assert any(s in text for s in ("3 steps in", "for 3 steps", "loaded ")), text[-2000:]
