"""Shared building blocks with PyTorch-compatible numerics and parameter layouts.

Conventions (the parameter layouts of the official PyTorch modules):
- `nnx.Linear` kernels are (in, out): the transpose of a torch `Linear.weight` (out, in).
- `MultiheadAttention` keeps torch's packed input projection: one (D, 3D) kernel whose
  columns are [W_q | W_k | W_v]; head h uses features h*D/H ... (h+1)*D/H - 1; the softmax
  scale is 1/sqrt(D/H).
- Attention runs on `jax.nn.dot_product_attention` (XLA or cuDNN chooses the kernel; on a CPU
  a long context runs one head at a time, which keeps the logits in the cache); the
  projections around it keep torch's layouts.
- GELU is exact (erf), as `torch.nn.GELU()`; `jax.nn.gelu` defaults to the tanh form.
- Affine LayerNorms use eps 1e-5 (torch default) and the two-pass variance.
- `GRUCell` follows torch's gate order (r, z, n) and keeps both bias vectors.

Dropout is functional: every stochastic layer takes a `dropout_key` (a PRNG key, or None for
evaluation), so modules hold no RNG state and can run inside `lax.scan`.

Compute dtype: every module takes `dtype`, the dtype of its activations and matmuls (nnx's
`dtype=`), None to compute in the dtype of the parameters and inputs (float32; float64 in
the x64 parity tests). Parameters are always created in float32. With a lower-precision
dtype (bfloat16) the softmax and LayerNorm statistics still run in at least float32
(`at_least_f32`; nnx.LayerNorm computes its mean and variance in float32 by itself).
Configs name the dtype as a string (`COMPUTE_DTYPES`); `compute_dtype` maps it to nnx's.

Identical layers (DiT blocks, AR decoders, refiner / scorer / ViT layers) are built once with
their parameters stacked on a leading layer axis (`stack_layers`) and applied with one
`lax.scan` (`scan_layers`) or `vmap` (`map_layers`), so XLA compiles one layer, not L copies.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx
from jax import lax
from jaxtyping import Array, Bool, Float

TORCH_LN_EPS = 1e-5

# The compute dtypes a model config may name. "float32" means no casting at all: the model
# computes in its parameters' dtype, exactly as before the option existed.
COMPUTE_DTYPES = ("float32", "bfloat16")


def check_compute_dtype(dtype: str, owner: str) -> None:
    """Raise a ValueError naming `owner` unless `dtype` is one of `COMPUTE_DTYPES`."""
    if dtype not in COMPUTE_DTYPES:
        raise ValueError(
            f"{owner}.dtype: got {dtype!r}, wanted one of {', '.join(map(repr, COMPUTE_DTYPES))}"
        )


def compute_dtype(dtype: str) -> jnp.dtype | None:
    """nnx's `dtype=` for a config's compute dtype: None for "float32" (follow the
    parameters and inputs), jnp.bfloat16 for "bfloat16"."""
    check_compute_dtype(dtype, "compute_dtype")
    return None if dtype == "float32" else jnp.dtype(dtype)


def cast(x: Array, dtype: jnp.dtype | None) -> Array:
    """x in the compute dtype; unchanged when `dtype` is None."""
    return x if dtype is None else x.astype(dtype)


def at_least_f32(x: Array) -> Array:
    """x promoted to at least float32 (bfloat16 -> float32; float32 / float64 unchanged), for
    numerically sensitive work: softmax, normalisation statistics, kinematics, losses, the
    diffusion arithmetic. Accepts anything `jnp.asarray` does."""
    x = jnp.asarray(x)
    return x.astype(jnp.promote_types(x.dtype, jnp.float32))


def gelu(x: Array) -> Array:
    """Exact GELU x * Phi(x), matching `torch.nn.GELU()`."""
    return jax.nn.gelu(x, approximate=False)


def dropout(x: Array, rate: float, key: jax.Array | None) -> Array:
    """Inverted dropout; identity when `key` is None or `rate` is 0 (evaluation)."""
    if key is None or rate <= 0.0:
        return x
    keep = jax.random.bernoulli(key, 1.0 - rate, x.shape)
    return jnp.where(keep, x / (1.0 - rate), jnp.zeros_like(x))


def split_key(key: jax.Array | None, num: int) -> list[jax.Array | None]:
    """`jax.random.split` that passes None (no dropout) through."""
    if key is None:
        return [None] * num
    return list(jax.random.split(key, num))


def attention(
    query: Float[Array, "*B T H hd"],
    keys: Float[Array, "*B S H hd"],
    values: Float[Array, "*B S H hd"],
    mask: Bool[Array, "*B S"] | None = None,
    dropout_rate: float = 0.0,
    dropout_key: jax.Array | None = None,
) -> Float[Array, "*B T H hd"]:
    """softmax(q k^T / sqrt(hd)) v per head, keys where `mask` is False left out.

    `jax.nn.dot_product_attention` (implementation None: XLA, or cuDNN flash attention on
    GPU where the shapes allow); the logits and the softmax run in at least float32, the
    weights go back to the values' dtype. Leading batch axes `*B` (none, one or more) are
    shared by query, keys, values and mask. A query whose keys are all masked gets the mean
    of the values (uniform weights), as torch's masked softmax with a finite fill.

    Two cases form the weights explicitly instead, since `dot_product_attention` cannot do
    them: dropout (`dropout_key` given and `dropout_rate` > 0, training), which drops
    attention weights as torch's `MultiheadAttention` does; and float64 inputs (the x64
    parity and gradient tests), whose softmax `dot_product_attention` would run in float32.
    On a CPU, without dropout, a context of at least `PER_HEAD_MIN_KEYS` keys runs one head
    at a time (`_attention_per_head`): the same function, about twice as fast at 2800 keys,
    because the logits stay in the cache.
    """
    batch = query.shape[:-3]
    if keys.shape[:-3] != batch or values.shape != keys.shape:
        raise ValueError(
            f"attention: query {query.shape}, keys {keys.shape}, values {values.shape}: wanted "
            "(*B, T, H, hd), (*B, S, H, hd), (*B, S, H, hd) with the same *B"
        )
    if mask is not None and mask.shape != keys.shape[:-2]:
        raise ValueError(f"attention: mask {mask.shape}, wanted {keys.shape[:-2]} (*B, S)")
    drop = dropout_key is not None and dropout_rate > 0.0
    if not drop and keys.shape[-3] >= PER_HEAD_MIN_KEYS and jax.default_backend() == "cpu":
        return _attention_per_head(query, keys, values, mask)
    if drop or jnp.dtype(query.dtype) == jnp.float64:
        scale = 1.0 / math.sqrt(query.shape[-1])
        logits = at_least_f32(jnp.einsum("...qhd,...khd->...hqk", query, keys) * scale)
        if mask is not None:
            logits = jnp.where(mask[..., None, None, :], logits, jnp.finfo(logits.dtype).min)
        weights = jax.nn.softmax(logits, axis=-1).astype(values.dtype)
        weights = dropout(weights, dropout_rate, dropout_key)
        return jnp.einsum("...hqk,...khd->...qhd", weights, values)
    # dot_product_attention takes (B, T, H, hd) or (T, H, hd): fold the batch axes into one
    flat = (-1,) if batch else ()
    q, k, v = (a.reshape(flat + a.shape[-3:]) for a in (query, keys, values))
    if mask is not None:  # (B, 1, 1, S): the same keys for every head and query
        mask = mask.reshape(flat + (1, 1, mask.shape[-1]))
    out = jax.nn.dot_product_attention(q, k, v, mask=mask, implementation=None)
    return out.reshape(query.shape[:-1] + (values.shape[-1],))


# Key length from which `attention` runs one head at a time on a CPU (`_attention_per_head`).
# Below it the fused path is as fast (the Flow at 256 keys); at 512 keys one head at a time
# is ~15 % faster, at 2800 about 2x (the paper-size Flow on the 2-core dev box).
PER_HEAD_MIN_KEYS = 512


def _attention_per_head(
    query: Float[Array, "*B T H hd"],
    keys: Float[Array, "*B S H hd"],
    values: Float[Array, "*B S H hd"],
    mask: Bool[Array, "*B S"] | None,
) -> Float[Array, "*B T H hd"]:
    """`attention` as a `lax.map` over the heads, the softmax formed explicitly:

        out_h = (exp(l_h - max l_h) v_h) / sum exp(l_h - max l_h),  l_h = q_h k_h^T / sqrt(hd)

    Why: on a CPU the logits of all heads of a long context do not fit in the cache (the
    Flow's cross-attention at the paper size: 64 modes x 8 poses x 8 heads x 2800 keys in
    float32 is 46 MB against a 36 MB L3), so every pass of the softmax streams them through
    main memory. One head at a time holds 1/H of them. Under `vmap` (over modes or samples)
    each head's step carries the whole batch, so its tile is (batch, T, S) for one head.
    Normalising after the product with the values saves one more pass over the logits. The
    logits and the sums are in at least float32; the unnormalised weights are cast to the
    values' dtype for their product, as the fused path casts its weights.
    """
    scale = 1.0 / math.sqrt(query.shape[-1])

    def one_head(qkv):
        q, k, v = qkv  # (*B, T, hd), (*B, S, hd), (*B, S, hd)
        logits = at_least_f32(jnp.einsum("...qd,...kd->...qk", q, k)) * scale
        if mask is not None:
            logits = jnp.where(mask[..., None, :], logits, jnp.finfo(logits.dtype).min)
        # the shift cancels in the ratio, so it needs no gradient
        peak = lax.stop_gradient(jnp.max(logits, axis=-1, keepdims=True))
        weights = jnp.exp(logits - peak)
        out = jnp.einsum("...qk,...kd->...qd", weights.astype(v.dtype), v)
        return (out / jnp.sum(weights, axis=-1, keepdims=True)).astype(v.dtype)

    heads_first = [jnp.moveaxis(a, -2, 0) for a in (query, keys, values)]
    return jnp.moveaxis(lax.map(one_head, heads_first), 0, -2)


# torch's default Linear init, U(+-1/sqrt(fan_in)) for the kernel. Uniform draws are also far
# cheaper to compile than the truncated normal of `nnx.Linear`'s default.
TORCH_KERNEL_INIT = jax.nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")


def linear(
    in_features: int,
    out_features: int,
    *,
    rngs: nnx.Rngs,
    use_bias: bool = True,
    kernel_init=TORCH_KERNEL_INIT,
    dtype: jnp.dtype | None = None,
) -> nnx.Linear:
    """`nnx.Linear` with kernel (in, out), torch's default kernel init and a zero bias;
    float32 parameters, `dtype` the compute dtype (None: the inputs' and parameters')."""
    return nnx.Linear(
        in_features, out_features, use_bias=use_bias, kernel_init=kernel_init, dtype=dtype,
        rngs=rngs,
    )  # fmt: skip


def layer_norm(
    features: int,
    *,
    rngs: nnx.Rngs,
    eps: float = TORCH_LN_EPS,
    affine: bool = True,
    dtype: jnp.dtype | None = None,
) -> nnx.LayerNorm:
    """LayerNorm with torch numerics (two-pass variance); `affine=False` has no parameters.

    `dtype` is the output dtype; nnx computes the mean and variance in at least float32.
    """
    return nnx.LayerNorm(
        features,
        epsilon=eps,
        use_bias=affine,
        use_scale=affine,
        use_fast_variance=False,
        dtype=dtype,
        rngs=rngs,
    )


def sincos_embedding(positions: Float[Array, "*N"], dim: int) -> Float[Array, "*N D"]:
    """[sin(p f_0..f_{D/2-1}), cos(p f_0..)] with f_i = exp(-ln(10000) i / (D/2)).

    Sines first, then cosines, no interleaving (the release's `SinCosTimePosEmb` and the
    DiT's timestep sinusoid). Computed in float32 like torch, whatever the input dtype.
    """
    if dim % 2:
        raise ValueError(f"sincos_embedding: dim must be even, got {dim}")
    half = dim // 2
    freqs = jnp.exp(-math.log(10000.0) * jnp.arange(half, dtype=jnp.float32) / half)
    positions = jnp.asarray(positions, jnp.float32)
    angles = positions[..., None] * freqs.reshape((1,) * positions.ndim + (half,))
    return jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], -1)


class MLP(nnx.Module):
    """fc2(act(fc1(x))) with dropout after the activation (torch `Sequential` / timm `Mlp`)."""

    def __init__(
        self,
        in_features: int,
        hidden_features: int,
        out_features: int,
        *,
        activation=gelu,
        dropout_rate: float = 0.0,
        dtype: jnp.dtype | None = None,
        rngs: nnx.Rngs,
    ):
        self.fc1 = linear(in_features, hidden_features, dtype=dtype, rngs=rngs)
        self.fc2 = linear(hidden_features, out_features, dtype=dtype, rngs=rngs)
        self.activation = activation
        self.dropout_rate = dropout_rate

    def __call__(self, x: Float[Array, "... Din"], dropout_key=None) -> Float[Array, "... Dout"]:
        h = dropout(self.activation(self.fc1(x)), self.dropout_rate, dropout_key)
        return self.fc2(h)


class MultiheadAttention(nnx.Module):
    """`torch.nn.MultiheadAttention` (batch-first, no bias_kv, same q/k/v width).

    softmax((x W_q + b_q)(c W_k + b_k)^T / sqrt(D/H)) (c W_v + b_v), heads concatenated,
    then `out_proj`. Dropout (rate `dropout_rate`) acts on the attention weights, as torch.
    `project_kv` / `attend` split the call so that a context shared by many queries (the
    scene tokens over the Chain's time steps) is projected once.
    """

    def __init__(
        self,
        d_model: int,
        num_heads: int,
        *,
        dropout_rate: float = 0.0,
        dtype: jnp.dtype | None = None,
        rngs,
    ):
        if d_model % num_heads:
            raise ValueError(
                f"MultiheadAttention: d_model {d_model} not divisible by num_heads {num_heads}"
            )
        self.d_model = d_model
        self.num_heads = num_heads
        self.dropout_rate = dropout_rate
        self.dtype = dtype
        self.in_proj = linear(d_model, 3 * d_model, dtype=dtype, rngs=rngs)
        self.out_proj = linear(d_model, d_model, dtype=dtype, rngs=rngs)

    def _heads(self, x: Array) -> Array:
        return x.reshape(x.shape[:-1] + (self.num_heads, self.d_model // self.num_heads))

    def _project(self, x: Array, part: int) -> Array:
        d = self.d_model
        kernel = self.in_proj.kernel[...][:, part * d : (part + 1) * d]
        bias = self.in_proj.bias[...][part * d : (part + 1) * d]
        x, kernel, bias = (cast(a, self.dtype) for a in (x, kernel, bias))
        # bias as (1, ..., 1, D): no implicit rank promotion (the suite makes it an error)
        return self._heads(x @ kernel + bias.reshape((1,) * (x.ndim - 1) + (-1,)))

    def project_kv(
        self, context: Float[Array, "*B N D"]
    ) -> tuple[Float[Array, "*B N H hd"], Float[Array, "*B N H hd"]]:
        """Keys and values of the context, split into heads."""
        return self._project(context, 1), self._project(context, 2)

    def attend(
        self,
        query: Float[Array, "*B Q D"],
        keys: Float[Array, "*B N H hd"],
        values: Float[Array, "*B N H hd"],
        mask: Bool[Array, "*B N"] | None = None,
        dropout_key: jax.Array | None = None,
    ) -> Float[Array, "*B Q D"]:
        """Attention of `query` over projected keys / values; `mask` True = attend."""
        q = self._project(query, 0)
        out = attention(q, keys, values, mask, self.dropout_rate, dropout_key)
        return self.out_proj(out.reshape(out.shape[:-2] + (self.d_model,)))

    def __call__(
        self,
        query: Float[Array, "*B Q D"],
        context: Float[Array, "*B N D"] | None = None,
        mask: Bool[Array, "*B N"] | None = None,
        dropout_key: jax.Array | None = None,
    ) -> Float[Array, "*B Q D"]:
        """Cross-attention to `context` (self-attention when it is None)."""
        keys, values = self.project_kv(query if context is None else context)
        return self.attend(query, keys, values, mask, dropout_key)


class GRUCell(nnx.Module):
    """`torch.nn.GRUCell`, gate order (r, z, n), separate input and hidden biases.

    r = sigma(W_ir x + b_ir + W_hr h + b_hr), z = sigma(W_iz x + b_iz + W_hz h + b_hz),
    n = tanh(W_in x + b_in + r (W_hn h + b_hn)), h' = (1 - z) n + z h.
    """

    def __init__(
        self,
        in_features: int,
        hidden_features: int,
        *,
        dtype: jnp.dtype | None = None,
        rngs: nnx.Rngs,
    ):
        self.hidden_features = hidden_features
        self.input_proj = linear(in_features, 3 * hidden_features, dtype=dtype, rngs=rngs)
        self.hidden_proj = linear(hidden_features, 3 * hidden_features, dtype=dtype, rngs=rngs)

    def __call__(
        self, x: Float[Array, "... Din"], h: Float[Array, "... D"]
    ) -> Float[Array, "... D"]:
        gi_r, gi_z, gi_n = jnp.split(self.input_proj(x), 3, axis=-1)
        gh_r, gh_z, gh_n = jnp.split(self.hidden_proj(h), 3, axis=-1)
        r = jax.nn.sigmoid(gi_r + gh_r)
        z = jax.nn.sigmoid(gi_z + gh_z)
        n = jnp.tanh(gi_n + r * gh_n)
        return (1.0 - z) * n + z * h


class TransformerBlock(nnx.Module):
    """The DrivoR layer (release `layers/transformer.py::TransformerBlock`), pre-norm:

    x <- x + MHA_self(LN_a(x))                       (over the K modes)
    x <- x + MHA_cross(LN_q(x), LN_kv(context))      (to scene or VLM tokens)
    x <- x + fc2(GELU(fc1(LN_m(x))))                 (hidden width mlp_ratio * D)

    LayerScale and DropPath are identities in the release's configs (`refiner_ls_values` 0),
    so they are not modelled.
    """

    def __init__(
        self,
        d_model: int,
        num_heads: int,
        *,
        mlp_ratio: int = 4,
        dtype: jnp.dtype | None = None,
        rngs: nnx.Rngs,
    ):
        self.self_attn_norm = layer_norm(d_model, dtype=dtype, rngs=rngs)
        self.self_attn = MultiheadAttention(d_model, num_heads, dtype=dtype, rngs=rngs)
        self.cross_attn_norm_q = layer_norm(d_model, dtype=dtype, rngs=rngs)
        self.cross_attn_norm_kv = layer_norm(d_model, dtype=dtype, rngs=rngs)
        self.cross_attn = MultiheadAttention(d_model, num_heads, dtype=dtype, rngs=rngs)
        self.mlp_norm = layer_norm(d_model, dtype=dtype, rngs=rngs)
        self.mlp = MLP(d_model, mlp_ratio * d_model, d_model, dtype=dtype, rngs=rngs)

    def __call__(
        self,
        x: Float[Array, "B K D"],
        context: Float[Array, "B N D"],
        context_mask: Bool[Array, "B N"] | None = None,
    ) -> Float[Array, "B K D"]:
        x = x + self.self_attn(self.self_attn_norm(x))
        x = x + self.cross_attn(
            self.cross_attn_norm_q(x), self.cross_attn_norm_kv(context), mask=context_mask
        )
        return x + self.mlp(self.mlp_norm(x))


def count_params(module: nnx.Module) -> int:
    """Number of scalars in the module's `nnx.Param` variables (LoRA weights included)."""
    return int(sum(x.size for x in jax.tree.leaves(nnx.state(module, nnx.Param))))


def jit_init(factory):
    """Build `factory()` (a zero-argument module constructor) with its initialisers compiled
    as one XLA program instead of one eager dispatch per parameter; returns the module.

    Same parameters as calling `factory()` directly (same RNG streams).
    """
    graphdef, _ = nnx.split(nnx.eval_shape(factory))
    state = jax.jit(lambda: nnx.split(factory())[1])()
    return nnx.merge(graphdef, state)


# ----------------------------------------------------------------------------- stacked layers


def stack_layers(factory: Callable[[nnx.Rngs], nnx.Module], num: int, rngs: nnx.Rngs):
    """`num` layers `factory(rngs)` as one module whose parameters carry a leading layer axis
    (num, ...); each layer draws its own initial values. None when `num` is 0."""
    if num == 0:
        return None

    @nnx.split_rngs(splits=num)
    @nnx.vmap(in_axes=(0,), out_axes=0, axis_size=num)
    def make(rngs):
        return factory(rngs)

    return make(rngs)


def num_layers(stack) -> int:
    """Length of the layer axis of a `stack_layers` module (0 for None)."""
    if stack is None:
        return 0
    return int(jax.tree.leaves(nnx.state(stack))[0].shape[0])


def layer_at(stack: nnx.Module, index: int) -> nnx.Module:
    """Layer `index` of a `stack_layers` module, as a module of its own (a copy)."""
    graphdef, state = nnx.split(stack)
    return nnx.merge(graphdef, jax.tree.map(lambda a: a[index], state))


def scan_layers(
    stack: nnx.Module | None,
    body: Callable[[nnx.Module, Any, Any], tuple[Any, Any]],
    carry,
    xs=None,
    *,
    remat: bool = False,
):
    """`lax.scan` of carry, y = body(layer_i, carry, xs_i) over the layers of a
    `stack_layers` module, in order; returns (carry, ys stacked on a leading layer axis).

    remat: rematerialise each layer in the backward pass (`jax.checkpoint` of the body):
    its activations are recomputed instead of stored. With no layers (None) the carry is
    returned unchanged and ys is None.
    """
    if stack is None:
        return carry, None
    graphdef, state = nnx.split(stack)

    def step(carry, inputs):
        params, x = inputs
        return body(nnx.merge(graphdef, params), carry, x)

    if remat:
        step = jax.checkpoint(step)
    return lax.scan(step, carry, (state, xs))


def map_layers(stack: nnx.Module, fn: Callable[[nnx.Module, Any], Any], xs=None):
    """`vmap` of fn(layer_i, xs_i) over the layers of a `stack_layers` module: every layer on
    its own inputs at once (for layers that do not feed each other)."""
    graphdef, state = nnx.split(stack)
    return jax.vmap(lambda params, x: fn(nnx.merge(graphdef, params), x))(state, xs)
