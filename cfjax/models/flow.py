"""The Flow: a residual DiT that denoises per-mode corrections to the Chain's proposals.

Denoiser (the official release's `DiffusionTrajectoryDecoder`), for one sample with timestep
t, ego status e (11,), VLM hidden states H (L, H_vlm) with validity mask m (L,), and per mode
k a noisy residual z_k (P, 3):

    c      = TimeMLP(sinus(t)) + EgoMLP(e[3:11])                       condition (D,)
    V      = Linear(H_vlm -> D)(H);   vbar = masked mean of V over L   VLM tokens (L, D), (D,)
    (with `scene_tokens`, V = [Linear(D -> D)(scene tokens) ; V]: the BEV + VLM context)
    x      = Linear(2D -> D)([ActionEnc(z_k, sinus(t)) + PosEmb ; vbar])  waypoint tokens (P, D)
    block  x <- x + g1 SelfAttn(mod(x; s1, k1))
             x <- x + g2 CrossAttn(mod(x; s2, k2), V)
             x <- x + g3 FFN(mod(x; s3, k3)),    (s1,k1,g1,...,s3,k3,g3) = Linear(SiLU(c))
    eps_k  = Linear(D -> 3)(mod(x; s, k)),      (s, k) = Linear(SiLU(c))

with mod(x; s, k) = LN(x) (1 + k) + s (LN without affine parameters, eps 1e-6). Attention has
no q/k/v bias, RMSNorm over head_dim on q and k (before RoPE), rotate-half RoPE over the
waypoint positions on q and k in self-attention and on q only in cross-attention.
With `use_proposal_tokens` (the paper; the release leaves it off), P proposal tokens join the
sequence: self-attention and FFN run over all 2P tokens, cross-attention over the first P.

Unlike the release, the VLM padding mask is honoured in the mean-pool and in cross-attention
(`honour_vlm_mask`; off reproduces the release). The VLM keys and values depend only on the
sample, so `encode_context` projects them once per sample and block; `denoise` reuses them for
all K modes (vmapped) and all N denoising steps (scanned). The blocks' parameters are stacked
on a leading block axis and applied with one `lax.scan` (`layers.scan_layers`).

With a bfloat16 compute dtype (`FlowConfig.dtype`) the tokens, modulations, context and matmuls
run in bfloat16 over float32 parameters; the LayerNorm / RMSNorm statistics, the softmax and
RoPE run in float32, and `denoise` returns its prediction in float32, so the diffusion
arithmetic (`cfjax.diffusion`) and the losses stay in float32.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, Literal

import jax
import jax.numpy as jnp
from flax import nnx, struct
from jaxtyping import Array, Bool, Float, Int

from cfjax import diffusion
from cfjax.kinematics.datatypes import EGO_STATUS_DIM
from cfjax.models.layers import (
    at_least_f32,
    attention,
    cast,
    check_compute_dtype,
    compute_dtype,
    gelu,
    map_layers,
    scan_layers,
    sincos_embedding,
    stack_layers,
)
from cfjax.validation import check_arrays, check_dataclass

EGO_FEATURE_START = 3  # the DiT's ego condition is ego_status[3:11] (velocity, accel, command)
DIT_NORM_EPS = 1e-6  # DiT LayerNorms (no affine parameters) and q/k RMSNorms
AFFINE_NORM_EPS = 1e-5  # every affine LayerNorm (torch default)


@dataclasses.dataclass(frozen=True)
class FlowConfig:
    """Flow (residual DiT) hyper-parameters; defaults are the paper / stage-2 release sizes.

    Attributes:
      d_model: token width D.
      num_heads: attention heads (head_dim = D / heads, even for RoPE).
      d_ffn: hidden width of the block FFN and of the ego MLP.
      num_blocks: DiT blocks.
      num_poses: P, waypoints per trajectory.
      vlm_dim: H_vlm, width of the VLM hidden states.
      scene_tokens: the context also holds the BEV scene tokens (B, N, D), projected by their
        own Linear(D -> D) and put before the VLM tokens (always valid): the "BEV + VLM"
        Flow. False (the release): the context is the VLM tokens alone.
      use_proposal_tokens: condition on the AR proposals as extra tokens (paper) or not
        (release default).
      honour_vlm_mask: apply the VLM padding mask in pooling and cross-attention; False
        reproduces the release, which averages and attends over padding too.
      space: "residual" (default): the sample is a correction added to the proposal;
        "trajectory" (Table 4a ablation): the sample is the trajectory itself.
      delta_scale: the sample is scaled by this before decoding (1 in the release).
      num_train_timesteps: T of the diffusion schedule (and flow-matching time buckets).
      remat: rematerialise each DiT block in the backward pass (`jax.checkpoint`): activations of
        a block are recomputed instead of stored, trading compute for memory.
      dtype: compute dtype of tokens and matmuls, "float32" or "bfloat16" (parameters stay
        float32; `layers.compute_dtype`).
      prediction: what the network outputs: "epsilon" (the release) or "sample" (the clean
        sample y0, converted to eps for DDIM by eps = (z_t - sqrt(abar) y0) / sqrt(1 - abar)).
        Why offer "sample": the output layer is zero-initialised, so an untrained eps model
        predicts eps = 0 and DDIM then returns z_T / sqrt(abar_T), noise amplified ~14x,
        while an untrained sample model returns y0 = 0, i.e. the proposal unchanged.
    """

    d_model: int = 256
    num_heads: int = 8
    d_ffn: int = 1024
    num_blocks: int = 12
    num_poses: int = 8
    vlm_dim: int = 1536
    scene_tokens: bool = False
    use_proposal_tokens: bool = False
    honour_vlm_mask: bool = True
    space: Literal["residual", "trajectory"] = "residual"
    delta_scale: float = 1.0
    num_train_timesteps: int = diffusion.NUM_TRAIN_TIMESTEPS
    remat: bool = False
    dtype: str = "float32"
    prediction: Literal["epsilon", "sample"] = "epsilon"

    def __post_init__(self):
        check_compute_dtype(self.dtype, "FlowConfig")
        if self.prediction not in ("epsilon", "sample"):
            raise ValueError(f"prediction must be 'epsilon' or 'sample', got {self.prediction!r}")
        if self.d_model % self.num_heads:
            raise ValueError(f"d_model {self.d_model} not divisible by heads {self.num_heads}")
        if self.head_dim % 2:
            raise ValueError(f"head_dim {self.head_dim} must be even for rotate-half RoPE")
        if self.d_model % 2:
            raise ValueError(f"d_model {self.d_model} must be even for the sinusoid")
        if self.space not in ("residual", "trajectory"):
            raise ValueError(f"space must be 'residual' or 'trajectory', got {self.space!r}")
        for name in ("d_ffn", "num_blocks", "num_poses", "vlm_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"FlowConfig.{name} must be >= 1, got {getattr(self, name)}")

    @property
    def head_dim(self) -> int:
        return self.d_model // self.num_heads

    @classmethod
    def from_official(cls, cfg: Mapping[str, Any], **overrides) -> FlowConfig:
        """From the release's config namespace (e.g. a fixture's `meta/config_json`).

        The release ignores the VLM mask, so `honour_vlm_mask` defaults to False here.
        """
        kwargs = dict(
            d_model=cfg["tf_d_model"],
            num_heads=cfg["diffusion_num_heads"],
            d_ffn=cfg["diffusion_d_ffn"],
            num_blocks=cfg["diffusion_num_layers"],
            num_poses=cfg["num_poses"],
            vlm_dim=cfg["diffusion_vlm_hidden_dim"],
            use_proposal_tokens=bool(cfg.get("diffusion_use_ar_proposal_tokens", False)),
            honour_vlm_mask=False,
            delta_scale=float(cfg.get("diffusion_delta_scale", 1.0)),
            num_train_timesteps=int(cfg.get("ddim_num_train_timesteps", 1000)),
        )
        if cfg.get("diffusion_ego_status_dim", EGO_STATUS_DIM - EGO_FEATURE_START) != 8:
            raise ValueError("only the 8-d ego condition (ego_status[3:11]) is supported")
        kwargs.update(overrides)
        return cls(**kwargs)


# ----------------------------------------------------------------------------- embeddings


def rope_inv_freq(head_dim: int, base: float = 10000.0) -> Float[Array, " half"]:
    """RoPE inverse frequencies base^(-2i / head_dim), i = 0 .. head_dim/2 - 1 (float32)."""
    exponent = jnp.arange(0, head_dim, 2, dtype=jnp.float32) / head_dim
    return 1.0 / (base**exponent)


def rope_tables(num_positions: int, head_dim: int) -> tuple[Array, Array]:
    """cos / sin tables (N, head_dim) for positions 0..N-1, frequencies repeated [f ; f]."""
    angle = jnp.arange(num_positions, dtype=jnp.float32)[:, None] * rope_inv_freq(head_dim)[None]
    angle = jnp.concatenate([angle, angle], axis=-1)
    return jnp.cos(angle), jnp.sin(angle)


def apply_rope(x: Float[Array, "N H hd"], cos: Array, sin: Array) -> Float[Array, "N H hd"]:
    """Rotate-half (GPT-NeoX) RoPE: x cos + rotate_half(x) sin, rotate_half([a, b]) = [-b, a].

    cos / sin (N, hd) are per position, shared by the H heads. Computed in at least float32
    (the tables' dtype), returned in x's dtype.
    """
    a, b = jnp.split(x, 2, axis=-1)
    cos, sin = cos[:, None], sin[:, None]
    return (x * cos + jnp.concatenate([-b, a], axis=-1) * sin).astype(x.dtype)


def _layer_norm(x: Array, eps: float = DIT_NORM_EPS) -> Array:
    """LayerNorm without affine parameters over the last axis, statistics in at least float32,
    returned in x's dtype."""
    x32 = at_least_f32(x)
    mean = jnp.mean(x32, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x32 - mean), axis=-1, keepdims=True)
    return ((x32 - mean) * jax.lax.rsqrt(var + eps)).astype(x.dtype)


def _modulate(x: Array, shift: Array, scale: Array) -> Array:
    """adaLN modulation LN(x) (1 + scale) + shift; shift / scale (D,) apply to every token."""
    lift = (1,) * (x.ndim - shift.ndim)
    return _layer_norm(x) * (1.0 + scale.reshape(lift + scale.shape)) + shift.reshape(
        lift + shift.shape
    )


def _affine_norm(features: int, rngs: nnx.Rngs, dtype: jnp.dtype | None = None) -> nnx.LayerNorm:
    # nnx computes the statistics in at least float32 and returns `dtype`
    return nnx.LayerNorm(
        features, epsilon=AFFINE_NORM_EPS, use_fast_variance=False, dtype=dtype, rngs=rngs
    )


_zeros = nnx.initializers.zeros_init()
_embed_init = nnx.initializers.normal(0.02)


# ----------------------------------------------------------------------------- modules


class HeadRMSNorm(nnx.Module):
    """RMSNorm over head_dim with one learned scale shared by all heads, in >= float32."""

    def __init__(self, head_dim: int):
        self.scale = nnx.Param(jnp.ones((head_dim,), jnp.float32))

    def __call__(self, x: Float[Array, "... hd"]) -> Float[Array, "... hd"]:
        x32 = x.astype(jnp.promote_types(x.dtype, jnp.float32))
        normed = x32 * jax.lax.rsqrt(jnp.mean(jnp.square(x32), -1, keepdims=True) + DIT_NORM_EPS)
        scale = self.scale[...].reshape((1,) * (x.ndim - 1) + (-1,))
        return (normed * scale).astype(x.dtype)


class DiTAttention(nnx.Module):
    """Multi-head attention of a DiT block: no q/k/v bias, q/k RMSNorm, rotate-half RoPE.

    Works on one sequence (no batch axis); the Flow vmaps it over modes and samples.
    """

    def __init__(
        self, d_model: int, num_heads: int, *, dtype: jnp.dtype | None = None, rngs: nnx.Rngs
    ):
        self.num_heads = num_heads
        self.head_dim = d_model // num_heads
        self.to_q = nnx.Linear(d_model, d_model, use_bias=False, dtype=dtype, rngs=rngs)
        self.to_k = nnx.Linear(d_model, d_model, use_bias=False, dtype=dtype, rngs=rngs)
        self.to_v = nnx.Linear(d_model, d_model, use_bias=False, dtype=dtype, rngs=rngs)
        self.q_norm = HeadRMSNorm(self.head_dim)
        self.k_norm = HeadRMSNorm(self.head_dim)
        self.to_out = nnx.Linear(d_model, d_model, dtype=dtype, rngs=rngs)

    def _heads(self, x: Float[Array, "... N D"]) -> Float[Array, "... N H hd"]:
        # head h takes the contiguous features h*hd .. (h+1)*hd - 1
        return x.reshape(x.shape[:-1] + (self.num_heads, self.head_dim))

    def project_kv(
        self, context: Float[Array, "... L D"]
    ) -> tuple[Float[Array, "... L H hd"], Float[Array, "... L H hd"]]:
        """Keys (RMS-normed, not rotated) and values of a context sequence."""
        return self.k_norm(self._heads(self.to_k(context))), self._heads(self.to_v(context))

    def __call__(
        self,
        x: Float[Array, "N D"],
        keys: Float[Array, "L H hd"] | None = None,
        values: Float[Array, "L H hd"] | None = None,
        mask: Bool[Array, " L"] | None = None,
    ) -> Float[Array, "N D"]:
        """Self-attention over x (keys None: q and k rotated) or cross-attention to given
        projected keys/values (only q rotated). `mask` marks valid keys; with none valid
        the attention contributes nothing."""
        n = x.shape[0]
        cos, sin = rope_tables(n, self.head_dim)
        q = apply_rope(self.q_norm(self._heads(self.to_q(x))), cos, sin)
        if keys is None:
            keys, values = self.project_kv(x)
            keys = apply_rope(keys, cos, sin)
        out = attention(q.astype(values.dtype), keys, values, mask)
        if mask is not None:
            out = out * jnp.any(mask).astype(out.dtype)
        return self.to_out(out.reshape(n, -1))


class DiTBlock(nnx.Module):
    """adaLN-Zero block: gated self-attention, cross-attention (first P tokens), FFN."""

    NUM_MODULATIONS = 9  # (shift, scale, gate) x (self, cross, ffn)

    def __init__(
        self,
        d_model: int,
        num_heads: int,
        d_ffn: int,
        *,
        dtype: jnp.dtype | None = None,
        rngs: nnx.Rngs,
    ):
        self.adaln = nnx.Linear(
            d_model, self.NUM_MODULATIONS * d_model, kernel_init=_zeros, dtype=dtype, rngs=rngs
        )
        self.self_attn = DiTAttention(d_model, num_heads, dtype=dtype, rngs=rngs)
        self.cross_attn = DiTAttention(d_model, num_heads, dtype=dtype, rngs=rngs)
        self.ffn_in = nnx.Linear(d_model, d_ffn, dtype=dtype, rngs=rngs)
        self.ffn_out = nnx.Linear(d_ffn, d_model, dtype=dtype, rngs=rngs)

    def modulation(self, cond: Float[Array, " D"]) -> Float[Array, "9 D"]:
        """Rows shift1, scale1, gate1, shift2, scale2, gate2, shift3, scale3, gate3."""
        return self.adaln(jax.nn.silu(cond)).reshape(self.NUM_MODULATIONS, -1)

    def __call__(
        self,
        x: Float[Array, "N D"],
        mod: Float[Array, "9 D"],
        keys: Float[Array, "L H hd"],
        values: Float[Array, "L H hd"],
        mask: Bool[Array, " L"] | None,
        num_queries: int,
    ) -> Float[Array, "N D"]:
        """One block on N tokens; cross-attention updates only the first `num_queries`."""
        mod = mod[:, None, :]  # (9, 1, D): each row applies to every token
        x = x + mod[2] * self.self_attn(_modulate(x, mod[0], mod[1]))
        head = x[:num_queries]
        head = head + mod[5] * self.cross_attn(_modulate(head, mod[3], mod[4]), keys, values, mask)
        x = jnp.concatenate([head, x[num_queries:]], axis=0)
        return x + mod[8] * self.ffn_out(gelu(self.ffn_in(_modulate(x, mod[6], mod[7]))))


class ProposalEncoder(nnx.Module):
    """Proposal tokens p = LN_out(u + MLP(u)), u = Linear(3 -> D)(proposal) + waypoint_embed."""

    def __init__(
        self, d_model: int, num_poses: int, *, dtype: jnp.dtype | None = None, rngs: nnx.Rngs
    ):
        self.dtype = dtype
        self.waypoint_embed = nnx.Param(_embed_init(rngs.params(), (num_poses, d_model)))
        self.proj = nnx.Linear(3, d_model, dtype=dtype, rngs=rngs)
        self.mlp_norm = _affine_norm(d_model, rngs, dtype)
        self.mlp_in = nnx.Linear(d_model, 4 * d_model, dtype=dtype, rngs=rngs)
        self.mlp_out = nnx.Linear(4 * d_model, d_model, dtype=dtype, rngs=rngs)
        self.out_norm = _affine_norm(d_model, rngs, dtype)

    def __call__(self, proposal: Float[Array, "P 3"]) -> Float[Array, "P D"]:
        u = self.proj(proposal) + cast(self.waypoint_embed[: proposal.shape[0]], self.dtype)
        return self.out_norm(u + self.mlp_out(jax.nn.silu(self.mlp_in(self.mlp_norm(u)))))


@struct.dataclass
class FlowContext:
    """The VLM context of a batch, projected once and shared by all modes and steps.

    Attributes:
      keys: cross-attention keys of every block (NB, B, L, H, hd), RMS-normed (keys are not
        rotated); `keys[i]` is block i's.
      values: cross-attention values of every block (NB, B, L, H, hd).
      pooled: (B, D) mean of the projected VLM tokens over the valid ones.
      mask: (B, L) True for a valid VLM token (all True when the mask is not honoured).
    """

    keys: Float[Array, "NB B L H hd"]
    values: Float[Array, "NB B L H hd"]
    pooled: Float[Array, "B D"]
    mask: Bool[Array, "B L"]

    def validate(self) -> FlowContext:
        """Dtypes and shapes (NB, B, L, H, hd shared by keys and values, NB >= 1), finite when
        concrete."""
        kv = Float[Array, "NB B L H hd"]
        check_arrays(
            "FlowContext",
            {
                "keys": (self.keys, kv),
                "values": (self.values, kv),
                "pooled": (self.pooled, Float[Array, "B D"]),
                "mask": (self.mask, Bool[Array, "B L"]),
            },
        )
        if self.keys.shape[0] < 1:
            raise ValueError("FlowContext.keys: got 0 blocks, wanted >= 1")
        return self

    def take(self, index: Int[Array, " N"]) -> FlowContext:
        """The context of the samples `index` (N,): keys / values carry the batch on axis 1
        (the block axis leads, for the scan over blocks), pooled / mask on axis 0."""
        return FlowContext(
            keys=self.keys[:, index],
            values=self.values[:, index],
            pooled=self.pooled[index],
            mask=self.mask[index],
        )


@struct.dataclass
class FlowTrainOutput:
    """One training forward of the Flow (all (B, K, P, 3) but `timesteps`).

    eps_pred / eps_target: the predicted and the true noise; x0_pred / clean_sample: the
    predicted and the true y0. `denoiser_pred` / `denoiser_target` is the pair the diffusion
    loss regresses: the eps pair for prediction "epsilon", the y0 pair for "sample".
    """

    eps_pred: Float[Array, "B K P 3"]
    eps_target: Float[Array, "B K P 3"]
    noisy_sample: Float[Array, "B K P 3"]
    x0_pred: Float[Array, "B K P 3"]
    decoded: Float[Array, "B K P 3"]
    timesteps: Int[Array, " B"]
    clean_sample: Float[Array, "B K P 3"]
    prediction: str = struct.field(pytree_node=False, default="epsilon")

    @property
    def denoiser_pred(self) -> Float[Array, "B K P 3"]:
        return self.x0_pred if self.prediction == "sample" else self.eps_pred

    @property
    def denoiser_target(self) -> Float[Array, "B K P 3"]:
        return self.clean_sample if self.prediction == "sample" else self.eps_target

    def validate(self) -> FlowTrainOutput:
        check_dataclass(self)
        return self


class Flow(nnx.Module):
    """The residual DiT denoiser. Use functionally: `nnx.split` it, jit a function that
    `nnx.merge`s it and calls `encode_context` once, then `denoise` / `sample`."""

    def __init__(self, config: FlowConfig, *, rngs: nnx.Rngs):
        cfg = self.config = config
        d = cfg.d_model
        dtype = self.dtype = compute_dtype(cfg.dtype)

        def dense(n_in, n_out, **kw):
            return nnx.Linear(n_in, n_out, dtype=dtype, rngs=rngs, **kw)

        self.time_fc1 = dense(d, 4 * d)
        self.time_fc2 = dense(4 * d, d)
        self.ego_fc1 = dense(EGO_STATUS_DIM - EGO_FEATURE_START, cfg.d_ffn)
        self.ego_norm = _affine_norm(cfg.d_ffn, rngs, dtype)
        self.ego_fc2 = dense(cfg.d_ffn, d)
        self.vlm_proj = dense(cfg.vlm_dim, d)
        self.scene_proj = dense(d, d) if cfg.scene_tokens else None
        self.action_proj = dense(3, d)
        self.action_fc1 = dense(2 * d, d)
        self.action_fc2 = dense(d, d)
        self.position_embedding = nnx.Param(_embed_init(rngs.params(), (cfg.num_poses, d)))
        self.fusion = dense(2 * d, d)
        # (num_blocks, ...) stacked parameters: one block is traced, scanned num_blocks times
        self.blocks = stack_layers(
            lambda r: DiTBlock(d, cfg.num_heads, cfg.d_ffn, dtype=dtype, rngs=r),
            cfg.num_blocks,
            rngs,
        )
        self.final_adaln = dense(d, 2 * d, kernel_init=_zeros)
        self.output = dense(d, 3, kernel_init=_zeros)
        if cfg.use_proposal_tokens:
            self.proposal_encoder = ProposalEncoder(d, cfg.num_poses, dtype=dtype, rngs=rngs)
            self.token_type_embed = nnx.Param(_embed_init(rngs.params(), (2, d)))

    # -- per-sample pieces ----------------------------------------------------------------

    def condition(
        self, t: Int[Array, " B"], ego_status: Float[Array, "B 11"]
    ) -> Float[Array, "B D"]:
        """c = TimeMLP(sinus(t)) + EgoMLP(ego_status[3:11]); EgoMLP is fc1, GELU, LN, fc2."""
        _check_last(ego_status, EGO_STATUS_DIM, "ego_status")
        sin_t = sincos_embedding(t, self.config.d_model)
        time_c = self.time_fc2(gelu(self.time_fc1(sin_t)))
        ego = ego_status[..., EGO_FEATURE_START:]
        return time_c + self.ego_fc2(self.ego_norm(gelu(self.ego_fc1(ego))))

    def encode_context(
        self,
        vlm_hidden: Float[Array, "B L H_vlm"],
        vlm_mask: Bool[Array, "B L"] | None = None,
        scene: Float[Array, "B N D"] | None = None,
    ) -> FlowContext:
        """Project the context once: pooled token and per-block keys / values.

        The context tokens are V = Linear(H_vlm -> D)(H) (L, D) and, with `scene_tokens`,
        S = Linear(D -> D)(scene) (N, D) before them: [S ; V] (N + L, D), the scene tokens
        always valid. `vlm_mask` (True = valid) is ignored when `honour_vlm_mask` is False
        (release). No gradient flows into `vlm_hidden` or `scene` (the Flow does not train
        what produced them).
        """
        cfg = self.config
        _check_last(vlm_hidden, cfg.vlm_dim, "vlm_hidden")
        if vlm_hidden.ndim != 3:
            raise ValueError(f"vlm_hidden: got shape {vlm_hidden.shape}, wanted (B, L, H_vlm)")
        b, length = vlm_hidden.shape[:2]
        if vlm_mask is None or not cfg.honour_vlm_mask:
            mask = jnp.ones((b, length), bool)
        else:
            if vlm_mask.shape != (b, length):
                raise ValueError(f"vlm_mask: got shape {vlm_mask.shape}, wanted {(b, length)}")
            mask = vlm_mask.astype(bool)
            # Masked (padding) tokens may hold anything, NaN included: zero them before the
            # projection, since 0 * NaN in the masked mean or attention would leak.
            vlm_hidden = jnp.where(mask[..., None], vlm_hidden, jnp.zeros((), vlm_hidden.dtype))
        tokens = self.vlm_proj(jax.lax.stop_gradient(vlm_hidden))
        if cfg.scene_tokens:
            if scene is None or scene.ndim != 3 or scene.shape[::2] != (b, cfg.d_model):
                got = None if scene is None else scene.shape
                raise ValueError(
                    f"scene: got {got}, wanted (B={b}, N, {cfg.d_model}) (FlowConfig.scene_tokens)"
                )
            scene_tokens = self.scene_proj(jax.lax.stop_gradient(scene))
            tokens = jnp.concatenate([scene_tokens.astype(tokens.dtype), tokens], axis=1)
            mask = jnp.concatenate([jnp.ones(scene.shape[:2], bool), mask], axis=1)
        elif scene is not None:
            raise ValueError("scene: given, but FlowConfig.scene_tokens is False")
        # the masked mean sums L tokens: accumulate in at least float32
        tokens32 = at_least_f32(tokens)
        weight = mask.astype(tokens32.dtype)[..., None]
        pooled = jnp.sum(tokens32 * weight, 1) / jnp.maximum(jnp.sum(weight, 1), 1.0)
        pooled = pooled.astype(tokens.dtype)
        keys, values = map_layers(self.blocks, lambda blk, _: blk.cross_attn.project_kv(tokens))
        return FlowContext(keys=keys, values=values, pooled=pooled, mask=mask)

    # -- the denoiser ---------------------------------------------------------------------

    def denoise(
        self,
        noisy: Float[Array, "B K P 3"],
        t: Int[Array, " B"],
        ego_status: Float[Array, "B 11"],
        context: FlowContext,
        proposals: Float[Array, "B K P 3"] | None = None,
    ) -> Float[Array, "B K P 3"]:
        """eps_hat (or the velocity, for flow matching) for every mode of every sample.

        Vmapped over samples (condition, modulations, context computed once per sample) and
        over modes (the K modes share them). `proposals` is needed iff `use_proposal_tokens`.
        Returned in at least float32 whatever the compute dtype (the sampler and the loss
        work in float32).
        """
        cfg = self.config
        _check_last(noisy, 3, "noisy")
        if noisy.ndim != 4 or noisy.shape[2] != cfg.num_poses:
            raise ValueError(f"noisy: got shape {noisy.shape}, wanted (B, K, {cfg.num_poses}, 3)")
        if cfg.use_proposal_tokens:
            if proposals is None or proposals.shape != noisy.shape:
                got = None if proposals is None else proposals.shape
                raise ValueError(f"proposals: got {got}, wanted {noisy.shape} (proposal tokens)")
            proposals = jax.lax.stop_gradient(proposals)
        else:
            proposals = None
        mask = context.mask if cfg.honour_vlm_mask else None
        num_poses = cfg.num_poses
        dtype = self.dtype
        position = cast(self.position_embedding[:num_poses], dtype)

        def per_sample(z_b, t_b, ego_b, keys_b, values_b, pooled_b, mask_b, prop_b):
            cond = self.condition(t_b, ego_b)
            mods = map_layers(self.blocks, lambda blk, _: blk.modulation(cond))
            shift, scale = jnp.split(self.final_adaln(jax.nn.silu(cond)), 2)
            sin_t = sincos_embedding(t_b, cfg.d_model)

            def block(blk, x, layer_inputs):
                mod, k, v = layer_inputs
                return blk(x, mod, k, v, mask_b, num_poses), None

            def per_mode(z_k, prop_k):
                action = self.action_proj(z_k)
                sin_k = jnp.broadcast_to(sin_t, action.shape).astype(action.dtype)
                joint = jnp.concatenate([action, sin_k], -1)
                tok = self.action_fc2(jax.nn.silu(self.action_fc1(joint)))
                tok = tok + position
                pooled = jnp.broadcast_to(pooled_b, tok.shape)
                x = self.fusion(jnp.concatenate([tok, pooled], -1))
                if prop_k is not None:
                    types = cast(self.token_type_embed[...], dtype)
                    p_tok = self.proposal_encoder(prop_k) + position
                    x = jnp.concatenate([x + types[0:1], p_tok + types[1:2]], axis=0)
                x, _ = scan_layers(self.blocks, block, x, (mods, keys_b, values_b), remat=cfg.remat)
                return self.output(_modulate(x[:num_poses], shift, scale))

            return jax.vmap(per_mode)(z_b, prop_b)

        # the context's keys / values are (NB, B, ...): sample axis 1
        out = jax.vmap(per_sample, in_axes=(0, 0, 0, 1, 1, 0, 0, 0))(
            noisy, t, ego_status, context.keys, context.values, context.pooled, mask, proposals
        )
        return at_least_f32(out)

    def __call__(
        self,
        noisy: Float[Array, "B K P 3"],
        t: Int[Array, " B"],
        ego_status: Float[Array, "B 11"],
        vlm_hidden: Float[Array, "B L H_vlm"],
        vlm_mask: Bool[Array, "B L"] | None = None,
        proposals: Float[Array, "B K P 3"] | None = None,
    ) -> Float[Array, "B K P 3"]:
        """One denoiser call with its own context projection (`encode_context` + `denoise`)."""
        return self.denoise(
            noisy, t, ego_status, self.encode_context(vlm_hidden, vlm_mask), proposals
        )

    # -- residual / trajectory space --------------------------------------------------------

    def target(
        self, gt: Float[Array, "B P 3"], proposals: Float[Array, "B K P 3"]
    ) -> Float[Array, "B K P 3"]:
        """Clean sample y0: (gt - sg(proposal)) / scale (residual) or gt / scale (trajectory)."""
        gt = jnp.broadcast_to(gt[:, None], proposals.shape)
        if self.config.space == "residual":
            gt = gt - jax.lax.stop_gradient(proposals)
        return gt / self.config.delta_scale

    def decode(
        self, sample: Float[Array, "B K P 3"], proposals: Float[Array, "B K P 3"]
    ) -> Float[Array, "B K P 3"]:
        """Trajectory from a sample: sg(proposal) + scale x (residual) or scale x (trajectory)."""
        out = sample * self.config.delta_scale
        if self.config.space == "residual":
            out = out + jax.lax.stop_gradient(proposals)
        return out

    # -- sampling and training --------------------------------------------------------------

    def sample(
        self,
        proposals: Float[Array, "B K P 3"],
        ego_status: Float[Array, "B 11"],
        context: FlowContext,
        noise: Float[Array, "B K P 3"],
        num_steps: int | Int[Array, ""],
        schedule: diffusion.DiffusionSchedule | None = None,
        *,
        max_steps: int | None = None,
        method: Literal["ddim", "flow_matching"] = "ddim",
    ) -> Float[Array, "B K P 3"]:
        """Refined trajectories: sample from `noise` with N steps, then `decode`.

        `method` "ddim" (eta 0, leading spacing; `max_steps` allows a traced N, see
        `diffusion.ddim_sample`) or "flow_matching" (Euler, static N, velocity prediction).
        """
        batch = noise.shape[0]
        if schedule is None:
            schedule = diffusion.scaled_linear_schedule(self.config.num_train_timesteps)

        def eps_fn(x, t):
            t_b = jnp.broadcast_to(t, (batch,))
            out = self.denoise(x, t_b, ego_status, context, proposals)
            if self.config.prediction == "sample":
                return diffusion.eps_from_x0(schedule, x, out, t_b)
            return out

        if method == "ddim":
            x0 = diffusion.ddim_sample(eps_fn, noise, schedule, num_steps, max_steps=max_steps)
        elif method == "flow_matching":
            if self.config.prediction != "epsilon":
                raise ValueError("flow_matching predicts a velocity: use prediction='epsilon'")
            x0 = diffusion.flow_matching_sample(
                eps_fn, noise, num_steps, self.config.num_train_timesteps
            )
        else:
            raise ValueError(f"method must be 'ddim' or 'flow_matching', got {method!r}")
        return self.decode(x0, proposals)

    def train_forward(
        self,
        gt: Float[Array, "B P 3"],
        proposals: Float[Array, "B K P 3"],
        ego_status: Float[Array, "B 11"],
        context: FlowContext,
        noise: Float[Array, "B K P 3"],
        t: Int[Array, " B"],
        schedule: diffusion.DiffusionSchedule,
    ) -> FlowTrainOutput:
        """Noise the target at t (one per sample), predict eps (or y0), decode the x0 estimate.

        Draw `t` with `diffusion.sample_timesteps` and `noise` as independent N(0, I) per mode.
        """
        y0 = self.target(gt, proposals)
        z_t = diffusion.add_noise(schedule, y0, noise, t)
        out = self.denoise(z_t, t, ego_status, context, proposals)
        if self.config.prediction == "sample":
            x0_hat, eps_hat = out, diffusion.eps_from_x0(schedule, z_t, out, t)
        else:
            x0_hat, eps_hat = diffusion.predict_x0(schedule, z_t, out, t), out
        return FlowTrainOutput(
            eps_pred=eps_hat,
            eps_target=noise,
            noisy_sample=z_t,
            x0_pred=x0_hat,
            decoded=self.decode(x0_hat, proposals),
            timesteps=t,
            clean_sample=y0,
            prediction=self.config.prediction,
        )


def _check_last(x: Array, size: int, name: str) -> None:
    if x.shape[-1] != size:
        raise ValueError(f"{name}: got shape {x.shape}, wanted last dimension {size}")
