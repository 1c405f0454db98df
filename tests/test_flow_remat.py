"""Rematerialised DiT blocks give the same loss and gradients as stored activations."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from cfjax.models.flow import Flow, FlowConfig
from cfjax.models.layers import jit_init


def test_remat_matches_plain_gradients():
    cfg = FlowConfig(d_model=32, num_heads=4, d_ffn=64, num_blocks=2, vlm_dim=16)
    flow = jit_init(lambda: Flow(cfg, rngs=nnx.Rngs(0)))
    # Non-zero adaLN / output weights so that gradients reach every block.
    state = nnx.state(flow, nnx.Param)
    state = jax.tree.map(lambda x: x + 0.05 * jnp.cos(jnp.arange(x.size).reshape(x.shape)), state)
    graph_plain = nnx.graphdef(flow)
    flow.config = dataclasses.replace(cfg, remat=True)  # same weights, remat on
    graph_remat = nnx.graphdef(flow)
    k1, k2, k3 = jax.random.split(jax.random.key(0), 3)
    noisy = jax.random.normal(k1, (2, 3, 8, 3))
    vlm = jax.random.normal(k2, (2, 5, 16))
    ego = jax.random.normal(k3, (2, 11))
    t = jnp.array([10, 500])

    def loss(graphdef, params):
        model = nnx.merge(graphdef, params)
        return jnp.sum(model(noisy, t, ego, vlm) ** 2)

    l_plain, g_plain = jax.jit(jax.value_and_grad(loss, 1), static_argnums=0)(graph_plain, state)
    l_remat, g_remat = jax.jit(jax.value_and_grad(loss, 1), static_argnums=0)(graph_remat, state)
    np.testing.assert_allclose(l_remat, l_plain, rtol=1e-6)
    for a, b in zip(jax.tree.leaves(g_plain), jax.tree.leaves(g_remat), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    assert float(l_plain) > 0
