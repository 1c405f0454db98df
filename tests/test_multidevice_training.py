"""The same train step on 1 device and on an (data 4, fsdp 2) mesh of 8 fake CPU devices.

Runs in its own process: `make test` sets XLA_FLAGS=--xla_force_host_platform_device_count=8.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest
from flax import nnx
from toy_model import Toy, toy_batch, toy_loss

from cfjax.training import optim
from cfjax.training import sharding as shd
from cfjax.training import state as st

pytestmark = pytest.mark.multidevice


def _run(mesh, steps=3):
    tx, _ = optim.make_optimizer(total_steps=10, global_batch=16, base_lr=1e-2)
    graphdef, state, shardings = st.init_train_state(
        lambda rngs: Toy(rngs), nnx.Param, tx, mesh, seed=0, min_fsdp_size=64
    )
    step_fn = st.make_train_step(graphdef, tx, toy_loss, mesh, shardings)
    losses = []
    for i in range(steps):
        state, m = step_fn(state, shd.shard_batch(toy_batch(i), mesh), jax.random.key(3))
        losses.append(float(m["loss"]))
    return losses, state


def test_eight_devices_equal_one_device():
    assert jax.device_count() == 8
    losses1, state1 = _run(shd.make_mesh(devices=jax.devices()[:1]))
    mesh8 = shd.make_mesh(fsdp=2)
    losses8, state8 = _run(mesh8)
    np.testing.assert_allclose(losses8, losses1, rtol=1e-5)
    for a, b in zip(jax.tree.leaves(state1.params), jax.tree.leaves(state8.params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    # The big kernel really is split over the fsdp axis.
    kernel = state8.params["encoder"]["kernel"].get_value()
    assert "fsdp" in str(kernel.sharding.spec)
