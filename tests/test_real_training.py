"""The real ChainFlow-VLA in fresh processes: a SIGKILL mid-run of stage I (encoder LoRA,
Chain, scorer, online PDM targets) then resume is bitwise equal to an uninterrupted run; the
multi-host launch through the real command line (`CFJAX_DISTRIBUTED=1 python -m
experiments.train debug ...`, two processes on 127.0.0.1, gloo on CPU) trains in stage I
what one process fed the same global batches trains, goes on to stage II and evaluates,
leaving the whole run folder (metrics, TensorBoard, checkpoints of both stages, eval.json,
eval.md, a picture); `cfjax.load_planner` loads that run's planner back, and it plans what
the run evaluated.

The 1-process reference and the killed run are `real_train_worker.py`, i.e. `loop.run_stage`
on the library's stage spec (`pipeline._stage_spec`) for the tiny model and world of
`real_chainflow.py` (the `tiny_model` preset, the one the `debug` config uses). The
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
import shutil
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
STAGE2_STEPS = 2  # of the CLI run
TIMEOUT = 1200  # s per process; the machine may be busy with other tests


def _env(root: pathlib.Path, **extra: str) -> dict:
    # -O0 on top of the suite's flags (conftest.FAST_COMPILE_FLAGS)
    env = procs.o0_env(
        JAX_PLATFORMS="cpu",
        PYTHONPATH=os.pathsep.join([str(HERE), str(REPO)]),
        JAX_COMPILATION_CACHE_DIR=str(root / "xla_cache"),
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
        "--train.stage2-steps", str(STAGE2_STEPS), "--eval.num-scenes", str(R.TEST_SCENES),
        "--eval.batch-size", str(R.TEST_SCENES), "--eval.num-pictures", "1",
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
        resumed = _worker(w, "resumed run", root, "killed", "--halves", "2")
        killed["resume_log"] = w.finish(resumed, TIMEOUT)
        two_logs = [w.finish(p, TIMEOUT) for p in two]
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


def _checkpoint_params(stage_dir: pathlib.Path, manifest: dict, step: int, flow=False) -> dict:
    """{key path: array} of the inference parameters a run saved at `step`, restored onto
    this process's one device (the saving run's two processes are gone)."""
    model = R.model_config(manifest, flow)
    abstract = nnx.eval_shape(lambda: cf.ChainFlow(model, rngs=nnx.Rngs(0)))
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


def test_real_cli_run_leaves_the_whole_run_folder(runs, monkeypatch, capsys):
    """What a user's `experiments.train debug` run leaves: metrics, TensorBoard events and
    checkpoints of both stages, the evaluation report and a picture."""
    root, _, _ = runs
    run = root / "two"
    summary = json.loads((run / "eval.json").read_text())["debug"]
    assert summary["num_scenes"] == R.TEST_SCENES
    assert all(0.0 <= summary[k] <= 1.0 for k in ("pdms", "nc", "dac", "ttc", "ep", "comfort"))
    assert "| debug |" in (run / "eval.md").read_text()
    assert sorted(p.name for p in (run / "pictures").glob("*.png")) == ["debug_00.png"]
    for stage, steps in (("stage1", STEPS), ("stage2", STAGE2_STEPS)):
        logged = R.metrics_log(run / stage)
        assert len(logged) == steps
        assert {"loss", "lr", "samples_per_second", "traj", "scorer"} <= set(logged[0])
        assert any((run / stage / "tensorboard").iterdir())
        assert ck.Checkpointer(run / stage / "checkpoints").steps()[-1] == steps
    stage2 = R.metrics_log(run / "stage2")
    assert stage2[0]["diffusion"] > 0.0 and stage2[0]["refined_traj"] > 0.0
    # A second launch without --resume / --overwrite refuses to touch the run.
    from cfjax.experiments import train as launcher

    monkeypatch.delenv("CFJAX_DISTRIBUTED", raising=False)
    argv = ["debug", "--data.path", str(root / "data"), "--workdir", str(run)]
    assert launcher.main(argv) == 2
    err = capsys.readouterr().err
    assert "already has checkpoints" in err and "--resume" in err


def test_load_planner_restores_the_runs_planner(runs, tmp_path):
    """`cfjax.load_planner` rebuilds the model from the run's config.json alone and restores
    the newest stage's weights (the planning with them runs in notebook 04's test)."""
    import cfjax
    from cfjax.experiments.configs import get_config
    from cfjax.training.config import for_dataset

    root, _, _ = runs
    run = root / "two"
    manifest = R.read_manifest(root / "data")
    graphdef, state, config = cfjax.load_planner(run)
    assert config.model == for_dataset(get_config("debug").model, manifest)
    assert config.model.use_flow and config.name == "debug"
    assert config.train.stage2_steps == STAGE2_STEPS
    assert nnx.merge(graphdef, state).config == config.model
    want = _checkpoint_params(run / "stage2", manifest, STAGE2_STEPS, flow=True)
    got = dict(zip(R.leaf_paths(state), R.host_leaves(state)))
    assert got.keys() == want.keys() and any("flow" in k for k in got)
    for k in got:
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    # A chosen step; a missing one names the steps there are.
    assert cfjax.load_planner(run, step=STAGE2_STEPS)[2].model.use_flow
    with pytest.raises(FileNotFoundError, match=r"no step 1; it has \[2\]"):
        cfjax.load_planner(run, step=1)
    # A run with stage I only gives the planner without the Flow: the stage-I weights.
    only = tmp_path / "only_stage1"
    only.mkdir()
    (only / "config.json").write_text((run / "config.json").read_text())
    shutil.copytree(run / "stage1", only / "stage1")
    _, state1, config1 = cfjax.load_planner(only)
    assert not config1.model.use_flow
    got = dict(zip(R.leaf_paths(state1), R.host_leaves(state1)))
    want = _checkpoint_params(run / "stage1", manifest, STEPS)
    assert got.keys() == want.keys() and not any("flow" in k for k in got)
    for k in got:
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    with pytest.raises(FileNotFoundError, match="config.json"):
        cfjax.load_planner(tmp_path / "nothing")
