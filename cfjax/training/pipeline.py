"""ChainFlow-VLA's training pipeline: data -> stage I -> stage II -> evaluation, from one
RunConfig.

    train_and_evaluate(config)          # what `cfjax-train <name>` runs

Run folder (default runs/<name>): config.json, stage1/ and stage2/ (each with checkpoints/,
metrics.jsonl, tensorboard/), eval.json + eval.md (PDMS and sub-scores on the test split),
pictures/*.png (BEV plots of chosen trajectories). Stage II starts from stage I's final
parameters; a finished stage is not trained again on --resume. `cfjax.load_planner` loads a
trained run's planner back.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import pathlib
import threading
import warnings
from collections.abc import Callable

import jax
from flax import nnx

from cfjax.data.loader import SceneInputs, make_iterator, pad_config
from cfjax.models import chainflow as cf
from cfjax.training import checkpoints as ck
from cfjax.training import evaluate as ev
from cfjax.training import loop
from cfjax.training import objectives as obj
from cfjax.training import state as st
from cfjax.training.config import (
    DataConfig,
    DataSetError,
    RunConfig,
    config_changes,
    determining_fields,
    for_dataset,
)
from cfjax.training.evaluate import eval_scene_count

# --- Data ----------------------------------------------------------------------------------


def _generate(cfg: DataConfig, path: pathlib.Path, in_process: bool) -> None:
    from cfjax.world.generate import GenerateArgs, generate_dataset

    # Worker processes are forked: not from a process whose JAX runtime already runs threads
    # (multi-process runs), and not for a set of one shard per split (nothing to share out).
    small = max(cfg.train_scenes, cfg.test_scenes, 2 * cfg.twin_pairs) <= GenerateArgs.shard_size
    twins = f" + {cfg.twin_pairs} twin pairs" if cfg.twin_pairs else ""
    print(f"generating the synthetic world into {path} "
          f"({cfg.train_scenes} train + {cfg.test_scenes} test scenes{twins})")  # fmt: skip
    # overwrite=False: the generator itself refuses to replace anything that is there.
    generate_dataset(
        GenerateArgs(
            out=str(path), train=cfg.train_scenes, test=cfg.test_scenes, twin=cfg.twin_pairs,
            seed=cfg.seed,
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
    have = {k: split_scenes(manifest, k) for k in manifest["splits"]}
    wanted = {"train": cfg.train_scenes, "test": cfg.test_scenes, "twin": 2 * cfg.twin_pairs}
    for split, want in wanted.items():
        if cfg.may_generate and have.get(split, 0) < want:
            warnings.warn(
                f"{path} holds {have.get(split, 0)} {split} scenes, the config asks for "
                f"{want}; using what is there (regenerate it with "
                "python -m cfjax.world.generate --overwrite for more)",
                stacklevel=2,
            )
    return manifest


def split_scenes(manifest: dict, split: str) -> int:
    """Scenes of `split` in a data set's manifest (0 if it has no such split)."""
    entry = manifest.get("splits", {}).get(split)
    scenes = entry.get("scenes") if isinstance(entry, dict) else None
    return scenes if isinstance(scenes, int) and not isinstance(scenes, bool) else 0


def check_schema_version(manifest: dict, path: pathlib.Path) -> None:
    """The data set at `path` is in the schema version this cfjax reads."""
    from cfjax.data.schema import SCHEMA_VERSION

    version = manifest.get("schema_version")
    if version != SCHEMA_VERSION:
        raise DataSetError(
            f"{path / 'manifest.json'}: schema_version {version!r}, this cfjax reads "
            f"{SCHEMA_VERSION}; convert the data set (docs/schema.md)"
        )


def check_dataset(config: RunConfig, manifest: dict) -> None:
    """Everything about the data set and the mesh that would otherwise fail at the first or
    the last step: splits present, enough scenes for one batch, batch divisible by the
    processes and devices, the data set's BEV size and VLM width as the config says, a BEV
    size the encoder's patch size divides."""
    path, t, e = pathlib.Path(config.data.path), config.train, config.eval
    check_schema_version(manifest, path)
    scenes = {}
    for split in ("train", "test"):
        scenes[split] = split_scenes(manifest, split)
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
    check_vlm_states(config, manifest, path)
    check_cameras(config, manifest, path)
    for_dataset(config.model, manifest, config.data)  # the patch size must divide the input
    n = eval_scene_count(e.num_scenes, e.batch_size, scenes["test"])
    if n != e.num_scenes:
        warnings.warn(
            f"evaluating {n} test scenes, not --eval.num-scenes {e.num_scenes} (whole batches "
            f"of --eval.batch-size {e.batch_size}, {scenes['test']} test scenes)",
            stacklevel=2,
        )


def check_vlm_states(config: RunConfig, manifest: dict, path: pathlib.Path) -> None:
    """A set without VLM states (a packed NAVSIM set records navsim.vlm_length 0) trains a
    Flow only when it reads the BEV scene tokens: with "vlm" / "bev+vlm" every VLM token
    would be padding."""
    nav = manifest.get("navsim")
    if not isinstance(nav, dict) or int(nav.get("vlm_length", 1)) > 0:
        return
    model = config.model
    if model.use_flow and config.train.stage2_steps > 0 and model.flow_context != "bev":
        raise DataSetError(
            f"{path / 'manifest.json'} holds no VLM states (navsim.vlm_length 0), but the "
            f"Flow reads them (--model.flow-context {model.flow_context}); pass "
            "--model.flow-context bev, or --train.stage2-steps 0 / --model.use-flow False "
            "for a stage-I planner"
        )


def check_cameras(config: RunConfig, manifest: dict, path: pathlib.Path) -> None:
    """--data.scene-input cameras needs a set with the `cam/` shard group."""
    if config.data.scene_input != "cameras":
        return
    groups = manifest.get("shard_groups") or []
    if "cam" not in groups:
        raise DataSetError(
            f"{path / 'manifest.json'} holds no camera images (shard groups {list(groups)}), "
            "but --data.scene-input is cameras; pass --data.scene-input bev, or pack the set "
            "from a staging export with the cam group"
        )


def check_fits(config: RunConfig, manifest: dict, path: pathlib.Path) -> None:
    """A trained planner (`config` from its run folder) fits the data set of `manifest` (at
    `path`, its manifest.json): the schema, the input (BEV raster or cameras, as the run's
    --data.scene-input), the VLM width and the shard groups are those it was built for."""
    from cfjax.training.config import for_dataset

    check_schema_version(manifest, path.parent)
    try:
        built = for_dataset(config.model, manifest, config.data)
    except (KeyError, TypeError) as err:
        raise DataSetError(f"{path}: no world.bev.size / world.vlm_dim / bev_channels "
                           f"({err})") from None  # fmt: skip
    for field in ("encoder", "scorer", "flow"):
        if getattr(built, field) != getattr(config.model, field):
            raise DataSetError(
                f"{path} does not fit the planner: its BEV raster / channels / cameras / VLM "
                f"width give model.{field} {getattr(built, field)}, the run was trained with "
                f"{getattr(config.model, field)}; evaluate on a data set like the training one"
            )
    check_cameras(config, manifest, path.parent)
    check_vlm_states(config, manifest, path.parent)


def scene_inputs(config: RunConfig, model: cf.ChainFlowConfig) -> SceneInputs:
    """What the loader reads for `model` (one stage's): the `vlm/` group only when the model
    reads VLM states (a Flow on "vlm" / "bev+vlm", or the scorer's serial VLM context), the
    `cam/` group with --data.scene-input cameras."""
    reads_vlm = (model.use_flow and model.flow_context != "bev") or bool(
        model.scorer.serial_vlm_context
    )
    cameras = config.data.image_size if config.data.scene_input == "cameras" else None
    return SceneInputs(vlm=reads_vlm, cameras=cameras, mask_vlm_pad=config.data.mask_vlm_pad_rows)


def _largest_divisor_at_most(n: int, cap: int) -> int:
    return max(d for d in range(1, min(n, cap) + 1) if n % d == 0)


# --- Training ------------------------------------------------------------------------------


def stage_identity(config: RunConfig, manifest: dict, stage: int) -> dict:
    """What determines a stage's computation: its config fields (`determining_fields`) and
    the data set it reads. Stored with every checkpoint; a resume compares it."""
    world = manifest.get("world", {})
    dataset = {
        "seed": manifest.get("seed"),
        "schema_version": manifest.get("schema_version"),
        "splits": {k: split_scenes(manifest, k) for k in sorted(manifest.get("splits", {}))},
        "bev_size": world.get("bev", {}).get("size"),
        "bev_channels": manifest.get("bev_channels"),
        "vlm_dim": world.get("vlm_dim"),
    }
    if manifest.get("shard_groups"):  # absent for sets without groups: old identities hold
        dataset["shard_groups"] = list(manifest["shard_groups"])
    return {"stage": stage, "fields": determining_fields(config, stage), "dataset": dataset}


def _stage_spec(
    config: RunConfig,
    model_cfg: cf.ChainFlowConfig,
    stage: int,
    steps: int,
    init_params: Callable | None = None,
    manifest: dict | None = None,
    allow_config_change: bool = False,
    label: str = "",
) -> loop.StageSpec:
    t = config.train
    online = t.online_pdm_targets
    loss = obj.stage_one_loss if stage == 1 else obj.stage_two_loss
    process, count = jax.process_index(), jax.process_count()
    if t.batch_size % count:
        raise ValueError(f"--train.batch-size {t.batch_size} not divisible by {count} processes")
    inputs = scene_inputs(config, model_cfg)

    def make_data():
        return make_iterator(
            str(pathlib.Path(config.data.path) / "train"), t.batch_size // count,
            seed=t.seed + stage, shard_index=process, shard_count=count,
            num_threads=config.data.num_threads, on_bad_scene=config.data.on_bad_scene,
            withhold_vlm=config.data.withhold_vlm, inputs=inputs,
            pad=pad_config(manifest or {}, read_vlm=bool(inputs.vlm)),
        )  # fmt: skip

    def validate(graphdef, params, frozen):
        state = nnx.merge_state(params, frozen)
        n = min(config.eval.num_scenes, 4 * config.eval.batch_size)
        summary = ev.evaluate_model(
            config, graphdef, state, n, desc=f"validate stage {stage}", inputs=inputs
        ).summary
        return {"val_pdms": summary["pdms"], **{f"val_{k}": v for k, v in summary.items()}}

    return loop.StageSpec(
        name=f"stage {stage}" + (f" ({label})" if label else ""),
        make_model=lambda rngs: cf.ChainFlow(model_cfg, rngs=rngs),
        trainable=cf.trainable_filter(model_cfg, stage),
        loss_fn=functools.partial(loss, online_targets=online),
        make_data=make_data,
        total_steps=steps,
        train=t,
        stage=stage,
        validate=validate,
        init_params=init_params,
        config=stage_identity(config, manifest or {}, stage),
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
    *,
    stage_two: bool = True,
    label: str = "",
    stop: threading.Event | None = None,
) -> tuple[loop.StageResult, loop.StageResult | None, cf.ChainFlowConfig]:
    """Stage I (unless given), then stage II if the model has a Flow (and `stage_two`).
    Returns both results and the model config for the data set (`for_dataset`). `label`
    names the stages in progress bars and errors (e.g. the run's row); `stop`: see
    `loop.run_stage`."""
    model_cfg = for_dataset(config.model, manifest, config.data)
    cfg1 = dataclasses.replace(model_cfg, use_flow=False)
    kw = {"manifest": manifest, "allow_config_change": config.allow_config_change,
          "label": label}  # fmt: skip
    if stage_one is None:
        spec1 = _stage_spec(config, cfg1, 1, config.train.stage1_steps, **kw)
        stage_one = loop.run_stage(spec1, run_dir / "stage1", stop=stop)
    result_two = None
    if stage_two and model_cfg.use_flow and config.train.stage2_steps > 0:
        init = stage_two_init(stage_one)
        spec = _stage_spec(config, model_cfg, 2, config.train.stage2_steps, init, **kw)
        result_two = loop.run_stage(spec, run_dir / "stage2", stop=stop)
    return stage_one, result_two, model_cfg


def lower_stage_two(config: RunConfig, manifest: dict) -> jax.stages.Lowered:
    """`config`'s stage-II train step lowered from shapes alone (`loop.lower_stage`): its
    `.compile()`, e.g. in a thread while stage I trains, fills the persistent compilation
    cache that stage II then loads the program from."""
    model_cfg = for_dataset(config.model, manifest, config.data)
    spec = _stage_spec(config, model_cfg, 2, config.train.stage2_steps, manifest=manifest)
    return loop.lower_stage(spec)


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


def prepare(config: RunConfig, how: str = "--overwrite") -> tuple[pathlib.Path, dict]:
    """Everything before step 1: the run folder (`config.resume` / `config.overwrite` rules,
    a changed config refused unless `config.allow_config_change`), the data set (generated if
    allowed), its checks and the model for it; then config.json, with the model as built
    for the data set (what `cfjax.load_planner` rebuilds). Returns (run folder, manifest)."""
    run_dir = pathlib.Path(config.run_dir)
    had_checkpoints = any(run_dir.rglob("checkpoints/*")) if run_dir.is_dir() else False
    if config.resume and had_checkpoints and not config.overwrite:
        check_config_change(run_dir, config, config.allow_config_change, how)
    run_dir = ck.prepare_run_folder(config.run_dir, config.resume, config.overwrite)
    manifest = ensure_dataset(config.data)
    check_dataset(config, manifest)
    write_config(run_dir, config, manifest)
    return run_dir, manifest


def write_config(run_dir: pathlib.Path, config: RunConfig, manifest: dict) -> None:
    """The run folder's config.json (process 0): `config` with the model as built for the
    data set (`for_dataset`), what `load_planner` rebuilds the model from."""
    if jax.process_index() == 0:
        built = dataclasses.replace(config, model=for_dataset(config.model, manifest, config.data))
        pathlib.Path(run_dir).mkdir(parents=True, exist_ok=True)
        ck.save_json(pathlib.Path(run_dir) / "config.json", dataclasses.asdict(built))


def train_and_evaluate(config: RunConfig) -> dict:
    """Train both stages of `config`, evaluate on the test split, write the report
    (eval.json, eval.md, pictures/). Returns {config.name: summary}."""
    run_dir, manifest = prepare(config)
    stage_one, stage_two, model_cfg = train_stages(config, run_dir, manifest, None)
    final = stage_two or stage_one
    final_cfg = model_cfg if stage_two else dataclasses.replace(model_cfg, use_flow=False)
    state = nnx.merge_state(final.params, final.frozen)
    result = ev.evaluate_model(
        config, final.graphdef, state, config.eval.num_scenes,
        keep_examples=config.eval.num_pictures, desc="test",
        inputs=scene_inputs(config, final_cfg),
    )  # fmt: skip
    results = {config.name: result.summary}
    if jax.process_index() == 0:
        table = ev.write_report(run_dir, results)
        ev.draw_examples(result.examples, run_dir / "pictures", config.name)
        print(table)
    return results


# --- Loading a trained planner ---------------------------------------------------------------


def load_planner(
    run_dir: str | pathlib.Path, step: int | None = None, stage: int | None = None
) -> tuple[nnx.GraphDef, nnx.State, RunConfig]:
    """The trained planner of a run folder: (graphdef, state, config), ready for
    `cfjax.models.chainflow.plan(graphdef, state, batch)`.

    run_dir: a folder `train_and_evaluate` wrote (config.json, stage1/, stage2/). The
    newest stage with a checkpoint is loaded: stage II (Chain + Flow + scorer) if there is
    one, else stage I (no Flow). step: that stage's checkpoint step; None: the best by
    validation PDMS, else the newest. stage: 1 or 2 loads that stage instead of the newest
    (stage I of a run that has a stage II: its Chain and scorer alone). config: the run's
    RunConfig, its `model` the
    ChainFlowConfig of the loaded parameters (built for the run's data set; `use_flow`
    False for a stage-I planner). The state is placed on the first local device. Needs no
    data set.
    """
    from cfjax.training.config import config_from_dict

    run_dir = pathlib.Path(run_dir)
    path = run_dir / "config.json"
    if not path.is_file():
        raise FileNotFoundError(
            f"{path} does not exist: load_planner needs a run folder written by "
            "cfjax-train / train_and_evaluate (config.json, stage1/, stage2/)"
        )
    try:
        config = config_from_dict(json.loads(path.read_text()))
    except (ValueError, TypeError) as err:
        raise ValueError(f"{path} does not hold a RunConfig of this cfjax ({err})") from err
    if stage not in (None, 1, 2):
        raise ValueError(f"load_planner: stage {stage!r}, wanted 1, 2 or None (the newest)")
    stages = [s for s in (2, 1) if _checkpoint_steps(run_dir / f"stage{s}" / "checkpoints")]
    if stage is not None and stage not in stages:
        raise FileNotFoundError(
            f"{run_dir / f'stage{stage}' / 'checkpoints'} holds no checkpoint (the run has "
            f"{[f'stage{s}' for s in stages] or 'none'})"
        )
    if stage is not None:
        stages = [stage]
    if not stages:
        raise FileNotFoundError(
            f"{run_dir} has no checkpoint in stage1/checkpoints or stage2/checkpoints; train "
            f"it first (cfjax-train {config.name} --workdir {run_dir})"
        )
    stage = stages[0]
    model = config.model if stage == 2 else dataclasses.replace(config.model, use_flow=False)
    abstract = nnx.eval_shape(lambda: cf.ChainFlow(model, rngs=nnx.Rngs(0)))
    graphdef, abstract_state = nnx.split(abstract)
    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    target = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device), abstract_state
    )
    checkpointer = ck.Checkpointer(run_dir / f"stage{stage}" / "checkpoints")
    try:
        if step is not None and step not in checkpointer.steps():
            raise FileNotFoundError(
                f"{checkpointer.directory} has no step {step}; it has {checkpointer.steps()}"
            )
        state = checkpointer.restore_params(step, target)
    finally:
        checkpointer.close()
    return graphdef, state, dataclasses.replace(config, model=model)


def _checkpoint_steps(folder: pathlib.Path) -> list[int]:
    if not folder.is_dir():
        return []
    return sorted(int(p.name) for p in folder.iterdir() if p.name.isdigit())
