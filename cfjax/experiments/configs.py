"""Named run configs (frozen dataclasses) and their registry.

Launch any of them with `cfjax-train <name> [--field.sub value ...]` (from a checkout also
`python -m experiments.train ...`), e.g.

    cfjax-train debug                                   # smoke run: tiny world and model
    cfjax-train quickstart                              # CPU, synthetic world
    cfjax-train quickstart --train.stage2-steps 50 --overwrite
    cfjax-train table5_ddim12 --resume

Each model is a whole `ChainFlowConfig` (the presets below); the fields that depend on the
data set (BEV channels and size, VLM width) are filled from its manifest when the run starts.
The ablations mirror the paper's tables on the synthetic world: Table 3 (components),
Table 4 (residual vs trajectory space; 8 vs 12 DiT blocks), Table 5 (DDIM steps at
planning). `paper` holds the paper's NAVSIM settings for 8 GPUs; it needs a real
NAVSIM-derived data set in the cfjax schema (`--data.path`).
"""

from __future__ import annotations

import dataclasses
import difflib

from cfjax.models.chain import ChainConfig
from cfjax.models.chainflow import ChainFlowConfig
from cfjax.models.encoder import EncoderConfig
from cfjax.models.flow import FlowConfig
from cfjax.models.scorer import ScorerConfig
from cfjax.training.config import DataConfig, EvalConfig, RunConfig, TrainConfig

# --- Model presets: whole ChainFlowConfigs ---------------------------------------------------
# Placeholders that `for_dataset` replaces: encoder.image_size, encoder.in_channels,
# flow.vlm_dim and scorer.vlm_dim. flow.vlm_dim holds d_model, so that
# `--model.flow-context bev` gives a valid config before the data set is read.


def tiny_model() -> ChainFlowConfig:
    """The smallest model that has every part (one ViT block of width 32 with rank-2 LoRA,
    d_model 16, 4 modes, 1 refiner layer, 1 DiT block, 1 scorer layer, 2 DDIM steps): for
    the `debug` config and the tests."""
    d = 16
    return ChainFlowConfig(
        encoder=EncoderConfig(
            image_size=(16, 16), patch_size=8, in_channels=8, width=32, depth=1, num_heads=2,
            num_registers=1, num_views=1, num_scene_tokens=4, d_model=d, lora_rank=2,
        ),
        chain=ChainConfig(
            d_model=d, d_ffn=32, num_heads=2, num_modes=4, num_refiner_layers=1,
            refiner_num_heads=1, dropout_rate=0.1,
        ),
        flow=FlowConfig(d_model=d, num_heads=2, d_ffn=32, num_blocks=1, vlm_dim=d),
        scorer=ScorerConfig(d_model=d, d_ffn=32, num_heads=1, num_layers=1, vlm_dim=d),
        ddim_steps=2,
        encoder_pretrained=True,
    )  # fmt: skip


def small_model() -> ChainFlowConfig:
    """`ChainFlowConfig.small` (trains on a 2-core CPU) with rank-8 LoRA and a DiT that
    predicts the clean residual. The eps prediction of the release made every candidate
    worse at a few hundred stage-II steps: DDIM amplifies an undertrained eps model's
    shrunken predictions, while a sample model starts as "proposal unchanged".

    The DiT blocks are rematerialised in the backward pass (`FlowConfig.remat`): at these
    tiny shapes a CPU step is bound by moving the activations the scan saves, not by
    arithmetic, and recomputing them made the stage-II step about 15 % faster (0.35 ->
    0.30 s at batch 16 on a 2-core host; same losses, parameters within 1e-9 after three
    steps)."""
    base = ChainFlowConfig.small(bev_channels=8, bev_size=64, vlm_dim=64)
    return dataclasses.replace(
        base,
        encoder=dataclasses.replace(base.encoder, lora_rank=8),
        flow=dataclasses.replace(base.flow, prediction="sample", remat=True),
    )


def paper_model() -> ChainFlowConfig:
    """The paper's sizes (d 256, K 64, 4 refiner layers, 12 DiT blocks, rank-32 LoRA) on
    one BEV raster: 8-pixel patches, since the ViT's 14-pixel patch needs a raster size that
    is a multiple of 14. The release's input, the 4 cameras of a packed set's cam/ group, is
    `--data.scene-input cameras --data.image-size 672 1148 --model.encoder.patch-size 14`
    (`for_dataset` then builds the encoder for 4 views of 672 x 1148 x 3)."""
    base = ChainFlowConfig.paper()
    encoder = dataclasses.replace(
        base.encoder, image_size=(64, 64), patch_size=8, in_channels=8, num_views=1,
        lora_rank=32,
    )  # fmt: skip
    return dataclasses.replace(base, encoder=encoder)


def with_model(model: ChainFlowConfig, **changes) -> ChainFlowConfig:
    """`model` with top-level fields and, as "part__field" keywords, fields of its parts
    replaced: `with_model(m, use_flow=False, flow__num_blocks=8)`."""
    parts: dict[str, dict] = {}
    top = {}
    for key, value in changes.items():
        part, sep, field = key.partition("__")
        if sep:
            parts.setdefault(part, {})[field] = value
        else:
            top[key] = value
    for part, fields in parts.items():  # on top of a whole part given as well
        top[part] = dataclasses.replace(top.get(part, getattr(model, part)), **fields)
    if top.get("flow_context") == "bev":  # the Flow reads the scene tokens, of width d_model
        flow = top.get("flow", model.flow)
        top["flow"] = dataclasses.replace(flow, vlm_dim=model.encoder.d_model)
    return dataclasses.replace(model, **top)


# --- Runs ------------------------------------------------------------------------------------


def _quickstart() -> RunConfig:
    # 1000 test scenes and 200 twin pairs: a paired PDMS difference of about 1 point, and a
    # decision accuracy 10 points above the blind 50 %, are then beyond 2 standard errors.
    return RunConfig(
        name="quickstart",
        description="CPU, synthetic world: stage I then stage II of the small model.",
        data=DataConfig(test_scenes=1000, twin_pairs=200),
        model=small_model(),
        eval=EvalConfig(num_scenes=1000, batch_size=40),
    )


def _debug() -> RunConfig:
    # Every part of the pipeline, at the least cost (mostly compilation): a 24-scene world with
    # 16 x 16 rasters, the tiny model, a few steps of each stage, checkpoints, validation.
    return RunConfig(
        name="debug",
        description="Smoke run: tiny generated world (data/debug), tiny model, 4 + 2 steps.",
        data=DataConfig(
            path="data/debug", synthetic=True, train_scenes=16, test_scenes=8, bev_size=16,
            vlm_dim=8,
        ),
        model=with_model(tiny_model(), flow__prediction="sample"),
        train=TrainConfig(
            stage1_steps=4, stage2_steps=2, batch_size=8, base_lr=2e-3, log_every=1,
            checkpoint_every=2, keep_checkpoints=2,
        ),
        eval=EvalConfig(num_scenes=8, batch_size=4, num_pictures=1),
    )  # fmt: skip


def _paper() -> RunConfig:
    return RunConfig(
        name="paper",
        description="The paper's NAVSIM v1 settings (8 GPUs x batch 8, 25 + 40 epochs of "
        "navtrain's 103,288 scenes); needs a NAVSIM-derived data set at --data.path (cameras: "
        "--data.scene-input cameras --model.encoder.patch-size 14).",
        data=DataConfig(
            path="data/navsim",
            synthetic=False,
            vlm_dim=1536,
            train_scenes=103288,
            test_scenes=12146,
        ),
        model=paper_model(),
        train=TrainConfig(
            stage1_steps=25 * 103288 // 64,
            stage2_steps=40 * 103288 // 64,
            batch_size=64,
            log_every=100,
            checkpoint_every=2000,
            eval_every=0,
        ),
        eval=EvalConfig(num_scenes=12146, batch_size=64),
    )


def _ablation(name: str, description: str, **model) -> RunConfig:
    base = _quickstart()
    return dataclasses.replace(
        base, name=name, description=description, model=with_model(base.model, **model)
    )


def _ddim(steps: int) -> RunConfig:
    return _ablation(
        f"table5_ddim{steps}",
        f"Table 5: the quickstart model planning with {steps} DDIM steps.",
        ddim_steps=steps,
    )


def _registry() -> dict[str, RunConfig]:
    configs = [
        _quickstart(),
        _debug(),
        _paper(),
        _ablation("table3_chain_only", "Table 3: Chain only (stage I, no Flow).", use_flow=False),
        _ablation(
            "table3_chain_dit_bev",
            "Table 3: Chain + DiT conditioned on BEV scene tokens (no VLM).",
            flow_context="bev",
        ),
        _ablation(
            "table3_chain_dit_vlm",
            "Table 3: Chain + DiT conditioned on the VLM hidden states (the release's model).",
        ),
        _ablation(
            "table3_chain_dit_bev_vlm",
            "Table 3: Chain + DiT conditioned on the BEV scene tokens and the VLM states.",
            flow_context="bev+vlm",
        ),
        _ablation("table4_residual", "Table 4a: the DiT denoises residuals (default)."),
        _ablation(
            "table4_trajectory",
            "Table 4a: the DiT denoises trajectories instead of residuals.",
            flow__space="trajectory",
        ),
        _ablation("table4_blocks8", "Table 4b: 8 DiT blocks.", flow__num_blocks=8),
        _ablation("table4_blocks12", "Table 4b: 12 DiT blocks.", flow__num_blocks=12),
        *[_ddim(n) for n in (2, 4, 8, 12, 16)],
    ]
    return {c.name: c for c in configs}


REGISTRY: dict[str, RunConfig] = _registry()


def get_config(name: str) -> RunConfig:
    """The named config; an unknown name raises with the closest names."""
    if name in REGISTRY:
        return REGISTRY[name]
    close = difflib.get_close_matches(name, REGISTRY, n=3, cutoff=0.5)
    hint = f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""
    raise KeyError(f"unknown config {name!r}.{hint} Known: {', '.join(sorted(REGISTRY))}")
