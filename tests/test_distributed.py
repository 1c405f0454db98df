"""Two processes on 127.0.0.1 (jax.distributed, gloo collectives on CPU) equal one process."""

from __future__ import annotations

import os
import pathlib
import socket
import subprocess
import sys

import jax
import numpy as np
from flax import nnx
from toy_model import Toy, toy_batch, toy_loss

from cfjax.training import optim
from cfjax.training import sharding as shd
from cfjax.training import state as st

HERE = pathlib.Path(__file__).parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_equal_one(tmp_path):
    port = _free_port()
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(HERE))
    env.pop("XLA_FLAGS", None)
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                str(HERE / "distributed_worker.py"),
                str(port),
                str(i),
                "2",
                str(tmp_path / f"out{i}.npz"),
            ],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for i in range(2)
    ]
    for p in procs:
        out, _ = p.communicate(timeout=240)
        assert p.returncode == 0, out[-3000:]

    mesh = shd.make_mesh(devices=jax.devices()[:1])
    tx, _ = optim.make_optimizer(total_steps=10, global_batch=16, base_lr=1e-2)
    graphdef, state, shardings = st.init_train_state(
        lambda rngs: Toy(rngs), nnx.Param, tx, mesh, seed=0, min_fsdp_size=64
    )
    step_fn = st.make_train_step(graphdef, tx, toy_loss, mesh, shardings)
    losses = []
    for i in range(3):
        state, m = step_fn(state, shd.shard_batch(toy_batch(i), mesh), jax.random.key(3))
        losses.append(float(m["loss"]))
    for i in range(2):
        got = np.load(tmp_path / f"out{i}.npz")
        np.testing.assert_allclose(got["losses"], losses, rtol=1e-5)
        for j, leaf in enumerate(jax.tree.leaves(state.params)):
            np.testing.assert_allclose(got[f"p{j}"], np.asarray(leaf), rtol=1e-5, atol=1e-6)
