"""Kinematics on a sharded batch: runs in its own process with 8 fake CPU devices.

`make test` runs this file with XLA_FLAGS=--xla_force_host_platform_device_count=8.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from cfjax import kinematics as K

pytestmark = pytest.mark.multidevice


def test_sharded_rollout_equals_single_device():
    assert jax.device_count() == 8, "run with XLA_FLAGS=--xla_force_host_platform_device_count=8"
    mesh = jax.make_mesh((8,), ("data",))
    key = jax.random.key(0)
    # Per-column scale as (1, 1, 1, 2): the suite runs with implicit rank promotion as an error.
    scale = jnp.array([1.0, 0.2]).reshape(1, 1, 1, 2)
    controls = jax.random.normal(key, (16, 64, 8, 2)) * scale
    speed0 = jax.random.uniform(jax.random.key(1), (16, 1), maxval=15.0)
    expected = K.rollout_unicycle(speed0, controls)
    spec = NamedSharding(mesh, P("data"))
    sharded = jax.jit(K.rollout_unicycle, out_shardings=(spec, spec))(
        jax.device_put(speed0, spec), jax.device_put(controls, spec)
    )
    assert sharded[0].sharding.is_equivalent_to(spec, 4)
    for a, b in zip(expected, sharded):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)
