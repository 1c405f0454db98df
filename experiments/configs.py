"""Named run configs (frozen dataclasses) and their registry.

Launch any of them with `python -m experiments.train <name> [--field.sub=value ...]`, e.g.

    python -m experiments.train quickstart                       # CPU, synthetic world
    python -m experiments.train quickstart --train.stage2-steps 50 --overwrite
    python -m experiments.train table5_ddim12 --resume
    python -m experiments.train debug                            # smoke run (tiny world, model)

The ablations mirror the paper's tables on the synthetic world: Table 3 (components),
Table 4 (residual vs trajectory space; 8 vs 12 DiT blocks), Table 5 (DDIM steps at
evaluation). `paper` holds the paper's NAVSIM settings for 8 GPUs; it needs a real
NAVSIM-derived data set in the cfjax schema (`--data.path`).
"""

from __future__ import annotations

import dataclasses
import difflib

from cfjax.training.config import DataConfig, EvalConfig, ModelConfig, RunConfig, TrainConfig


def _quickstart() -> RunConfig:
    # The DiT predicts the clean residual (a departure from the release's eps prediction):
    # at a few hundred stage-II steps eps prediction made every candidate worse (BUILD_NOTES,
    # "The main job").
    return RunConfig(
        name="quickstart",
        description="CPU, synthetic world: stage I then stage II of the small model.",
        model=ModelConfig(flow_prediction="sample"),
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
        model=ModelConfig(preset="tiny", lora_rank=2, flow_prediction="sample"),
        train=TrainConfig(
            stage1_steps=4, stage2_steps=2, batch_size=8, base_lr=2e-3, log_every=1,
            checkpoint_every=2, keep_checkpoints=2,
        ),
        eval=EvalConfig(num_scenes=8, ddim_steps=2, batch_size=4, num_pictures=1),
    )  # fmt: skip


def _paper() -> RunConfig:
    return RunConfig(
        name="paper",
        description="The paper's NAVSIM v1 settings (8 GPUs x batch 8, 25 + 40 epochs of "
        "navtrain's 103,288 scenes); needs a NAVSIM-derived data set at --data.path.",
        data=DataConfig(
            path="data/navsim",
            synthetic=False,
            vlm_dim=1536,
            train_scenes=103288,
            test_scenes=12146,
        ),
        model=ModelConfig(preset="paper", lora_rank=32),
        train=TrainConfig(
            stage1_steps=25 * 103288 // 64,
            stage2_steps=40 * 103288 // 64,
            batch_size=64,
            log_every=100,
            checkpoint_every=2000,
            eval_every=0,
        ),
        eval=EvalConfig(num_scenes=12146, ddim_steps=4, batch_size=64),
    )


def _ablation(name: str, description: str, **model) -> RunConfig:
    base = _quickstart()
    return dataclasses.replace(
        base,
        name=name,
        description=description,
        model=dataclasses.replace(base.model, **model),
    )


def _ddim(steps: int) -> RunConfig:
    base = _quickstart()
    return dataclasses.replace(
        base,
        name=f"table5_ddim{steps}",
        description=f"Table 5: the quickstart model evaluated with {steps} DDIM steps.",
        eval=dataclasses.replace(base.eval, ddim_steps=steps),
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
        _ablation("table3_chain_dit_vlm", "Table 3: Chain + DiT + VLM (the full model)."),
        _ablation("table4_residual", "Table 4a: the DiT denoises residuals (default)."),
        _ablation(
            "table4_trajectory",
            "Table 4a: the DiT denoises trajectories instead of residuals.",
            flow_space="trajectory",
        ),
        _ablation("table4_blocks8", "Table 4b: 8 DiT blocks.", dit_blocks=8),
        _ablation("table4_blocks12", "Table 4b: 12 DiT blocks.", dit_blocks=12),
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
