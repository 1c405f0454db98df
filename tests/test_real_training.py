"""The real ChainFlow-VLA stage I (encoder LoRA, Chain, scorer, online PDM targets) in fresh
processes: a SIGKILL mid-run then resume is bitwise equal to an uninterrupted run, and two
jax.distributed processes (gloo on CPU) equal one process fed the same global batches.

These run `real_train_worker.py`, i.e. `loop.run_stage` on the library's stage spec
(`chainflow._stage_spec`) for the tiny model and world of `real_chainflow.py`; they subsume
the toy-model SIGKILL and 2-process tests that used to live in test_training_loop.py and
test_distributed.py (same properties, same checks, with the real data loader and model).

Tracing and compiling the real train step dominate the cost (about half a minute of CPU per
process), so one set of runs serves both tests: the 1-process reference is fed the global
batches of the 2-process run (`real_chainflow.ConcatenatedShards`), and the killed run is fed
the same. The workers share a persistent XLA compilation cache and compile at backend
optimisation level 0; both sides of every comparison use the same flags, and the properties
tested are about state, data and collectives, not code generation. The run to be killed
starts once the reference has finished, so that it and its resumed process load the
reference's executables from the cache instead of compiling them again.
"""

from __future__ import annotations

import os
import pathlib
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
import real_chainflow as R

from cfjax.training import checkpoints as ck

pytestmark = pytest.mark.slow
HERE = pathlib.Path(__file__).parent
STEPS = 6  # checkpoints at steps 2, 4 and the final 6


def _worker(root: pathlib.Path, workdir: str, *extra: str) -> subprocess.Popen:
    env = dict(
        os.environ,
        JAX_PLATFORMS="cpu",
        PYTHONPATH=str(HERE),
        JAX_COMPILATION_CACHE_DIR=str(root / "xla_cache"),
        XLA_FLAGS="--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true",
    )
    cmd = [sys.executable, str(HERE / "real_train_worker.py"), str(root / "data")]
    return subprocess.Popen(
        cmd + [str(root / workdir), str(STEPS), *extra],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def _finish(proc: subprocess.Popen, timeout: float = 600) -> str:
    out, _ = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, out[-4000:]
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """All runs of both tests: the 2-process run and its 1-process reference together; once
    the reference is done, the run to be killed (same computation as the reference, so its
    executables come from the shared cache); once that one has its first checkpoint, SIGKILL;
    then resume."""
    root = tmp_path_factory.mktemp("real_training")
    R.make_dataset(root / "data")
    port = _free_port()
    two = [_worker(root, "two", "--distributed", str(port), str(i), "2") for i in range(2)]
    ref = _worker(root, "ref", "--halves", "2")
    _finish(ref)
    victim = _worker(root, "killed", "--halves", "2", "--pause", "1.0")
    checkpoints = root / "killed" / "stage1" / "checkpoints"
    deadline = time.time() + 600
    while time.time() < deadline and victim.poll() is None:
        if checkpoints.exists() and ck.Checkpointer(checkpoints).steps():
            break
        time.sleep(0.5)
    alive = victim.poll() is None
    time.sleep(1.5)  # into step 3 or 4
    victim.send_signal(signal.SIGKILL)
    victim.wait(timeout=30)
    killed = {"alive_at_kill": alive, "returncode": victim.returncode}
    killed["final_before_resume"] = (root / "killed" / "final.npz").exists()
    for p in two:
        _finish(p)
    killed["resume_log"] = _finish(_worker(root, "killed", "--halves", "2"))
    return root, killed


def test_real_sigkill_then_resume_is_bitwise_equal(runs):
    root, killed = runs
    assert killed["alive_at_kill"], "the run ended before its first checkpoint"
    assert killed["returncode"] == -signal.SIGKILL
    assert not killed["final_before_resume"]
    assert "RESUMED" in killed["resume_log"]
    a, b = np.load(root / "ref" / "final.npz"), np.load(root / "killed" / "final.npz")
    assert a.files == b.files and len(a.files) > 10
    assert len(a["losses"]) == STEPS
    for k in a.files:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_real_two_processes_equal_one(runs):
    root, _ = runs
    want = np.load(root / "ref" / "final.npz")
    paths = [str(p) for p in want["paths"]]
    n = len(paths)
    config = R.run_config(root / "data", root / "ref", stage1=STEPS, stage2=0)
    # Only process 0 logs: one row per step in the shared metrics.jsonl.
    rows = (root / "two" / "stage1" / "metrics.jsonl").read_text().splitlines()
    assert sum('"loss"' in row for row in rows) == STEPS
    for i in range(2):
        got = np.load(root / "two" / f"final{i}.npz")
        assert got.files == want.files
        # Measured: losses agree to 1.2e-7 relative (the gradient all-reduce over the two
        # processes sums in another order than one device does).
        np.testing.assert_allclose(got["losses"], want["losses"], rtol=1e-5)
        # Measured: parameters to 9e-7 absolute (values up to 1) apart from the key biases;
        # rtol / atol leave a 10x margin.
        R.assert_params_close(
            [got[f"p{j}"] for j in range(n)], [want[f"p{j}"] for j in range(n)], paths,
            rtol=1e-5, atol=1e-5, lr_sum=R.lr_sum(config, STEPS),
        )  # fmt: skip
