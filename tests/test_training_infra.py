"""Training infrastructure on a toy model: schedule, step, checkpoints, resume rules."""

from __future__ import annotations

import threading
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from toy_model import Toy, toy_batch, toy_loss

from cfjax.training import checkpoints as ck
from cfjax.training import optim
from cfjax.training import sharding as shd
from cfjax.training import state as st


def test_schedule_warmup_cosine():
    sched = optim.learning_rate_schedule(total_steps=100, global_batch=256)
    peak = 2e-4 * 2.0
    assert float(sched(0)) == 0.0
    np.testing.assert_allclose(float(sched(10)), peak, rtol=1e-6)
    np.testing.assert_allclose(float(sched(5)), peak / 2, rtol=1e-6)
    assert float(sched(100)) == pytest.approx(0.0, abs=1e-12)
    lrs = np.array([float(sched(s)) for s in range(10, 101)])
    assert np.all(np.diff(lrs) <= 1e-12)
    with pytest.raises(ValueError, match="global_batch"):
        optim.peak_learning_rate(0)


def _setup(mesh, trainable=nnx.Param, seed=0):
    tx, _ = optim.make_optimizer(total_steps=20, global_batch=16, base_lr=2e-2)
    graphdef, state, shardings = st.init_train_state(
        lambda rngs: Toy(rngs), trainable, tx, mesh, seed=seed, min_fsdp_size=64
    )
    step_fn = st.make_train_step(graphdef, tx, toy_loss, mesh, shardings)
    return graphdef, state, shardings, step_fn


def test_train_step_learns_and_is_deterministic():
    mesh = shd.make_mesh()
    rng = jax.random.key(1)
    losses = []
    for _ in range(2):
        _, state, _, step_fn = _setup(mesh)
        run = []
        for i in range(20):
            state, m = step_fn(state, shd.shard_batch(toy_batch(i), mesh), rng)
            st.check_finite(m, i)
            run.append(float(m["loss"]))
        losses.append(run)
    assert losses[0] == losses[1]
    assert np.mean(losses[0][-5:]) < 0.5 * np.mean(losses[0][:5])
    assert int(state.step) == 20


def test_lora_filter_trains_only_lora():
    mesh = shd.make_mesh()
    graphdef, state, _, step_fn = _setup(mesh, trainable=nnx.LoRAParam)
    frozen_before = jax.tree.map(np.asarray, state.frozen)
    lora_before = jax.tree.map(np.asarray, state.params)
    state, _ = step_fn(state, shd.shard_batch(toy_batch(0), mesh), jax.random.key(0))
    state, _ = step_fn(state, shd.shard_batch(toy_batch(1), mesh), jax.random.key(0))
    for a, b in zip(jax.tree.leaves(frozen_before), jax.tree.leaves(state.frozen)):
        np.testing.assert_array_equal(a, b)
    changed = [
        not np.array_equal(a, b)
        for a, b in zip(jax.tree.leaves(lora_before), jax.tree.leaves(state.params))
    ]
    assert all(changed)


def test_check_finite_names_step_and_term():
    with pytest.raises(st.NonFiniteLossError, match=r"step 7: mse=nan"):
        st.check_finite({"loss": jnp.float32(1.0), "mse": jnp.float32(jnp.nan)}, 7)


def test_checkpoint_round_trip_and_corrupt_latest_skipped(tmp_path):
    mesh = shd.make_mesh()
    graphdef, state, shardings, step_fn = _setup(mesh)
    ckpt = ck.Checkpointer(tmp_path / "ckpt", keep=2)
    saved = {}
    for i in range(3):
        state, _ = step_fn(state, shd.shard_batch(toy_batch(i), mesh), jax.random.key(0))
        ckpt.save(i + 1, state, {"pos": i + 1}, {"name": "toy"}, {ck.BEST_METRIC: -i})
        saved[i + 1] = jax.tree.map(np.asarray, state)
    # Keep the last 2 plus the best (step 1 has the highest metric).
    assert ckpt.steps() == [1, 2, 3]
    restored = ckpt.restore_latest(state)
    assert restored.step == 3 and restored.data_state == {"pos": 3}
    for a, b in zip(jax.tree.leaves(saved[3]), jax.tree.leaves(restored.train_state)):
        np.testing.assert_array_equal(a, np.asarray(b))
    # Corrupt every array file of step 3: the restore falls back to step 2 with a warning.
    for f in (tmp_path / "ckpt" / "3" / "train_state").rglob("*"):
        if f.is_file() and f.stat().st_size > 0 and "json" not in f.name:
            f.write_bytes(b"garbage")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        restored = ckpt.restore_latest(state)
    assert restored.step == 2
    assert any("ckpt/3 (step 3) is unreadable" in str(w.message) for w in caught)
    for a, b in zip(jax.tree.leaves(saved[2]), jax.tree.leaves(restored.train_state)):
        np.testing.assert_array_equal(a, np.asarray(b))
    # The unreadable step was moved aside, so step 3 can be saved again.
    assert ckpt.steps() == [1, 2]
    assert [p.name.split("-")[0] for p in (tmp_path / "unreadable").iterdir()] == ["3"]
    ckpt.close()


def test_run_folder_rules(tmp_path):
    run = tmp_path / "run"
    ck.prepare_run_folder(run, resume=False, overwrite=False)
    (run / "checkpoints" / "5").mkdir(parents=True)
    with pytest.raises(ck.RunFolderExistsError, match=r"checkpoints: steps \[5\].*--resume"):
        ck.prepare_run_folder(run, resume=False, overwrite=False)
    ck.prepare_run_folder(run, resume=True, overwrite=False)
    assert (run / "checkpoints" / "5").exists()
    ck.prepare_run_folder(run, resume=False, overwrite=True)
    assert not (run / "checkpoints").exists()
    (run / "stage2" / "checkpoints" / "7").mkdir(parents=True)
    with pytest.raises(ck.RunFolderExistsError, match=r"stage2/checkpoints: steps \[7\]"):
        ck.prepare_run_folder(run, resume=False, overwrite=False)
    with pytest.raises(ValueError, match="exclude"):
        ck.prepare_run_folder(run, resume=True, overwrite=True)


def test_merge_pure_copies_matching_paths():
    dst = {"a": {"w": jnp.zeros((2, 2))}, "b": jnp.zeros(3), "c": jnp.zeros(1)}
    src = {"a": {"w": jnp.ones((2, 2))}, "b": jnp.ones(4)}
    out, copied = st.merge_pure(dst, src)
    assert copied == ["a/w"]
    np.testing.assert_array_equal(out["a"]["w"], 1.0)
    np.testing.assert_array_equal(out["b"], 0.0)


def test_two_checkpointers_saving_at_once_in_two_threads(tmp_path):
    # Two stages trained side by side in one process save at the same steps. Orbax numbers
    # every save with one process-wide counter, so two saves in flight at once read each
    # other's numbers and remove each other's temporary folders; the Checkpointers must
    # keep them apart while each write still runs beside its own thread's work.
    rounds = 8
    barrier = threading.Barrier(2, timeout=600)
    errors: dict[str, BaseException] = {}
    trees = {
        name: {"w": np.full((64, 64), offset, np.float32), "b": np.arange(33.0) + offset}
        for name, offset in (("x", 1.0), ("y", -1.0))
    }

    def saves(name):
        try:
            with ck.Checkpointer(tmp_path / name, keep=rounds) as ckpt:
                for step in range(1, rounds + 1):
                    barrier.wait()
                    tree = jax.tree.map(lambda a, s=step: jnp.asarray(a * s), trees[name])
                    ckpt.save(step, tree, {"pos": step}, {"name": name})
        except BaseException as err:  # noqa: BLE001 - reported below, naming the thread
            errors[name] = err
            barrier.abort()

    threads = [threading.Thread(target=saves, args=(n,), name=f"saver {n}") for n in trees]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=600)
        assert not t.is_alive(), f"{t.name} did not finish in 600 s"
    assert not errors, f"saves failed: {errors!r}"
    for name, tree in trees.items():
        with ck.Checkpointer(tmp_path / name) as ckpt:
            assert ckpt.steps() == list(range(1, rounds + 1))
            got = ckpt.restore_latest(jax.tree.map(jnp.asarray, tree))
            assert got.step == rounds and got.data_state == {"pos": rounds}
            for a, b in zip(jax.tree.leaves(tree), jax.tree.leaves(got.train_state)):
                np.testing.assert_array_equal(np.asarray(b), a * rounds)
        assert not list((tmp_path / name).glob("*orbax-checkpoint-tmp*")), name
