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
from cfjax.training.config import (
    DataConfig,
    ModelConfig,
    RunConfig,
    config_changes,
    determining_fields,
)

# --- Data ----------------------------------------------------------------------------------


class DataSetError(ValueError):
    """The data set does not exist, is incomplete, or does not fit the run's config."""


def _generate(cfg: DataConfig, path: pathlib.Path, in_process: bool) -> None:
    from cfjax.world.generate import GenerateArgs, generate_dataset

    # Worker processes are forked: not from a process whose JAX runtime already runs threads
    # (multi-process runs), and not for a set of one shard per split (nothing to share out).
    small = max(cfg.train_scenes, cfg.test_scenes) <= GenerateArgs.shard_size

    print(f"generating the synthetic world into {path} "
          f"({cfg.train_scenes} train + {cfg.test_scenes} test scenes)")  # fmt: skip
    # overwrite=False: the generator itself refuses to replace anything that is there.
    generate_dataset(
        GenerateArgs(
            out=str(path), train=cfg.train_scenes, test=cfg.test_scenes, seed=cfg.seed,
            vlm_dim=cfg.vlm_dim, bev_size=cfg.bev_size, overwrite=False,
            workers=1 if in_process or small else GenerateArgs.workers,
        )
    )  # fmt: skip


def ensure_dataset(cfg: DataConfig) -> dict:
    """The data set's manifest. A synthetic set is generated only into an absent or empty
    folder, and only when `cfg.may_generate` (the default path, or --data.synthetic True);
    training never writes into an existing data set. In a multi-process run process 0
    generates and the others wait for it."""
    path = pathlib.Path(cfg.path)
    manifest_path = path / "manifest.json"

    def empty() -> bool:
        return not path.exists() or (path.is_dir() and not any(path.iterdir()))

    # jax.process_index() only under jax.distributed: it starts the JAX runtime, and the
    # generator forks worker processes
    multi = jax.distributed.is_initialized()
    if (not multi or jax.process_index() == 0) and cfg.may_generate and empty():
        _generate(cfg, path, in_process=multi)
    if multi:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("cfjax: data set ready")
    if empty():
        hint = "" if cfg.may_generate else ", or pass --data.synthetic True to generate it"
        raise DataSetError(
            f"no data set at {path}; write one in the cfjax schema (docs/schema.md) there "
            f"or generate one (python -m cfjax.world.generate --out {path}){hint}"
            + (" (in a multi-process run every host must see it)" if multi else "")
        )
    if not path.is_dir():
        raise DataSetError(f"--data.path {path} is not a folder")
    if not manifest_path.is_file():
        raise DataSetError(
            f"{path} has no manifest.json but is not empty (an interrupted generation, or a "
            "data set without its manifest); training does not write into it. Restore the "
            f"manifest, regenerate the set (python -m cfjax.world.generate --out {path} "
            "--overwrite ...) or point --data.path elsewhere"
        )
    try:
        manifest = json.loads(manifest_path.read_text())
    except (OSError, ValueError) as err:
        raise DataSetError(f"{manifest_path} is not readable JSON ({err})") from err
    if not isinstance(manifest, dict) or not isinstance(manifest.get("splits"), dict):
        raise DataSetError(f"{manifest_path} has no 'splits' object (docs/schema.md)")
    have = {k: _split_scenes(manifest, k) for k in manifest["splits"]}
    if cfg.may_generate and have.get("train", 0) < cfg.train_scenes:
        warnings.warn(
            f"{path} holds {have.get('train', 0)} train scenes, the config asks for "
            f"{cfg.train_scenes}; using what is there (regenerate it with "
            "python -m cfjax.world.generate --overwrite for more)",
            stacklevel=2,
        )
    return manifest


def _split_scenes(manifest: dict, split: str) -> int:
    entry = manifest.get("splits", {}).get(split)
    scenes = entry.get("scenes") if isinstance(entry, dict) else None
    return scenes if isinstance(scenes, int) and not isinstance(scenes, bool) else 0


def eval_scene_count(num_scenes: int, batch_size: int, available: int) -> int:
    """Scenes `test_batches` yields: whole batches until `num_scenes` are covered, at most the
    whole batches of the `available` scenes."""
    return min(-(-num_scenes // batch_size), available // batch_size) * batch_size


def check_dataset(config: RunConfig, manifest: dict) -> None:
    """Everything about the data set and the mesh that would otherwise fail at the first or
    the last step: splits present, enough scenes for one batch, batch divisible by the
    processes and devices, the data set's BEV size and VLM width as the config says."""
    from cfjax.data.schema import SCHEMA_VERSION

    path, t, e = pathlib.Path(config.data.path), config.train, config.eval
    version = manifest.get("schema_version")
    if version != SCHEMA_VERSION:
        raise DataSetError(
            f"{path / 'manifest.json'}: schema_version {version!r}, this cfjax reads "
            f"{SCHEMA_VERSION}; convert the data set (docs/schema.md)"
        )
    scenes = {}
    for split in ("train", "test"):
        scenes[split] = _split_scenes(manifest, split)
        if scenes[split] < 1 or not (path / split).is_dir():
            raise DataSetError(
                f"{path} has no {split}/ split (manifest splits: "
                f"{sorted(manifest['splits'])}); training needs train/ and test/ (validation "
                "and evaluation read test/)"
            )
    if scenes["train"] < t.batch_size:
        raise DataSetError(
            f"--train.batch-size {t.batch_size} is more than the {scenes['train']} train "
            f"scenes of {path}; lower it or use a larger data set"
        )
    if scenes["test"] < e.batch_size:
        raise DataSetError(
            f"--eval.batch-size {e.batch_size} is more than the {scenes['test']} test scenes "
            f"of {path} (partial batches are dropped, so nothing would be evaluated); use "
            f"--eval.batch-size {_largest_divisor_at_most(scenes['test'], e.batch_size)} or "
            "a larger test split"
        )
    count, devices = jax.process_count(), jax.device_count()
    if t.batch_size % count or t.batch_size % devices:
        raise ValueError(
            f"--train.batch-size {t.batch_size} must be divisible by the {count} processes "
            f"and the {devices} devices"
        )
    if devices % t.fsdp:
        raise ValueError(f"--train.fsdp {t.fsdp} must divide the number of devices ({devices})")
    world = manifest.get("world", {})
    got = {
        "--data.bev-size": world.get("bev", {}).get("size"),
        "--data.vlm-dim": world.get("vlm_dim"),
    }
    want = {"--data.bev-size": config.data.bev_size, "--data.vlm-dim": config.data.vlm_dim}
    for flag, value in got.items():
        if value != want[flag]:
            raise DataSetError(
                f"{flag} is {want[flag]} but the data set at {path} has {value!r} "
                f"({path / 'manifest.json'}); pass {flag} {value} or point --data.path to a "
                "matching data set"
            )
    if not manifest.get("bev_channels"):
        raise DataSetError(f"{path / 'manifest.json'} lists no bev_channels")
    n = eval_scene_count(e.num_scenes, e.batch_size, scenes["test"])
    if n != e.num_scenes:
        warnings.warn(
            f"evaluating {n} test scenes, not --eval.num-scenes {e.num_scenes} (whole batches "
            f"of --eval.batch-size {e.batch_size}, {scenes['test']} test scenes)",
            stacklevel=2,
        )


def _largest_divisor_at_most(n: int, cap: int) -> int:
    return max(d for d in range(1, min(n, cap) + 1) if n % d == 0)


def _tiny(channels: int, size: int, vlm_dim: int, flow_context: str) -> cf.ChainFlowConfig:
    """The smallest model that has every part: for tests and smoke runs."""
    from cfjax.models.chain import ChainConfig
    from cfjax.models.encoder import EncoderConfig
    from cfjax.models.flow import FlowConfig
    from cfjax.models.scorer import ScorerConfig

    d = 16
    return cf.ChainFlowConfig(
        encoder=EncoderConfig(
            image_size=(size, size), patch_size=8, in_channels=channels, width=32, depth=1,
            num_heads=2, num_registers=1, num_views=1, num_scene_tokens=4, d_model=d,
            lora_rank=2,
        ),
        chain=ChainConfig(
            d_model=d, d_ffn=32, num_heads=2, num_modes=4, num_refiner_layers=1,
            refiner_num_heads=1, dropout_rate=0.1,
        ),
        flow=FlowConfig(
            d_model=d, num_heads=2, d_ffn=32, num_blocks=1,
            vlm_dim=d if flow_context == "bev" else vlm_dim,
        ),
        scorer=ScorerConfig(d_model=d, d_ffn=32, num_heads=1, num_layers=1),
        flow_context=flow_context,
        ddim_steps=2,
        encoder_pretrained=True,
    )  # fmt: skip


def model_config(m: ModelConfig, manifest: dict) -> cf.ChainFlowConfig:
    """The model for this data set (BEV channels, raster size, VLM width from its manifest)."""
    world = manifest["world"]
    channels = len(manifest["bev_channels"])
    size = int(world["bev"]["size"])
    vlm_dim = int(world["vlm_dim"])
    if m.preset == "tiny":
        cfg = _tiny(channels, size, vlm_dim, m.flow_context)
    elif m.preset == "small":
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
    patch = cfg.encoder.patch_size
    if size % patch:
        raise DataSetError(
            f"the data set's BEV size {size} is not a multiple of the {m.preset!r} preset's "
            f"patch size {patch}; use a data set with --data.bev-size a multiple of {patch}"
        )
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
        raise ValueError(
            f"--model.d-model {m.d_model}: the {m.preset!r} preset's width is {enc.d_model}; "
            "leave --model.d-model unset and choose --model.preset instead"
        )
    return dataclasses.replace(
        cfg, encoder=enc, chain=chain, flow=flow, use_flow=m.use_flow, dtype=m.compute_dtype
    )


# --- Evaluation ----------------------------------------------------------------------------


def test_batches(config: RunConfig, num_scenes: int):
    """Unshuffled test batches covering the first `num_scenes` scenes (last batch dropped if
    partial, so every batch has the static shape)."""
    path = pathlib.Path(config.data.path) / "test"
    it = make_iterator(
        str(path), config.eval.batch_size, shuffle=False, num_epochs=1, drop_remainder=True,
        on_bad_scene=_bad_scenes(config.data),
    )  # fmt: skip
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
    batches = list(test_batches(config, num_scenes))
    for batch in tqdm(batches, desc=desc, leave=False, disable=jax.process_index() != 0):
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


def _bad_scenes(data: DataConfig) -> str:
    """The loader's `on_bad_scene` for --data.skip-bad-scenes."""
    return "skip" if data.skip_bad_scenes else "raise"


def stage_identity(config: RunConfig, manifest: dict, stage: int) -> dict:
    """What determines a stage's computation: its config fields (`determining_fields`) and
    the data set it reads. Stored with every checkpoint; a resume compares it."""
    world = manifest.get("world", {})
    dataset = {
        "seed": manifest.get("seed"),
        "schema_version": manifest.get("schema_version"),
        "splits": {k: _split_scenes(manifest, k) for k in sorted(manifest.get("splits", {}))},
        "bev_size": world.get("bev", {}).get("size"),
        "vlm_dim": world.get("vlm_dim"),
    }
    return {"stage": stage, "fields": determining_fields(config, stage), "dataset": dataset}


def _stage_spec(
    config: RunConfig,
    model_cfg: cf.ChainFlowConfig,
    stage: int,
    steps: int,
    init_params: Callable | None = None,
    manifest: dict | None = None,
    allow_config_change: bool = False,
) -> loop.StageSpec:
    t = config.train
    online = t.online_pdm_targets
    loss = obj.stage_one_loss if stage == 1 else obj.stage_two_loss
    process, count = jax.process_index(), jax.process_count()
    if t.batch_size % count:
        raise ValueError(f"--train.batch-size {t.batch_size} not divisible by {count} processes")

    def make_data():
        return make_iterator(
            str(pathlib.Path(config.data.path) / "train"), t.batch_size // count,
            seed=t.seed + stage, shard_index=process, shard_count=count,
            num_threads=config.data.num_threads, on_bad_scene=_bad_scenes(config.data),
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
        config=stage_identity(config, manifest or {}, stage),
        validate_every=t.eval_every,
        allow_config_change=allow_config_change,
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
    config: RunConfig,
    run_dir: pathlib.Path,
    manifest: dict,
    stage_one: loop.StageResult | None,
    allow_config_change: bool = False,
) -> tuple[loop.StageResult, loop.StageResult | None, cf.ChainFlowConfig]:
    """Stage I (unless given), then stage II if the model has a Flow."""
    model_cfg = model_config(config.model, manifest)
    cfg1 = dataclasses.replace(model_cfg, use_flow=False)
    kw = {"manifest": manifest, "allow_config_change": allow_config_change}
    if stage_one is None:
        spec1 = _stage_spec(config, cfg1, 1, config.train.stage1_steps, **kw)
        stage_one = loop.run_stage(spec1, run_dir / "stage1")
    stage_two = None
    if model_cfg.use_flow and config.train.stage2_steps > 0:
        init = stage_two_init(stage_one)
        spec = _stage_spec(config, model_cfg, 2, config.train.stage2_steps, init, **kw)
        stage_two = loop.run_stage(spec, run_dir / "stage2")
    return stage_one, stage_two, model_cfg


class ConfigChangedError(ValueError):
    """A resume whose config differs from the run's in a field that changes what it computes."""


def check_config_change(
    run_dir: pathlib.Path, config: RunConfig, allow: bool, how: str = "--overwrite"
) -> None:
    """Compare `config` with the run folder's config.json (a resume): a changed field that
    determines the run raises, naming it, unless `allow` (then a warning lists them)."""
    path = run_dir / "config.json"
    if not path.is_file():
        return
    try:
        stored = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ConfigChangedError(f"{path} is not readable JSON ({err}); {how}") from err
    changes = config_changes(stored, config)
    if not changes:
        return
    listed = "; ".join(changes)
    if allow:
        warnings.warn(f"resuming {run_dir} with a changed config: {listed}", stacklevel=2)
        return
    raise ConfigChangedError(
        f"{run_dir} was trained with another config ({path}): {changes[0]}"
        + (f" (and {len(changes) - 1} more: {listed})" if len(changes) > 1 else "")
        + f". Resume with the same values, start over with {how} or a new --workdir, or pass "
        "--allow-config-change to continue anyway"
    )


def prepare(
    config: RunConfig,
    resume: bool,
    overwrite: bool,
    allow_config_change: bool = False,
    how: str = "--overwrite",
) -> tuple[pathlib.Path, dict]:
    """Everything before step 1: the run folder (--resume / --overwrite rules, a changed
    config refused), the data set (generated if allowed), its checks, both stages' model
    configs; then config.json. Returns (run folder, manifest)."""
    run_dir = pathlib.Path(config.run_dir)
    had_checkpoints = any(run_dir.rglob("checkpoints/*")) if run_dir.is_dir() else False
    if resume and had_checkpoints and not overwrite:
        check_config_change(run_dir, config, allow_config_change, how)
    run_dir = ck.prepare_run_folder(config.run_dir, resume, overwrite)
    manifest = ensure_dataset(config.data)
    check_dataset(config, manifest)
    model_config(config.model, manifest)
    if jax.process_index() == 0:
        ck.save_json(run_dir / "config.json", dataclasses.asdict(config))
    return run_dir, manifest


def train_and_evaluate(
    config: RunConfig, resume: bool = False, overwrite: bool = False,
    allow_config_change: bool = False,
) -> dict:  # fmt: skip
    """Train both stages of `config`, evaluate on the test split, write the report."""
    run_dir, manifest = prepare(config, resume, overwrite, allow_config_change)
    stage_one, stage_two, model_cfg = train_stages(
        config, run_dir, manifest, None, allow_config_change
    )
    final = stage_two or stage_one
    state = nnx.merge_state(final.params, final.frozen)
    summary, examples = evaluate_model(
        config, final.graphdef, state, config.eval.num_scenes,
        keep_examples=config.eval.num_pictures, desc="test",
    )  # fmt: skip
    results = {config.name: summary}
    if jax.process_index() == 0:
        table = ev.write_report(run_dir, results)
        draw_examples(examples, run_dir / "pictures", config.name)
        print(table)
    return results
