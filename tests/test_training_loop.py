"""The stage loop: a non-finite loss stops the run and keeps the last good checkpoint; batches
are prefetched onto the devices without changing what is trained or checkpointed.

SIGKILL then resume (bitwise equal to an uninterrupted run) is tested on the real model, in
fresh processes, by test_real_training.py; it subsumes the toy-model version that lived here.
"""

from __future__ import annotations

import json
import threading

import jax
import numpy as np
import pytest
from toy_model import toy_stage

from cfjax.training import checkpoints as ck
from cfjax.training import loop
from cfjax.training import sharding as shd
from cfjax.training import state as st


def test_non_finite_loss_stops_and_keeps_last_checkpoint(tmp_path):
    spec = toy_stage(total_steps=20, checkpoint_every=5, poison_step=8)
    # The loss is read on the host only on log steps (every 5) and before saves: the NaN of
    # step 8 is found at step 10 and still named with its step and term.
    with pytest.raises(
        st.NonFiniteLossError, match=r"step 8: .*mse=nan.*newest checkpoint on disk is step 5"
    ):
        loop.run_stage(spec, tmp_path)
    assert ck.Checkpointer(tmp_path / "checkpoints").steps() == [5]
    rows = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if "loss" in r] == [5]


def test_host_reads_the_watch_only_on_log_and_save_steps(tmp_path, monkeypatch):
    reads = []
    check = st.check_watch
    monkeypatch.setattr(st, "check_watch", lambda *a: reads.append(1) or check(*a))
    loop.run_stage(toy_stage(total_steps=6, checkpoint_every=6, log_every=3), tmp_path)
    assert len(reads) == 2  # steps 3 and 6; HEAD read the loss on the host every step


def test_finite_watch_keeps_the_first_bad_step_and_its_terms():
    ok = {"loss": np.float32(1.0), "mse": np.float32(0.5)}
    watch = st.start_finite_watch(ok)
    watch = st.watch_finite(watch, ok, np.int32(1))
    st.check_watch(watch)  # nothing bad yet
    watch = st.watch_finite(watch, {"loss": np.float32(np.inf), "mse": np.float32(0.5)}, 2)
    watch = st.watch_finite(watch, {"loss": np.float32(np.nan), "mse": np.float32(np.nan)}, 3)
    with pytest.raises(st.NonFiniteLossError, match=r"step 2: loss=inf;"):
        st.check_watch(watch)


def _params(result: loop.StageResult) -> list[np.ndarray]:
    return [np.asarray(x) for x in jax.tree.leaves(result.params)]


def test_prefetch_trains_and_checkpoints_exactly_as_without(tmp_path):
    """Three batches loaded ahead on a thread: the same parameters, and each checkpoint holds
    the data state of the last batch trained on, not of the last one loaded."""
    ahead = loop.run_stage(toy_stage(total_steps=6, checkpoint_every=2, prefetch=3), tmp_path / "a")
    inline = loop.run_stage(
        toy_stage(total_steps=6, checkpoint_every=2, prefetch=0), tmp_path / "b"
    )
    for a, b in zip(_params(ahead), _params(inline)):
        np.testing.assert_array_equal(a, b)
    ckpt = ck.Checkpointer(tmp_path / "a" / "checkpoints")
    for step in (4, 6):
        assert ckpt._read_json_items(step)["data"] == {"position": step}
    ckpt.close()


def test_prefetch_thread_errors_reach_the_loop(tmp_path):
    from toy_model import ToyData

    class Broken(ToyData):
        def __next__(self):
            if self.position == 3:
                raise OSError("shard 2 is gone")
            return super().__next__()

    spec = toy_stage(total_steps=6, checkpoint_every=2, make_data=Broken, prefetch=2)
    with pytest.raises(OSError, match="shard 2 is gone"):
        loop.run_stage(spec, tmp_path)
    # Step 2 was trained and saved before the loop reached the missing batch 4.
    assert ck.Checkpointer(tmp_path / "checkpoints").steps() == [2]


def test_device_prefetch_reads_exactly_count_batches():
    from toy_model import ToyData

    data = ToyData()
    mesh = shd.make_mesh()
    batches = loop.DevicePrefetch(data, mesh, size=2, count=3)
    got = [next(batches) for _ in range(3)]
    batches.close()
    assert [state for _, state in got] == [{"position": i} for i in (1, 2, 3)]
    assert data.position == 3
    assert isinstance(got[0][0]["x"], jax.Array)
    assert got[0][0]["x"].sharding == shd.batch_sharding(mesh)


# --- Stages side by side (the main job's rows) ----------------------------------------------


def test_a_stage_told_to_stop_keeps_its_checkpoints_and_resumes_to_the_same_result(
    tmp_path, monkeypatch
):
    """`stop`, set by another thread (Ctrl-C while rows train side by side), ends the stage
    before its next step; what it saved stays, and the resume ends where an unstopped run
    does."""
    stop = threading.Event()
    save = ck.Checkpointer.save

    def save_then_stop(self, step, *args, **kwargs):
        save(self, step, *args, **kwargs)
        if step == 4:
            stop.set()

    monkeypatch.setattr(ck.Checkpointer, "save", save_then_stop)
    spec = toy_stage(total_steps=8, checkpoint_every=2, prefetch=2)
    with pytest.raises(loop.StageStopped, match="stopped before step 5"):
        loop.run_stage(spec, tmp_path / "a", stop=stop)
    assert ck.Checkpointer(tmp_path / "a" / "checkpoints").steps() == [2, 4]
    monkeypatch.undo()
    resumed = loop.run_stage(spec, tmp_path / "a", stop=threading.Event())
    whole = loop.run_stage(spec, tmp_path / "b")
    assert resumed.step == whole.step == 8
    for a, b in zip(_params(resumed), _params(whole)):
        np.testing.assert_array_equal(a, b)


def test_stages_side_by_side_train_exactly_as_in_turn(tmp_path):
    from cfjax.experiments.main import run_tasks

    def task(folder):
        spec = toy_stage(total_steps=6, checkpoint_every=3, prefetch=2)
        return lambda stop: loop.run_stage(spec, folder, stop=stop)

    runs = {}
    for side_by_side in (True, False):
        tasks = {n: task(tmp_path / f"{side_by_side}_{n}") for n in ("x", "y")}
        runs[side_by_side], took = run_tasks(tasks, side_by_side)
        assert list(runs[side_by_side]) == ["x", "y"] and set(took) == {"x", "y"}
    results = [r for by in runs.values() for r in by.values()]
    for other in results[1:]:
        for a, b in zip(_params(results[0]), _params(other)):
            np.testing.assert_array_equal(a, b)
