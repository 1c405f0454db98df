"""The stage loop: resume after a real SIGKILL is bitwise equal; NaN stops the run."""

from __future__ import annotations

import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from toy_model import toy_stage

from cfjax.training import checkpoints as ck
from cfjax.training import loop
from cfjax.training import state as st

HERE = pathlib.Path(__file__).parent


def _worker(workdir, total, pause=0.0):
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(HERE))
    env.pop("XLA_FLAGS", None)
    return subprocess.Popen(
        [sys.executable, str(HERE / "kill_worker.py"), str(workdir), str(total), str(pause)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def test_sigkill_then_resume_is_bitwise_equal(tmp_path):
    total = 30
    # Uninterrupted reference run.
    ref = _worker(tmp_path / "ref", total)
    out, _ = ref.communicate(timeout=300)
    assert ref.returncode == 0, out[-2000:]
    # Killed run: wait for a checkpoint past step 10, then SIGKILL mid-training.
    run = tmp_path / "killed"
    proc = _worker(run, total, pause=0.05)
    deadline = time.time() + 240
    while time.time() < deadline:
        steps = (
            ck.Checkpointer(run / "checkpoints").steps() if (run / "checkpoints").exists() else []
        )
        if any(s >= 10 for s in steps):
            break
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    assert not (run / "final.npz").exists()
    resumed = _worker(run, total)
    out, _ = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, out[-2000:]
    assert "RESUMED" in out
    a, b = np.load(tmp_path / "ref" / "final.npz"), np.load(run / "final.npz")
    assert a.files == b.files
    for k in a.files:
        np.testing.assert_array_equal(a[k], b[k])


def test_non_finite_loss_stops_and_keeps_last_checkpoint(tmp_path):
    spec = toy_stage(total_steps=20, checkpoint_every=5, poison_step=8)
    with pytest.raises(st.NonFiniteLossError, match=r"step 8: .*mse=nan"):
        loop.run_stage(spec, tmp_path)
    assert ck.Checkpointer(tmp_path / "checkpoints").steps() == [5]
