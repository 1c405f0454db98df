"""The shared attention core (`layers.attention` on `jax.nn.dot_product_attention`) and the
stacked-layer helpers: one traced layer per stack, the same numbers as layer-by-layer."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from cfjax.models import layers
from cfjax.models.chain import Chain, ChainConfig
from cfjax.models.flow import Flow, FlowConfig


def _reference(q, k, v, mask):
    """softmax(q k^T / sqrt(hd)) v in float64 NumPy; masked keys get weight 0."""
    q, k, v = (np.asarray(a, np.float64) for a in (q, k, v))
    logits = np.einsum("...qhd,...khd->...hqk", q, k) / np.sqrt(q.shape[-1])
    if mask is not None:
        logits = np.where(np.asarray(mask)[..., None, None, :], logits, -np.inf)
    w = np.exp(logits - logits.max(-1, keepdims=True))
    w = w / w.sum(-1, keepdims=True)
    return np.einsum("...hqk,...khd->...qhd", w, v)


@pytest.mark.parametrize("batch", [(), (2,), (2, 3)])
def test_attention_matches_the_softmax_formula(batch):
    rng = np.random.default_rng(0)
    q = rng.standard_normal(batch + (4, 2, 8)).astype(np.float32)
    k = rng.standard_normal(batch + (5, 2, 8)).astype(np.float32)
    v = rng.standard_normal(batch + (5, 2, 8)).astype(np.float32)
    mask = np.ones(batch + (5,), bool)
    mask[..., 3:] = False
    for m in (None, mask):
        got = jax.jit(layers.attention)(q, k, v, m)
        assert got.shape == q.shape and got.dtype == jnp.float32
        np.testing.assert_allclose(got, _reference(q, k, v, m), atol=2e-6, rtol=2e-6)
    # padding keys change nothing: the same as dropping them
    cut = layers.attention(q, k[..., :3, :, :], v[..., :3, :, :])
    np.testing.assert_allclose(layers.attention(q, k, v, mask), cut, atol=2e-6)


def test_attention_fully_masked_is_the_mean_and_bad_shapes_are_named():
    rng = np.random.default_rng(1)
    q = rng.standard_normal((3, 2, 4)).astype(np.float32)
    k, v = (rng.standard_normal((5, 2, 4)).astype(np.float32) for _ in range(2))
    out = layers.attention(q, k, v, np.zeros((5,), bool))
    np.testing.assert_allclose(out, np.broadcast_to(v.mean(0), out.shape), atol=1e-6)
    with pytest.raises(ValueError, match="attention: mask"):
        layers.attention(q, k, v, np.ones((4,), bool))
    with pytest.raises(ValueError, match="attention: query"):
        layers.attention(q[None], k, v)


def test_attention_dropout_is_keyed():
    rng = np.random.default_rng(2)
    q, k, v = (rng.standard_normal((2, 6, 2, 4)).astype(np.float32) for _ in range(3))
    key = jax.random.key(0)
    a, b = (layers.attention(q, k, v, None, 0.5, key) for _ in range(2))
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, layers.attention(q, k, v))
    np.testing.assert_array_equal(
        layers.attention(q, k, v, None, 0.5, None), layers.attention(q, k, v)
    )


@pytest.fixture
def per_head_always(monkeypatch):
    """Every `attention` call without dropout takes the per-head path (CPU)."""
    assert jax.default_backend() == "cpu"
    monkeypatch.setattr(layers, "PER_HEAD_MIN_KEYS", 1)


@pytest.mark.parametrize("batch", [(), (2,), (2, 3)])
def test_per_head_attention_is_the_same_function(batch, per_head_always):
    rng = np.random.default_rng(3)
    q = rng.standard_normal(batch + (4, 3, 8)).astype(np.float32)
    k = 3.0 * rng.standard_normal(batch + (7, 3, 8)).astype(np.float32)
    v = rng.standard_normal(batch + (7, 3, 8)).astype(np.float32)
    mask = rng.random(batch + (7,)) < 0.6
    mask[..., 0] = True
    jaxpr = str(jax.make_jaxpr(layers.attention)(q, k, v, mask))
    assert "scan" in jaxpr  # the per-head path ran (the fused one has no loop)
    for m in (None, mask):
        got = jax.jit(layers.attention)(q, k, v, m)
        assert got.shape == q.shape and got.dtype == jnp.float32
        np.testing.assert_allclose(got, _reference(q, k, v, m), atol=2e-6, rtol=2e-6)
    # a query whose keys are all masked gets the mean of the values, as the fused path
    none = np.zeros(batch + (7,), bool)
    np.testing.assert_allclose(
        layers.attention(q, k, v, none), np.broadcast_to(v.mean(-3, keepdims=True), q.shape),
        atol=1e-6,
    )  # fmt: skip


def test_per_head_attention_under_vmap_bf16_and_gradients(monkeypatch):
    """Modes vmapped over shared keys (the Flow's cross-attention), bfloat16 values, and the
    gradients of every input: the per-head path against the fused one."""
    rng = np.random.default_rng(4)
    q = rng.standard_normal((5, 4, 2, 8)).astype(np.float32)  # 5 modes
    k, v = (rng.standard_normal((9, 2, 8)).astype(np.float32) for _ in range(2))
    mask = np.arange(9) < 7

    def run(q, k, v):
        return jax.vmap(lambda qq: layers.attention(qq, k, v, mask))(q)

    def loss(q, k, v):
        return jnp.sum(jnp.sin(run(q, k, v)))

    results = {}
    for name, threshold in (("fused", 10**9), ("per_head", 1)):
        monkeypatch.setattr(layers, "PER_HEAD_MIN_KEYS", threshold)
        f = lambda *a: run(*a)  # noqa: E731  (a new function: jit caches by function)
        g = lambda *a: jax.grad(loss, argnums=(0, 1, 2))(*a)  # noqa: E731
        bf = [a.astype(jnp.bfloat16) for a in (q, k, v)]
        results[name] = (jax.jit(f)(q, k, v), jax.jit(g)(q, k, v), jax.jit(f)(*bf))
    (out_f, grad_f, bf_f), (out_p, grad_p, bf_p) = results["fused"], results["per_head"]
    np.testing.assert_allclose(out_p, out_f, atol=2e-6)
    for a, b in zip(grad_p, grad_f):
        np.testing.assert_allclose(a, b, atol=1e-5)
    assert bf_p.dtype == jnp.bfloat16
    np.testing.assert_allclose(
        np.float32(bf_p), np.float32(bf_f), atol=3e-2
    )  # bfloat16: 8 bits of mantissa, different rounding points


def test_per_head_attention_gradient_matches_finite_differences(per_head_always):
    from jax.test_util import check_grads

    rng = np.random.default_rng(5)
    with jax.enable_x64(True):
        q, k, v = (rng.standard_normal(s) for s in ((2, 3, 2, 4), (2, 6, 2, 4), (2, 6, 2, 4)))
        mask = np.arange(6) < 5

        def f(q, k, v):
            return layers.attention(q, k, v, np.broadcast_to(mask, (2, 6)))

        check_grads(f, (q, k, v), order=2, modes=("rev",), atol=1e-6, rtol=1e-6)


def test_per_head_attention_is_chosen_by_key_length():
    rng = np.random.default_rng(6)
    q = rng.standard_normal((2, 2, 4)).astype(np.float32)
    for length, per_head in (
        (layers.PER_HEAD_MIN_KEYS - 1, False),
        (layers.PER_HEAD_MIN_KEYS, True),
    ):
        k = np.zeros((length, 2, 4), np.float32)
        jaxpr = str(jax.make_jaxpr(layers.attention)(q, k, k))
        assert ("scan" in jaxpr) == per_head, length


def _count_dots(fn, *args) -> int:
    return str(jax.make_jaxpr(fn)(*args)).count("dot_general")


def test_one_traced_layer_per_stack():
    """The DiT blocks and the Chain's layers are scanned / vmapped, not unrolled: the traced
    program has as many matmuls for 4 layers as for 1."""

    def flow_dots(num_blocks):
        cfg = FlowConfig(d_model=16, num_heads=2, d_ffn=32, num_blocks=num_blocks, vlm_dim=8)
        g, s = nnx.split(nnx.eval_shape(lambda: Flow(cfg, rngs=nnx.Rngs(0))))

        def run(s, z, vlm):
            return nnx.merge(g, s)(z, jnp.zeros((1,), jnp.int32), jnp.zeros((1, 11)), vlm)

        z = jax.ShapeDtypeStruct((1, 2, 8, 3), jnp.float32)
        return _count_dots(run, s, z, jax.ShapeDtypeStruct((1, 3, 8), jnp.float32))

    def chain_dots(refiner_layers):
        cfg = ChainConfig(d_model=16, d_ffn=32, num_heads=2, num_modes=2, num_poses=2,
                          num_refiner_layers=refiner_layers, dropout_rate=0.0)  # fmt: skip
        g, s = nnx.split(nnx.eval_shape(lambda: Chain(cfg, rngs=nnx.Rngs(0))))
        tok = jax.ShapeDtypeStruct((1, 1, 16), jnp.float32)
        scene = jax.ShapeDtypeStruct((1, 3, 16), jnp.float32)
        return _count_dots(lambda s, t, c: nnx.merge(g, s)(t, c).proposal_list, s, tok, scene)

    assert flow_dots(1) == flow_dots(4)
    assert chain_dots(1) == chain_dots(4)


def test_scan_layers_equals_layer_by_layer():
    def make(r):
        return layers.TransformerBlock(8, 2, rngs=r)

    stack = layers.stack_layers(make, 3, nnx.Rngs(0))
    assert layers.num_layers(stack) == 3 and layers.stack_layers(make, 0, nnx.Rngs(0)) is None
    rng = np.random.default_rng(3)
    x, ctx = rng.standard_normal((2, 4, 8)), rng.standard_normal((2, 5, 8))
    x, ctx = jnp.asarray(x, jnp.float32), jnp.asarray(ctx, jnp.float32)
    scanned, ys = layers.scan_layers(stack, lambda blk, h, _: (blk(h, ctx), h), x)
    want = x
    for i in range(3):
        np.testing.assert_allclose(ys[i], want, atol=1e-6)
        want = layers.layer_at(stack, i)(want, ctx)
    np.testing.assert_allclose(scanned, want, atol=1e-6)
    # the layers differ: each drew its own initial values
    k = stack.mlp.fc1.kernel[...]
    assert not np.allclose(k[0], k[1])
    remat, _ = layers.scan_layers(stack, lambda blk, h, _: (blk(h, ctx), None), x, remat=True)
    np.testing.assert_allclose(remat, scanned, atol=1e-6)
