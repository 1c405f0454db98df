"""ChainFlow-VLA's main job: data -> stage I -> stage II -> evaluation, from one RunConfig.

    train_and_evaluate(config)          # what `python -m experiments.train <name>` runs

Run folder (default runs/<name>): config.json, stage1/ and stage2/ (each with checkpoints/,
metrics.jsonl, tensorboard/), eval.json + eval.md (PDMS and sub-scores on the test split),
pictures/*.png (BEV plots of chosen trajectories). Stage II starts from stage I's final
parameters; a finished stage is not trained again on --resume.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import pathlib
import warnings
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from tqdm.auto import tqdm

from cfjax.data.loader import make_iterator, to_pdm_scene
from cfjax.models import chainflow as cf
from cfjax.training import checkpoints as ck
from cfjax.training import evaluate as ev
from cfjax.training import loop
from cfjax.training import objectives as obj
from cfjax.training import state as st
from cfjax.training.config import DataConfig, ModelConfig, RunConfig

# --- Data ----------------------------------------------------------------------------------


def ensure_dataset(cfg: DataConfig) -> dict:
    """The data set's manifest; a missing synthetic set is generated first."""
    path = pathlib.Path(cfg.path)
    manifest_path = path / "manifest.json"
    if not manifest_path.exists():
        if not cfg.synthetic:
            raise FileNotFoundError(
                f"no data set at {path} (missing {manifest_path}); write one in the cfjax "
                "schema (docs/schema.md) or use --data.synthetic"
            )
        from cfjax.world.generate import GenerateArgs, generate_dataset

        print(f"generating the synthetic world into {path} "
              f"({cfg.train_scenes} train + {cfg.test_scenes} test scenes)")  # fmt: skip
        generate_dataset(
            GenerateArgs(
                out=str(path), train=cfg.train_scenes, test=cfg.test_scenes, seed=cfg.seed,
                vlm_dim=cfg.vlm_dim, bev_size=cfg.bev_size, overwrite=True,
            )
        )  # fmt: skip
    manifest = json.loads(manifest_path.read_text())
    have = {k: v["scenes"] for k, v in manifest["splits"].items()}
    if cfg.synthetic and have.get("train", 0) < cfg.train_scenes:
        warnings.warn(
            f"{path} holds {have.get('train', 0)} train scenes, the config asks for "
            f"{cfg.train_scenes}; using what is there (delete the folder to regenerate)",
            stacklevel=2,
        )
    return manifest


def model_config(m: ModelConfig, manifest: dict) -> cf.ChainFlowConfig:
    """The model for this data set (BEV channels, raster size, VLM width from its manifest)."""
    world = manifest["world"]
    channels = len(manifest["bev_channels"])
    size = int(world["bev"]["size"])
    vlm_dim = int(world["vlm_dim"])
    if m.preset == "small":
        cfg = cf.ChainFlowConfig.small(channels, size, vlm_dim, flow_context=m.flow_context)
    else:
        base = cf.ChainFlowConfig.paper()
        patch = 14 if size % 14 == 0 else 8
        cfg = dataclasses.replace(
            base,
            encoder=dataclasses.replace(
                base.encoder, image_size=(size, size), patch_size=patch, in_channels=channels,
                num_views=1,
            ),
            flow=dataclasses.replace(
                base.flow, vlm_dim=base.flow.d_model if m.flow_context == "bev" else vlm_dim
            ),
            flow_context=m.flow_context,
        )  # fmt: skip
    chain, flow, enc = cfg.chain, cfg.flow, cfg.encoder
    if m.num_modes is not None:
        chain = dataclasses.replace(chain, num_modes=m.num_modes)
    if m.num_refiner_layers is not None:
        chain = dataclasses.replace(chain, num_refiner_layers=m.num_refiner_layers)
    if m.dit_blocks is not None:
        flow = dataclasses.replace(flow, num_blocks=m.dit_blocks)
    flow = dataclasses.replace(
        flow,
        space=m.flow_space,
        use_proposal_tokens=m.use_proposal_tokens,
        remat=m.remat_dit,
        prediction=m.flow_prediction,
    )
    enc = dataclasses.replace(enc, lora_rank=m.lora_rank)
    if m.d_model is not None and m.d_model != enc.d_model:
        raise ValueError("--model.d-model is set by the preset; choose --model.preset instead")
    return dataclasses.replace(
        cfg, encoder=enc, chain=chain, flow=flow, use_flow=m.use_flow, dtype=m.compute_dtype
    )


# --- Evaluation ----------------------------------------------------------------------------


def test_batches(config: RunConfig, num_scenes: int):
    """Unshuffled test batches covering the first `num_scenes` scenes (last batch dropped if
    partial, so every batch has the static shape)."""
    path = pathlib.Path(config.data.path) / "test"
    it = make_iterator(
        str(path), config.eval.batch_size, shuffle=False, num_epochs=1, drop_remainder=True
    )
    n = 0
    for batch in it:
        if n >= num_scenes:
            break
        n += len(batch["scene_id"])
        yield batch


@functools.partial(jax.jit, static_argnums=(0, 3))
def _plan_jit(graphdef, state, batch, num_steps):
    return cf.plan(graphdef, state, batch, num_steps)


def _device_batch(batch: dict) -> dict:
    return {k: jnp.asarray(v) for k, v in batch.items()}


def evaluate_model(
    config: RunConfig,
    graphdef: nnx.GraphDef,
    state: nnx.State,
    num_scenes: int,
    num_steps: int | None = None,
    keep_examples: int = 0,
    desc: str = "eval",
) -> tuple[dict[str, float], list[dict]]:
    """Mean PDMS and sub-scores of `plan` over the test split, plus a few examples to draw."""
    num_steps = num_steps or config.eval.ddim_steps
    per_scene: dict[str, list[np.ndarray]] = {k: [] for k in ev.SUBSCORES}
    examples: list[dict] = []
    for batch in tqdm(list(test_batches(config, num_scenes)), desc=desc, leave=False):
        dev = _device_batch(batch)
        out = _plan_jit(graphdef, state, dev, num_steps)
        scores = ev.score_trajectories(to_pdm_scene(dev), out.trajectory)
        for k in ev.SUBSCORES:
            per_scene[k].append(scores[k])
        for i in range(min(len(batch["scene_id"]), keep_examples - len(examples))):
            examples.append({
                "scene": {k: np.asarray(v[i]) for k, v in batch.items()},
                "proposals": np.asarray(out.proposals[i]),
                "candidates": np.asarray(out.candidates[i]),
                "chosen": np.asarray(out.trajectory[i]),
                "pdms": float(scores["pdms"][i]),
            })  # fmt: skip
    return ev.summarize({k: np.concatenate(v) for k, v in per_scene.items()}), examples


def evaluate_constant_velocity(config: RunConfig, num_scenes: int) -> dict[str, float]:
    per_scene: dict[str, list[np.ndarray]] = {k: [] for k in ev.SUBSCORES}
    for batch in test_batches(config, num_scenes):
        dev = _device_batch(batch)
        scores = ev.score_trajectories(to_pdm_scene(dev), ev.constant_velocity(dev["ego_status"]))
        for k in ev.SUBSCORES:
            per_scene[k].append(scores[k])
    return ev.summarize({k: np.concatenate(v) for k, v in per_scene.items()})


def draw_examples(examples: list[dict], folder: pathlib.Path, tag: str) -> list[str]:
    """BEV pictures like the paper's figures: expert green, AR proposals grey, refined
    candidates cyan, chosen red."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cfjax.viz import draw_scene

    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, ex in enumerate(examples):
        fig, ax = plt.subplots(figsize=(4.5, 5.2))
        same = np.allclose(ex["candidates"], ex["proposals"])
        draw_scene(
            ax, ex["scene"], proposals=ex["proposals"],
            candidates=None if same else ex["candidates"], chosen=ex["chosen"],
        )  # fmt: skip
        ax.set_xlabel(f"{tag}: PDMS {100 * ex['pdms']:.1f}", fontsize=8)
        ax.legend(loc="lower right", fontsize=6)
        fig.tight_layout()
        path = folder / f"{tag}_{i:02d}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(str(path))
    return paths


# --- Training ------------------------------------------------------------------------------


def _stage_spec(
    config: RunConfig,
    model_cfg: cf.ChainFlowConfig,
    stage: int,
    steps: int,
    init_params: Callable | None = None,
) -> loop.StageSpec:
    t = config.train
    online = t.online_pdm_targets
    loss = obj.stage_one_loss if stage == 1 else obj.stage_two_loss
    process, count = jax.process_index(), jax.process_count()
    if t.batch_size % count:
        raise ValueError(f"batch_size {t.batch_size} not divisible by {count} processes")

    def make_data():
        return make_iterator(
            str(pathlib.Path(config.data.path) / "train"), t.batch_size // count,
            seed=t.seed + stage, shard_index=process, shard_count=count,
        )  # fmt: skip

    def validate(graphdef, params, frozen):
        state = nnx.merge_state(params, frozen)
        n = min(config.eval.num_scenes, 4 * config.eval.batch_size)
        summary, _ = evaluate_model(config, graphdef, state, n, desc=f"validate stage {stage}")
        return {"val_pdms": summary["pdms"], **{f"val_{k}": v for k, v in summary.items()}}

    return loop.StageSpec(
        name=f"stage {stage}",
        make_model=lambda rngs: cf.ChainFlow(model_cfg, rngs=rngs),
        trainable=cf.trainable_filter(model_cfg, stage),
        loss_fn=functools.partial(loss, online_targets=online),
        make_data=make_data,
        total_steps=steps,
        global_batch=t.batch_size,
        validate=validate,
        init_params=init_params,
        base_lr=t.base_lr,
        weight_decay=t.weight_decay,
        warmup_fraction=t.warmup_fraction,
        seed=t.seed + 10 * stage,
        log_every=t.log_every,
        checkpoint_every=t.checkpoint_every,
        keep_checkpoints=t.keep_checkpoints,
        fsdp=t.fsdp,
        config=json.loads(json.dumps(dataclasses.asdict(config))),
    )


def stage_two_init(stage_one: loop.StageResult):
    """`init_params` that copies every stage-I parameter (same path and shape) into the
    fresh stage-II state; the Flow keeps its fresh (adaLN-Zero) init."""
    source = nnx.merge_state(stage_one.params, stage_one.frozen).to_pure_dict()

    def init(params, frozen):
        total = 0
        for part in (params, frozen):
            merged, copied = st.merge_pure(part.to_pure_dict(), source)
            nnx.replace_by_pure_dict(part, merged)
            total += len(copied)
        if not total:
            raise ValueError("stage II shares no parameter with stage I")
        return params, frozen

    return init


def train_stages(
    config: RunConfig, run_dir: pathlib.Path, manifest: dict, stage_one: loop.StageResult | None
) -> tuple[loop.StageResult, loop.StageResult | None, cf.ChainFlowConfig]:
    """Stage I (unless given), then stage II if the model has a Flow."""
    model_cfg = model_config(config.model, manifest)
    if stage_one is None:
        cfg1 = dataclasses.replace(model_cfg, use_flow=False)
        stage_one = loop.run_stage(
            _stage_spec(config, cfg1, 1, config.train.stage1_steps), run_dir / "stage1"
        )
    stage_two = None
    if model_cfg.use_flow and config.train.stage2_steps > 0:
        spec = _stage_spec(
            config, model_cfg, 2, config.train.stage2_steps, init_params=stage_two_init(stage_one)
        )
        stage_two = loop.run_stage(spec, run_dir / "stage2")
    return stage_one, stage_two, model_cfg


def train_and_evaluate(config: RunConfig, resume: bool = False, overwrite: bool = False) -> dict:
    """Train both stages of `config`, evaluate on the test split, write the report."""
    run_dir = ck.prepare_run_folder(config.run_dir, resume, overwrite)
    ck.save_json(run_dir / "config.json", dataclasses.asdict(config))
    manifest = ensure_dataset(config.data)
    stage_one, stage_two, model_cfg = train_stages(config, run_dir, manifest, None)
    final = stage_two or stage_one
    state = nnx.merge_state(final.params, final.frozen)
    summary, examples = evaluate_model(
        config, final.graphdef, state, config.eval.num_scenes,
        keep_examples=config.eval.num_pictures, desc="test",
    )  # fmt: skip
    results = {config.name: summary}
    table = ev.write_report(run_dir, results)
    draw_examples(examples, run_dir / "pictures", config.name)
    print(table)
    return results
