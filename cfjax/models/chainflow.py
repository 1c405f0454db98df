"""The whole ChainFlow-VLA planner: encoder -> Chain -> Flow (residual DiT, DDIM) -> scorer.

    scene   = SceneEncoder(BEV raster or camera images)            (B, N, D)
    ego     = EgoEncoder(ego status)                               (B, 1, D)
    Y_AR    = Chain(ego, scene)                                    (B, K, 8, 3) proposals
    Y       = Y_AR + DDIM_N(DiT; z_T = noise(scene id), context)   (B, K, 8, 3) candidates
    S       = Scorer(Y, scene, ego)                                (B, K) selection score
    plan    = Y[argmax_k S]                                        (B, 8, 3)

The Flow's context is the frozen VLM hidden states (the paper) or, for Table 3's "Chain + DiT"
row, the BEV scene tokens themselves. Without the Flow (stage I, "Chain only") the candidates
are the proposals. Planning is the pure function `plan(graphdef, state, batch)` (or
`plan_module` on a module); the training losses over this module live in
`cfjax.training.objectives`, and `cfjax.models.convert.load_chainflow` loads the release's
weights.

Mixed precision: `ChainFlowConfig.dtype = "bfloat16"` runs the activations and matmuls of
the encoder, Chain, Flow and scorer in bfloat16 over float32 parameters (so the optimiser
state is float32 too). What leaves the model for the kinematics, the diffusion update, the
losses and the PDM score is float32: proposals, candidates, eps_hat, logits and scores.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp
from flax import nnx, struct
from jaxtyping import Array, Bool, Float, Int, Real

from cfjax import diffusion
from cfjax.kinematics.datatypes import EGO_STATUS_DIM
from cfjax.models.chain import Chain, ChainConfig, ChainOutput
from cfjax.models.encoder import EgoEncoder, EncoderConfig, SceneEncoder, stage_one_trainable
from cfjax.models.flow import Flow, FlowConfig, FlowContext
from cfjax.models.layers import check_compute_dtype, compute_dtype
from cfjax.models.layers import count_params as count_params  # cf.count_params, one copy
from cfjax.models.scorer import Scorer, ScorerConfig, ScorerOutput
from cfjax.validation import check_arrays, check_finite, is_concrete

FLOW_CONTEXTS = ("vlm", "bev", "bev+vlm")
EVAL_NOISE_SEED = 27  # the release seeds eval noise per scene with this base


@dataclasses.dataclass(frozen=True)
class ChainFlowConfig:
    """The model: its four parts and how they are glued.

    use_flow: build the Flow (stage II) or not (stage I / "Chain only").
    flow_context: what the Flow cross-attends to: "vlm" (the release: the VLM hidden
        states), "bev" (the BEV scene tokens alone, Table 3's "Chain + DiT") or "bev+vlm"
        (both, the scene tokens before the VLM tokens). It sets `flow.scene_tokens` (True iff
        "bev+vlm"), as `dtype` sets the parts' dtypes.
    ddim_steps: default N of DDIM at planning time (1 .. 16; `plan` takes it as an argument).
    encoder_pretrained: the encoder's ViT holds pretrained weights, so stage I trains only its
        LoRA adapters (the paper); False trains the whole encoder in stage I, which is what a
        randomly initialised encoder (no weights can be downloaded here) needs.
    dtype: compute dtype of the whole model, "float32" or "bfloat16" (parameters stay
        float32). It is written into every part's config: the sub-configs' own `dtype`
        fields always equal this one.
    """

    encoder: EncoderConfig = EncoderConfig()
    chain: ChainConfig = ChainConfig()
    flow: FlowConfig = FlowConfig()
    scorer: ScorerConfig = ScorerConfig()
    use_flow: bool = True
    flow_context: Literal["vlm", "bev", "bev+vlm"] = "vlm"
    ddim_steps: int = 4
    encoder_pretrained: bool = True
    dtype: str = "float32"

    def __post_init__(self):
        check_compute_dtype(self.dtype, "ChainFlowConfig")
        # One compute dtype for the whole model: set it on every part (frozen dataclass, so
        # through object.__setattr__, as dataclasses documents for __post_init__).
        for name in ("encoder", "chain", "flow", "scorer"):
            part = getattr(self, name)
            if part.dtype != self.dtype:
                object.__setattr__(self, name, dataclasses.replace(part, dtype=self.dtype))
        if self.flow_context not in FLOW_CONTEXTS:
            raise ValueError(
                f"ChainFlowConfig.flow_context: got {self.flow_context!r}, wanted one of "
                f"{', '.join(map(repr, FLOW_CONTEXTS))}"
            )
        scene_tokens = self.flow_context == "bev+vlm"
        if self.flow.scene_tokens != scene_tokens:
            object.__setattr__(
                self, "flow", dataclasses.replace(self.flow, scene_tokens=scene_tokens)
            )
        d = self.encoder.d_model
        for name, part in (("chain", self.chain), ("flow", self.flow), ("scorer", self.scorer)):
            if part.d_model != d:
                raise ValueError(f"ChainFlowConfig.{name}.d_model {part.d_model} != encoder {d}")
        if self.flow.num_poses != self.chain.num_poses:
            raise ValueError("ChainFlowConfig: flow and chain disagree on num_poses")
        if self.flow_context == "bev" and self.flow.vlm_dim != d:
            raise ValueError(
                f"ChainFlowConfig: flow_context='bev' needs flow.vlm_dim == d_model ({d}), got "
                f"{self.flow.vlm_dim}"
            )
        if not 1 <= self.ddim_steps <= diffusion.MAX_SAMPLING_STEPS:
            raise ValueError(f"ddim_steps must be in 1..16, got {self.ddim_steps}")

    @property
    def num_modes(self) -> int:
        return self.chain.num_modes

    @classmethod
    def small(
        cls,
        bev_channels: int,
        bev_size: int = 64,
        vlm_dim: int = 64,
        flow_context: Literal["vlm", "bev", "bev+vlm"] = "vlm",
        **overrides,
    ) -> ChainFlowConfig:
        """A model that trains on a 2-core CPU on the synthetic world's BEV rasters."""
        d = 64
        encoder = EncoderConfig(
            image_size=(bev_size, bev_size), patch_size=8, in_channels=bev_channels, width=96,
            depth=3, num_heads=4, num_registers=2, num_views=1, num_scene_tokens=16,
            d_model=d, lora_rank=4,
        )  # fmt: skip
        chain = ChainConfig(
            d_model=d, d_ffn=256, num_heads=4, num_modes=16, num_refiner_layers=1,
            refiner_num_heads=1, dropout_rate=0.0,
        )  # fmt: skip
        flow = FlowConfig(
            d_model=d, num_heads=4, d_ffn=256, num_blocks=4,
            vlm_dim=d if flow_context == "bev" else vlm_dim,
        )  # fmt: skip
        scorer = ScorerConfig(d_model=d, d_ffn=256, num_heads=1, num_layers=1)
        base = cls(
            encoder=encoder, chain=chain, flow=flow, scorer=scorer, flow_context=flow_context,
            encoder_pretrained=False,
        )  # fmt: skip
        return dataclasses.replace(base, **overrides)

    @classmethod
    def paper(cls, in_channels: int = 3, image_size=(672, 1148), **overrides) -> ChainFlowConfig:
        """The paper / release sizes: ViT-S/14 with registers, 4 cameras, d 256, K 64, 4
        refiner layers, 12 DiT blocks, a 1536-d VLM context, DDIM 4 steps."""
        h, w = image_size
        size = (h // 14 * 14, w // 14 * 14)
        base = cls(
            encoder=EncoderConfig(image_size=size, in_channels=in_channels),
            chain=ChainConfig(),
            flow=FlowConfig(),
            scorer=ScorerConfig(),
        )
        return dataclasses.replace(base, **overrides)


@struct.dataclass
class PlanOutput:
    """What `plan` returns (B scenes, K modes, P = 8 poses).

    trajectory (B, P, 3): the chosen candidate; selected (B,): its mode index.
    candidates (B, K, P, 3): refined proposals (the proposals when there is no Flow).
    proposals (B, K, P, 3): the Chain's AR proposals. score (B, K): selection score S;
    logits (B, K, 6): scorer heads (nc, dac, ttc, ep, ddc, comfort).
    valid (B,): the scene's trajectory and scores are finite (False flags a plan poisoned by
    a non-finite input or parameter; under jit the inputs cannot be checked beforehand).
    """

    trajectory: Float[Array, "B P 3"]
    selected: Int[Array, " B"]
    candidates: Float[Array, "B K P 3"]
    proposals: Float[Array, "B K P 3"]
    score: Float[Array, "B K"]
    logits: Float[Array, "B K 6"]
    valid: Bool[Array, " B"]


class ChainFlow(nnx.Module):
    """Encoder, ego encoder, Chain, Flow (optional) and scorer of ChainFlow-VLA."""

    def __init__(self, config: ChainFlowConfig, *, rngs: nnx.Rngs):
        self.config = config
        self.encoder = SceneEncoder(config.encoder, rngs=rngs)
        self.ego_encoder = EgoEncoder(
            config.encoder.d_model, dtype=compute_dtype(config.dtype), rngs=rngs
        )
        self.chain = Chain(config.chain, rngs=rngs)
        self.flow = Flow(config.flow, rngs=rngs) if config.use_flow else None
        self.scorer = Scorer(config.scorer, rngs=rngs)

    # -- pieces ----------------------------------------------------------------------------

    def encode_scene(self, batch: dict) -> Float[Array, "B N D"]:
        """Scene tokens from the BEV raster (B, C, H, W) or images (B, V, H, W, C)."""
        if "images" in batch:
            images = batch["images"]
        elif "bev" in batch:
            images = batch["bev"].transpose(0, 2, 3, 1)[:, None]
        else:
            raise KeyError("ChainFlow.encode_scene: batch needs 'bev' (B, C, H, W) or 'images'")
        return self.encoder(images.astype(jnp.float32))

    def encode(self, batch: dict) -> tuple[Float[Array, "B N D"], Float[Array, "B 1 D"]]:
        """(scene tokens (B, N, D), ego token (B, 1, D)) of a batch."""
        return self.encode_scene(batch), self.ego_encoder(batch["ego_status"])

    def propose(self, batch, scene, ego_token, dropout_key=None) -> ChainOutput:
        return self.chain(ego_token, scene, batch["ego_status"], dropout_key=dropout_key)

    def context(self, batch: dict, scene: Float[Array, "B N D"]) -> FlowContext:
        """The Flow's context, projected once per sample (shared by all modes and steps)."""
        return self.context_from(scene, batch.get("vlm_hidden"), batch.get("vlm_mask"))

    def context_from(
        self,
        scene: Float[Array, "B N D"],
        vlm_hidden: Float[Array, "B L H_vlm"] | None,
        vlm_mask: Bool[Array, "B L"] | None = None,
    ) -> FlowContext:
        """`context` from arrays: the scene tokens ("bev"), the VLM hidden states ("vlm"), or
        both ("bev+vlm")."""
        kind = self.config.flow_context
        if kind == "bev":
            return self.flow.encode_context(scene)
        if vlm_hidden is None:
            raise ValueError(f"ChainFlow: flow_context={kind!r} needs vlm_hidden (B, L, H_vlm)")
        both = scene if kind == "bev+vlm" else None
        return self.flow.encode_context(vlm_hidden.astype(jnp.float32), vlm_mask, scene=both)

    def score(self, candidates, scene, ego_token, vlm_hidden=None, vlm_mask=None) -> ScorerOutput:
        """Scorer on the candidates; the VLM states are read only with serial_vlm_context."""
        if not self.config.scorer.serial_vlm_context:
            vlm_hidden = vlm_mask = None
        if vlm_hidden is not None and vlm_mask is not None:  # padding may hold anything
            vlm_hidden = jnp.where(vlm_mask[..., None], vlm_hidden, jnp.zeros((), vlm_hidden.dtype))
        return self.scorer(candidates, scene, ego_token, vlm_hidden, vlm_mask=vlm_mask)

    def plan_from_tokens(
        self,
        scene: Float[Array, "B N D"],
        ego_status: Float[Array, "B 11"],
        noise: Float[Array, "B K P 3"] | None = None,
        num_steps: int | None = None,
        vlm_hidden: Float[Array, "B L H_vlm"] | None = None,
        vlm_mask: Bool[Array, "B L"] | None = None,
        max_steps: int | None = None,
    ) -> PlanOutput:
        """Everything after the image encoder, from precomputed scene tokens.

        This is the release's `TrajectoryDecoder` + `ScoreDecoder` glue: ego token, Chain
        proposals, N DDIM steps of the Flow from `noise` (needed iff the model has a Flow),
        scorer on the candidates, argmax. `plan_module` calls it
        after encoding the batch; tests and users with cached scene tokens call it directly.
        With `max_steps`, `num_steps` may be a traced int32 in 1..max_steps (one compilation
        for every N, forward only; see `diffusion.ddim_sample`).
        """
        cfg = self.config
        d, k, p = cfg.encoder.d_model, cfg.num_modes, cfg.chain.num_poses
        if scene.ndim != 3 or scene.shape[-1] != d:
            raise ValueError(f"plan_from_tokens: scene has shape {scene.shape}, wanted (B, N, {d})")
        b = scene.shape[0]
        if ego_status.shape != (b, EGO_STATUS_DIM):
            raise ValueError(
                f"plan_from_tokens: ego_status has shape {ego_status.shape}, wanted ({b}, 11)"
            )
        if self.flow is not None and (noise is None or noise.shape != (b, k, p, 3)):
            got = None if noise is None else noise.shape
            raise ValueError(f"plan_from_tokens: noise has shape {got}, wanted ({b}, {k}, {p}, 3)")
        ego = self.ego_encoder(ego_status)
        proposals = self.chain(ego, scene, ego_status).proposals
        if self.flow is None:
            candidates = proposals
        else:
            n = cfg.ddim_steps if num_steps is None else num_steps
            context = self.context_from(scene, vlm_hidden, vlm_mask)
            candidates = self.flow.sample(
                proposals, ego_status, context, noise, n, max_steps=max_steps
            )
        out = self.score(candidates, scene, ego, vlm_hidden, vlm_mask)
        trajectory = jnp.take_along_axis(candidates, out.selected[:, None, None, None], axis=1)
        valid = jnp.all(jnp.isfinite(trajectory[:, 0]), axis=(1, 2)) & jnp.all(
            jnp.isfinite(out.score), axis=1
        )
        return PlanOutput(
            trajectory[:, 0], out.selected, candidates, proposals, out.score, out.logits, valid
        )


def eval_noise(
    scene_ids: Int[Array, " B"], num_modes: int, num_poses: int, seed: int = EVAL_NOISE_SEED
) -> Float[Array, "B K P 3"]:
    """Deterministic DDIM start noise per scene: N(0, I) from fold_in(key(seed), scene id)."""
    return diffusion.scene_noise(jax.random.key(seed), scene_ids, (num_modes, num_poses, 3))


def check_plan_batch(config: ChainFlowConfig, batch: dict, use_flow: bool = True) -> None:
    """`plan`'s input checks: the keys it reads, their dtypes and shapes (B shared), and, for
    concrete arrays, finite values. VLM padding tokens (vlm_mask False) may hold anything
    when the Flow honours the mask (`FlowConfig.honour_vlm_mask`, the default): they are
    zeroed before use, so only the valid ones must be finite; without it (the release's
    behaviour) every token is read and must be finite."""
    if not isinstance(batch, dict):
        raise TypeError(f"plan: batch must be a dict of arrays, got {type(batch).__name__}")
    keys = ["ego_status"] + (["scene_id"] if use_flow else [])
    keys += ["images" if "images" in batch else "bev"]
    needs_vlm = use_flow and config.flow_context != "bev"
    needs_vlm |= config.scorer.serial_vlm_context
    if needs_vlm:
        keys += ["vlm_hidden"]
    missing = [k for k in keys if k not in batch]
    if missing:
        raise ValueError(
            f"plan: batch lacks {missing} (has {sorted(batch)}); it needs 'bev' (B, C, H, W) or "
            "'images' (B, V, H, W, C), 'ego_status' (B, 11)"
            + (", 'scene_id' (B,) for the Flow's noise" if use_flow else "")
            + (", 'vlm_hidden' (B, L, H_vlm) and 'vlm_mask' (B, L)" if needs_vlm else "")
        )
    fields = {"ego_status": (batch["ego_status"], Float[Array, "B 11"])}
    if use_flow:
        fields["scene_id"] = (batch["scene_id"], Int[Array, " B"])
    if "images" in batch:
        fields["images"] = (batch["images"], Real[Array, "B V H W C"])
    else:
        fields["bev"] = (batch["bev"], Real[Array, "B C H W"])
    if needs_vlm or batch.get("vlm_hidden") is not None:
        fields["vlm_hidden"] = (batch["vlm_hidden"], Float[Array, "B L H_vlm"])
    if batch.get("vlm_mask") is not None:
        fields["vlm_mask"] = (batch["vlm_mask"], Bool[Array, "B L"])
    finite = [n for n in fields if n != "vlm_hidden"]
    check_arrays("plan: batch", fields, finite=finite)
    if "vlm_hidden" in fields:
        mask = batch.get("vlm_mask") if config.flow.honour_vlm_mask else None
        if mask is not None and not is_concrete(mask):
            return
        check_finite("plan: batch", "vlm_hidden", batch["vlm_hidden"], where=mask)


def plan_module(
    model: ChainFlow,
    batch: dict,
    num_steps: int | None = None,
    max_steps: int | None = None,
    check: bool = True,
) -> PlanOutput:
    """Plan with a module (see `plan` for the pure-function form): encode the batch, then
    `ChainFlow.plan_from_tokens` with the scene's deterministic `eval_noise`. `check` runs
    `check_plan_batch` first (False skips it)."""
    cfg = model.config
    if check:
        check_plan_batch(cfg, batch, use_flow=model.flow is not None)
    noise = None
    if model.flow is not None:
        noise = eval_noise(batch["scene_id"], cfg.num_modes, cfg.chain.num_poses)
    return model.plan_from_tokens(
        model.encode_scene(batch), batch["ego_status"], noise, num_steps,
        batch.get("vlm_hidden"), batch.get("vlm_mask"), max_steps,
    )  # fmt: skip


def plan(
    graphdef: nnx.GraphDef,
    state: nnx.State,
    batch: dict,
    num_steps: int | None = None,
    check: bool = True,
) -> PlanOutput:
    """Pure planning function: `jax.jit(plan, static_argnums=(0, 3))(graphdef, state, batch)`.

    batch needs "bev" (B, C, H, W) (or "images" (B, V, H, W, C)), "ego_status" (B, 11),
    "scene_id" (B,) int and, with a VLM-conditioned Flow, "vlm_hidden" (B, L, H_vlm) and
    "vlm_mask" (B, L). check: `check_plan_batch` on the batch (keys, dtypes and shapes at
    trace time; finite values when called outside jit); `PlanOutput.valid` flags non-finite
    plans either way.
    """
    return plan_module(nnx.merge(graphdef, state), batch, num_steps, check=check)


def trainable_filter(config: ChainFlowConfig, stage: int):
    """Stage I: LoRA + everything outside a pretrained ViT (or all of it if not pretrained).
    Stage II: every parameter."""
    if stage == 1 and config.encoder_pretrained:
        return stage_one_trainable
    return nnx.Param
