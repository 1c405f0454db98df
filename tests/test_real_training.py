"""The real ChainFlow-VLA stage I (encoder LoRA, Chain, scorer, online PDM targets) in fresh
processes: a SIGKILL mid-run then resume is bitwise equal to an uninterrupted run, and the
multi-host launch through the real command line (`CFJAX_DISTRIBUTED=1 python -m
experiments.train debug ...`, two processes on 127.0.0.1, gloo on CPU) trains what one
process fed the same global batches trains.

The 1-process reference and the killed run are `real_train_worker.py`, i.e. `loop.run_stage`
on the library's stage spec (`chainflow._stage_spec`) for the tiny model and world of
`real_chainflow.py` (the library's "tiny" preset, the one the `debug` config uses). The
reference is fed the global batches of the 2-process run (`real_chainflow.ConcatenatedShards`),
and the killed run is fed the same.

Tracing and compiling the real train step dominate the cost (about half a minute of CPU per
process), so one set of runs serves both tests. The processes share a persistent XLA
compilation cache and compile at backend optimisation level 0; both sides of every comparison
use the same flags, and the properties tested are about state, data and collectives, not code
generation. The run to be killed starts once the reference has finished, so that it and its
resumed process load the reference's executables from the cache instead of compiling them
again. Every process runs under `procs.Workers`: on a timeout the failure names the worker
and shows its last output, and none is left behind.
"""

from __future__ import annotations

import json
import os
import pathlib
import signal
import socket
import sys
import time

import jax
import numpy as np
import procs
import pytest
import real_chainflow as R
from flax import nnx

from cfjax.models import chainflow as cf
from cfjax.training import checkpoints as ck

pytestmark = pytest.mark.slow
HERE = pathlib.Path(__file__).parent
REPO = HERE.parent
STEPS = 6  # checkpoints at steps 2, 4 and the final 6
TIMEOUT = 1200  # s per process; the machine may be busy with other tests


def _env(root: pathlib.Path, **extra: str) -> dict:
    env = dict(
        os.environ,
        JAX_PLATFORMS="cpu",
        PYTHONPATH=os.pathsep.join([str(HERE), str(REPO)]),
        JAX_COMPILATION_CACHE_DIR=str(root / "xla_cache"),
        XLA_FLAGS="--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true",
    )
    for name in ("CFJAX_DISTRIBUTED", "CFJAX_COORDINATOR", "CFJAX_NUM_PROCESSES",
                 "CFJAX_PROCESS_ID"):  # fmt: skip
        env.pop(name, None)
    env.update(extra)
    return env


def _worker(w: procs.Workers, name: str, root: pathlib.Path, workdir: str, *extra: str):
    cmd = [sys.executable, str(HERE / "real_train_worker.py"), str(root / "data")]
    return w.start(name, cmd + [str(root / workdir), str(STEPS), *extra], env=_env(root))


def _cli_process(w: procs.Workers, root: pathlib.Path, port: int, index: int):
    """Process `index` of 2 of the multi-host launch, exactly as a user types it."""
    cmd = [
        sys.executable, "-m", "experiments.train", "debug", "--data.path", str(root / "data"),
        "--workdir", str(root / "two"), "--train.stage1-steps", str(STEPS),
        "--train.stage2-steps", "0", "--eval.num-scenes", str(R.TEST_SCENES),
        "--eval.batch-size", str(R.TEST_SCENES), "--eval.num-pictures", "0",
    ]  # fmt: skip
    env = _env(
        root, CFJAX_DISTRIBUTED="1", CFJAX_COORDINATOR=f"127.0.0.1:{port}",
        CFJAX_NUM_PROCESSES="2", CFJAX_PROCESS_ID=str(index),
    )  # fmt: skip
    return w.start(f"CLI process {index} of 2", cmd, env=env, cwd=str(REPO))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """All runs of both tests: the 2-process CLI run and the 1-process reference together;
    once the reference is done, the run to be killed (same computation as the reference, so
    its executables come from the shared cache); once that one has its first checkpoint,
    SIGKILL; then resume."""
    root = tmp_path_factory.mktemp("real_training")
    R.make_dataset(root / "data")
    port = _free_port()
    with procs.Workers() as w:
        two = [_cli_process(w, root, port, i) for i in range(2)]
        w.finish(_worker(w, "reference", root, "ref", "--halves", "2"), TIMEOUT)
        victim = _worker(w, "run to kill", root, "killed", "--halves", "2", "--pause", "1.0")
        checkpoints = root / "killed" / "stage1" / "checkpoints"
        deadline = time.time() + TIMEOUT
        while time.time() < deadline and victim.proc.poll() is None:
            if checkpoints.exists() and ck.Checkpointer(checkpoints).steps():
                break
            time.sleep(0.5)
        alive = victim.proc.poll() is None
        time.sleep(1.5)  # into step 3 or 4
        victim.proc.send_signal(signal.SIGKILL)
        killed = {"alive_at_kill": alive, "returncode": w.wait(victim, 60)}
        killed["final_before_resume"] = (root / "killed" / "final.npz").exists()
        two_logs = [w.finish(p, TIMEOUT) for p in two]
        resumed = _worker(w, "resumed run", root, "killed", "--halves", "2")
        killed["resume_log"] = w.finish(resumed, TIMEOUT)
    return root, killed, two_logs


def test_real_sigkill_then_resume_is_bitwise_equal(runs):
    root, killed, _ = runs
    assert killed["alive_at_kill"], "the run ended before its first checkpoint"
    assert killed["returncode"] == -signal.SIGKILL
    assert not killed["final_before_resume"]
    assert "RESUMED" in killed["resume_log"]
    a, b = np.load(root / "ref" / "final.npz"), np.load(root / "killed" / "final.npz")
    assert a.files == b.files and len(a.files) > 10
    assert len(a["losses"]) == STEPS
    for k in a.files:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def _checkpoint_params(stage_dir: pathlib.Path, manifest: dict, step: int) -> dict:
    """{key path: array} of the inference parameters a run saved at `step`, restored onto
    this process's one device (the saving run's two processes are gone)."""
    abstract = nnx.eval_shape(lambda: cf.ChainFlow(R.model_config(manifest, False),
                                                   rngs=nnx.Rngs(0)))  # fmt: skip
    _, state = nnx.split(abstract)
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    target = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device), state)
    checkpointer = ck.Checkpointer(stage_dir / "checkpoints")
    try:
        params = checkpointer.restore_params(step, target)
    finally:
        checkpointer.close()
    return dict(zip(R.leaf_paths(params), R.host_leaves(params)))


def test_real_two_processes_through_the_cli_equal_one(runs):
    root, _, logs = runs
    for i, log in enumerate(logs):
        assert f"jax.distributed: process {i} of 2" in log, log[-2000:]
    want = np.load(root / "ref" / "final.npz")
    paths = [str(p) for p in want["paths"]]
    config = R.run_config(root / "data", root / "ref", stage1=STEPS, stage2=0)
    stage = root / "two" / "stage1"
    # Only process 0 logs: one row per step in the shared metrics.jsonl.
    rows = (stage / "metrics.jsonl").read_text().splitlines()
    assert sum('"loss"' in row for row in rows) == STEPS
    losses = [row["loss"] for row in R.metrics_log(stage)]
    # Measured: losses agree to 1.2e-7 relative (the gradient all-reduce over the two
    # processes sums in another order than one device does).
    np.testing.assert_allclose(losses, want["losses"], rtol=1e-5)
    got = _checkpoint_params(stage, R.read_manifest(root / "data"), STEPS)
    assert set(paths) <= set(got)
    # Measured: parameters to 9e-7 absolute (values up to 1) apart from the key biases;
    # rtol / atol leave a 10x margin.
    R.assert_params_close(
        [got[p] for p in paths], [want[f"p{j}"] for j in range(len(paths))], paths,
        rtol=1e-5, atol=1e-5, lr_sum=R.lr_sum(config, STEPS),
    )  # fmt: skip
    # The launch evaluated the test split once, written by process 0.
    report = json.loads((root / "two" / "eval.json").read_text())
    assert report["debug"]["num_scenes"] == R.TEST_SCENES
