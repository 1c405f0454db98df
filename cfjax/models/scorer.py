"""The scorer: six PDM sub-score heads over the candidate proposals, and the selection rule.

Release `decoders/decoder_score/score.py::ScoreDecoder`:

    e      = Linear(d_ffn -> D)(ReLU(Linear(3P -> d_ffn)(flatten(stop_gradient(Y)))))
    x      = TransformerBlock^L(e, scene)           (self-attn over modes, cross to scene)
    x      = TransformerBlock^L(x, Linear(vlm))     (optional serial VLM pass, same weights)
    x      = x + ego_token
    x      = ModeAttention(x)                       (optional)
    l_j    = Linear(d_ffn -> 1)(ReLU(Linear(D -> d_ffn)(x)))   for the six heads j
    S      = w_nc log s(l_nc) + w_dac log s(l_dac) + w_ddc log s(l_ddc)
             + log(w_ttc s(l_ttc) + w_ep s(l_ep) + w_c s(l_c))
    chosen = argmax_k S

The release writes log(sigmoid(l)), which is -inf in float32 for l below about -88; here
the first three terms use `log_sigmoid` (finite, equal elsewhere) so that argmax is never
a tie among -inf scores.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import nnx, struct
from jax import lax
from jaxtyping import Array, Bool, Float, Int

from cfjax.models.layers import (
    MLP,
    MultiheadAttention,
    TransformerBlock,
    at_least_f32,
    check_compute_dtype,
    compute_dtype,
    layer_norm,
    linear,
    scan_layers,
    stack_layers,
)

# Head order of the release (`pred_score.*`), also the order of `ScorerOutput.logits`.
HEAD_NAMES = (
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "time_to_collision_within_bound",
    "ego_progress",
    "driving_direction_compliance",
    "comfort",
)
NC, DAC, TTC, EP, DDC, COMFORT = range(6)


@dataclasses.dataclass(frozen=True)
class SelectionWeights:
    """PDM aggregation weights of the selection score (release defaults = NAVSIM v1)."""

    noc: float = 1.0
    dac: float = 1.0
    ddc: float = 0.0
    ttc: float = 5.0
    ep: float = 5.0
    comfort: float = 2.0


@dataclasses.dataclass(frozen=True)
class ScorerConfig:
    """Scorer sizes and options (defaults: the release's stage-2 YAML).

    num_heads: attention heads of the transformer layers (`refiner_num_heads`).
    num_layers: `scorer_ref_num`.
    mode_attention / mode_attention_heads: `scorer_use_mode_cross_attention` and its heads.
    serial_vlm_context / vlm_dim: `scorer_use_serial_vlm_context` and the VLM hidden size.
    dtype: compute dtype of the tokens and matmuls, "float32" or "bfloat16" (parameters stay
      float32; the logits and the selection score are returned in float32).
    """

    d_model: int = 256
    d_ffn: int = 1024
    num_poses: int = 8
    num_heads: int = 1
    num_layers: int = 4
    mode_attention: bool = False
    mode_attention_heads: int = 8
    serial_vlm_context: bool = False
    vlm_dim: int = 1536
    weights: SelectionWeights = SelectionWeights()
    dtype: str = "float32"

    def __post_init__(self):
        check_compute_dtype(self.dtype, "ScorerConfig")


@struct.dataclass
class ScorerOutput:
    """logits (B, K, 6) in `HEAD_NAMES` order; score (B, K) = S; selected (B,) = argmax_k S."""

    logits: Float[Array, "B K 6"]
    score: Float[Array, "B K"]
    selected: Int[Array, " B"]

    def logit(self, name: str) -> Float[Array, "B K"]:
        return self.logits[..., HEAD_NAMES.index(name)]


def selection_score(
    logits: Float[Array, "... 6"], weights: SelectionWeights = SelectionWeights()
) -> Float[Array, "..."]:
    """S = w_nc log s(NC) + w_dac log s(DAC) + w_ddc log s(DDC)
    + log(w_ttc s(TTC) + w_ep s(EP) + w_c s(C)), logits in `HEAD_NAMES` order."""
    log_sig = jax.nn.log_sigmoid(logits)
    sig = jax.nn.sigmoid(logits)
    multiplicative = (
        weights.noc * log_sig[..., NC]
        + weights.dac * log_sig[..., DAC]
        + weights.ddc * log_sig[..., DDC]
    )
    weighted = (
        weights.ttc * sig[..., TTC]
        + weights.ep * sig[..., EP]
        + weights.comfort * sig[..., COMFORT]
    )
    return multiplicative + jnp.log(weighted)


def select(
    proposals: Float[Array, "B K P 3"], score: Float[Array, "B K"]
) -> tuple[Float[Array, "B P 3"], Int[Array, " B"]]:
    """The highest-scoring proposal of each sample and its index."""
    idx = jnp.argmax(score, axis=-1)
    return jnp.take_along_axis(proposals, idx[:, None, None, None], axis=1)[:, 0], idx


class ModeAttention(nnx.Module):
    """Release `ModeCrossAttentionBlock` (self-attention over the K modes, pre-norm):
    x <- x + MHA(LN1(x)); x <- x + FFN(LN2(x)), FFN = Linear, GELU, Linear."""

    def __init__(
        self,
        d_model: int,
        d_ffn: int,
        num_heads: int,
        *,
        dtype: jnp.dtype | None = None,
        rngs: nnx.Rngs,
    ):
        self.norm1 = layer_norm(d_model, dtype=dtype, rngs=rngs)
        self.attn = MultiheadAttention(d_model, num_heads, dtype=dtype, rngs=rngs)
        self.norm2 = layer_norm(d_model, dtype=dtype, rngs=rngs)
        self.ffn = MLP(d_model, d_ffn, d_model, dtype=dtype, rngs=rngs)

    def __call__(self, x: Float[Array, "B K D"]) -> Float[Array, "B K D"]:
        x = x + self.attn(self.norm1(x))
        return x + self.ffn(self.norm2(x))


class Scorer(nnx.Module):
    """The six-head PDM sub-score predictor (see the module docstring)."""

    def __init__(self, config: ScorerConfig, *, rngs: nnx.Rngs):
        d, f = config.d_model, config.d_ffn
        self.config = config
        dtype = compute_dtype(config.dtype)
        relu = jax.nn.relu
        self.pos_embed = MLP(3 * config.num_poses, f, d, activation=relu, dtype=dtype, rngs=rngs)
        # stacked (num_layers, ...) parameters, scanned; None when num_layers is 0
        self.score_transformer = stack_layers(
            lambda r: TransformerBlock(d, config.num_heads, dtype=dtype, rngs=r),
            config.num_layers,
            rngs,
        )
        self.heads = nnx.Dict(
            {name: MLP(d, f, 1, activation=relu, dtype=dtype, rngs=rngs) for name in HEAD_NAMES}
        )
        self.mode_attention = (
            ModeAttention(d, f, config.mode_attention_heads, dtype=dtype, rngs=rngs)
            if config.mode_attention
            else None
        )
        self.vlm_projector = (
            linear(config.vlm_dim, d, dtype=dtype, rngs=rngs) if config.serial_vlm_context else None
        )

    def _transformer(self, x, context, mask):
        def layer(block, x, _):
            return block(x, context, mask), None

        return scan_layers(self.score_transformer, layer, x)[0]

    def __call__(
        self,
        proposals: Float[Array, "B K P 3"],
        scene: Float[Array, "B N D"],
        ego_token: Float[Array, "B 1 D"],
        vlm_hidden: Float[Array, "B L H"] | None = None,
        scene_mask: Bool[Array, "B N"] | None = None,
        vlm_mask: Bool[Array, "B L"] | None = None,
    ) -> ScorerOutput:
        """Logits, selection score and chosen mode of the K proposals.

        Args:
          proposals: (B, K, P, 3); detached inside (the scorer does not train the planner).
          scene: (B, N, D) scene tokens.
          ego_token: (B, 1, D) (or (B, D)), added after the transformer.
          vlm_hidden: (B, L, H_vlm), required with `serial_vlm_context`.
          scene_mask / vlm_mask: True where a token is valid (None: all valid).
        """
        cfg = self.config
        batch, num_modes, num_poses, _ = proposals.shape
        if num_poses != cfg.num_poses:
            raise ValueError(f"Scorer: proposals have {num_poses} poses, wanted {cfg.num_poses}")
        if cfg.serial_vlm_context and vlm_hidden is None:
            raise ValueError("Scorer: serial_vlm_context needs vlm_hidden (B, L, H_vlm)")
        if ego_token.ndim == 2:
            ego_token = ego_token[:, None]
        flat = lax.stop_gradient(proposals).reshape(batch, num_modes, 3 * num_poses)
        x = self._transformer(self.pos_embed(flat), scene, scene_mask)
        if cfg.serial_vlm_context:
            vlm = self.vlm_projector(lax.stop_gradient(vlm_hidden))
            x = self._transformer(x, vlm, vlm_mask)
        x = x + ego_token
        if self.mode_attention is not None:
            x = self.mode_attention(x)
        logits = jnp.concatenate([self.heads[name](x) for name in HEAD_NAMES], axis=-1)
        # log-sigmoid, the selection score and the BCE loss need float32, not bfloat16
        logits = at_least_f32(logits)
        score = selection_score(logits, cfg.weights)
        return ScorerOutput(logits=logits, score=score, selected=jnp.argmax(score, axis=-1))
