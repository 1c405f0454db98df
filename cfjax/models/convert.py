"""Load a whole official ChainFlow-VLA state_dict into a `ChainFlow`.

The release's model-level names and where they go:

    hist_encoding.*                                  -> ChainFlow.ego_encoder
    trajectory_decoder.init_feature.weight           -> ChainFlow.chain.init_feature
    trajectory_decoder.trajectory_transformer.*      -> ChainFlow.chain.trajectory_transformer
    trajectory_decoder.ar_decoders.*                 -> ChainFlow.chain.ar_decoders
    trajectory_decoder.diffusion_decoder.*           -> ChainFlow.flow
    score_decoder.*                                  -> ChainFlow.scorer

The image backbone is not part of these names: `load_chainflow` initialises the scene
encoder from `rngs` (or, with `dinov2_state_dict`, loads a DINOv2-with-registers checkpoint
into its ViT via `torch_convert.load_dinov2`; the scene-token queries, their projection and
the LoRA adapters stay at init). Full Lightning checkpoints may keep their
`agent._chainflow_vla_model.` prefixes: they are stripped first.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from typing import Any

from flax import nnx

from cfjax.models import torch_convert as tc
from cfjax.models.chain import ChainConfig
from cfjax.models.chainflow import ChainFlow, ChainFlowConfig
from cfjax.models.encoder import EncoderConfig, SceneEncoder
from cfjax.models.flow import FlowConfig
from cfjax.models.scorer import ScorerConfig, SelectionWeights

# Groups of a model-level state_dict, in the order `load_chainflow` loads them.
EGO_PREFIX = "hist_encoding."
CHAIN_PREFIX = "trajectory_decoder."
FLOW_PREFIX = "trajectory_decoder.diffusion_decoder."
SCORER_PREFIX = "score_decoder."


def config_from_official(
    official: Mapping[str, Any] | str,
    encoder: EncoderConfig | None = None,
    **overrides,
) -> ChainFlowConfig:
    """A `ChainFlowConfig` from the release's config namespace (e.g. `meta/config_json`).

    Args:
      official: the config as a mapping or a JSON string.
      encoder: the scene encoder's config (the release's config does not size the
        backbone); None takes the paper's ViT-S/14 with d_model = `tf_d_model`.
      overrides: replace fields of the result (e.g. `flow_context`).

    The Flow ignores the VLM padding mask, as the release does (`FlowConfig.from_official`);
    pass `flow=dataclasses.replace(cfg.flow, honour_vlm_mask=True)` to honour it.
    """
    cfg = json.loads(official) if isinstance(official, str) else dict(official)
    if cfg.get("diffusion_type", "ddim") != "ddim":
        raise ValueError(f"only the DDIM Flow is supported, got {cfg['diffusion_type']!r}")
    d = int(cfg["tf_d_model"])
    heads = cfg.get("tf_num_head") or 8  # the release's YAML leaves it unset: torch's default 8
    refiner_heads = int(cfg.get("refiner_num_heads", 1))
    chain = ChainConfig(
        d_model=d,
        d_ffn=int(cfg["tf_d_ffn"]),
        num_heads=int(heads),
        num_modes=int(cfg["proposal_num"]),
        num_poses=int(cfg["num_poses"]),
        num_refiner_layers=int(cfg["ref_num"]),
        refiner_num_heads=refiner_heads,
        dt=float(cfg.get("ar_bicycle_dt", 0.5)),
        dropout_rate=float(cfg.get("tf_dropout") or 0.1),  # the release reads unset or 0 as 0.1
    )
    mode_heads = cfg.get("scorer_mode_cross_attn_heads")
    scorer = ScorerConfig(
        d_model=d,
        d_ffn=int(cfg["tf_d_ffn"]),
        num_poses=int(cfg["num_poses"]),
        num_heads=refiner_heads,
        num_layers=int(cfg["scorer_ref_num"]),
        mode_attention=bool(cfg.get("scorer_use_mode_cross_attention", False)),
        mode_attention_heads=int(mode_heads) if mode_heads else ScorerConfig.mode_attention_heads,
        serial_vlm_context=bool(cfg.get("scorer_use_serial_vlm_context", False)),
        vlm_dim=int(cfg["diffusion_vlm_hidden_dim"]),
        weights=SelectionWeights(
            **{k: float(cfg.get(k, getattr(SelectionWeights, k))) for k in _WEIGHT_NAMES}
        ),
    )
    flow = FlowConfig.from_official(cfg)
    encoder = EncoderConfig(d_model=d) if encoder is None else encoder
    base = ChainFlowConfig(
        encoder=encoder,
        chain=chain,
        flow=flow,
        scorer=scorer,
        use_flow=bool(cfg.get("use_diffusion_decoder", True)),
        ddim_steps=int(cfg.get("diffusion_num_inference_steps", 4)),
    )
    return dataclasses.replace(base, **overrides)


_WEIGHT_NAMES = tuple(f.name for f in dataclasses.fields(SelectionWeights))


def official_head_names(state_dict: Mapping[str, Any]) -> list[str]:
    """The entries of a model-level state_dict that `load_chainflow` reads (all but the
    image backbone)."""
    groups = (EGO_PREFIX, CHAIN_PREFIX, SCORER_PREFIX)
    return sorted(k for k in state_dict if k.startswith(groups))


def load_chainflow(
    state_dict: Mapping[str, Any],
    config: ChainFlowConfig,
    *,
    rngs: nnx.Rngs | None = None,
    dinov2_state_dict: Mapping[str, Any] | None = None,
    strict: bool = True,
) -> ChainFlow:
    """A `ChainFlow` holding the official heads' weights (names in the module docstring).

    The heads are built abstractly (`nnx.eval_shape`, no random init) and every one of their
    parameters is replaced; the scene encoder is initialised from `rngs` (default
    `nnx.Rngs(0)`), then optionally takes a DINOv2 checkpoint. With `strict`, entries of the
    head groups that no loader uses raise (the DiT's RoPE buffer excepted). Raises KeyError /
    ValueError naming the entry on a missing name or a shape mismatch.
    """
    sd = tc.model_state_dict(state_dict)
    model = nnx.eval_shape(lambda: ChainFlow(config, rngs=nnx.Rngs(0)))
    tc.load_ego_encoder(model.ego_encoder, sd, EGO_PREFIX.rstrip("."))
    chain_sd = {k: v for k, v in sd.items() if not k.startswith(FLOW_PREFIX)}
    tc.load_chain(model.chain, chain_sd, CHAIN_PREFIX)
    tc.load_scorer(model.scorer, sd, SCORER_PREFIX)
    if config.use_flow:
        model.flow = tc.load_flow(sd, config.flow, prefix=FLOW_PREFIX, strict=strict)
    elif any(k.startswith(FLOW_PREFIX) for k in sd):
        raise ValueError("load_chainflow: the state_dict has a DiT but config.use_flow is False")
    if strict:
        pmaps = (
            ({k: v for k, v in sd.items() if k.startswith(EGO_PREFIX)},
             tc.linear(EGO_PREFIX.rstrip("."), ("proj",)), ""),
            (chain_sd, tc.chain_map(config.chain.num_refiner_layers), CHAIN_PREFIX),
            (sd, _scorer_map(config.scorer), SCORER_PREFIX),
        )  # fmt: skip
        extra = [k for group, pmap, prefix in pmaps for k in tc.unmatched_keys(group, pmap, prefix)]
        if extra:
            raise KeyError(f"load_chainflow: {len(extra)} unused entries, e.g. {extra[:4]}")
    # One compiled init instead of op-by-op eager initialisers (seconds on a small CPU).
    model.encoder = nnx.jit(lambda r: SceneEncoder(config.encoder, rngs=r))(rngs or nnx.Rngs(0))
    if dinov2_state_dict is not None:
        tc.load_dinov2(model.encoder.backbone, dinov2_state_dict)
    return model


def _scorer_map(cfg: ScorerConfig) -> tc.ParamMap:
    return tc.scorer_map(cfg.num_layers, cfg.mode_attention, cfg.serial_vlm_context)


def official_heads_param_count(state_dict: Mapping[str, Any]) -> int:
    """Parameters of the heads in a model-level state_dict (the DiT's RoPE buffer, not a
    parameter, excluded)."""
    sd = tc.model_state_dict(state_dict)
    groups = (EGO_PREFIX, CHAIN_PREFIX, SCORER_PREFIX)
    others = {k: v for k, v in sd.items() if k.startswith(groups) and not k.startswith(FLOW_PREFIX)}
    return tc.official_param_count(others) + tc.official_param_count(sd, FLOW_PREFIX)
