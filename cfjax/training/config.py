"""Run configuration: frozen dataclasses shared by the launcher, the loop and evaluation.

One layer: `RunConfig` nests the model's own `cfjax.models.chainflow.ChainFlowConfig` as
`model` (flags `--model.chain.num-modes`, `--model.flow.num-blocks`, ...), beside the data,
training and evaluation sections. The model fields that depend on the data set (the BEV
raster's channels and size, the VLM width) are filled from its manifest by `for_dataset`.
The named configs (debug, quickstart, paper, the ablations) live in `cfjax.experiments.configs`.

Every field is checked when the dataclass is built, so a bad value fails before any data is
read or any step is trained; the error names the command-line flag (`--train.base-lr`, ...).
Each field's docstring is its `--help` text.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import os
from typing import Literal

from cfjax.models.chainflow import ChainFlowConfig

DEFAULT_DATA_PATH = "data/synth"
SCENE_INPUTS = ("bev", "cameras")
NUM_CAMERAS = 4  # the release's views: CAM_F0, CAM_B0, CAM_L0, CAM_R0


def _flag(section: str, name: str) -> str:
    return flag(f"{section}.{name}" if section else name)


def _is_int(x) -> bool:
    return isinstance(x, numbers.Integral) and not isinstance(x, bool)


def _check_ints(obj, section: str, minimum: dict[str, int], optional: tuple[str, ...] = ()):
    """Each named field an int >= its minimum (None allowed for the `optional` ones)."""
    for name, low in minimum.items():
        value = getattr(obj, name)
        if value is None and name in optional:
            continue
        if not _is_int(value) or value < low:
            raise ValueError(f"{_flag(section, name)}: got {value!r}, wanted an integer >= {low}")


def _check_choice(obj, section: str, name: str, choices) -> None:
    value = getattr(obj, name)
    if value not in choices:
        wanted = ", ".join(map(repr, choices))
        raise ValueError(f"{_flag(section, name)}: got {value!r}, wanted one of {wanted}")


def _check_bools(obj, section: str, names: tuple[str, ...]) -> None:
    for name in names:
        value = getattr(obj, name)
        if not isinstance(value, bool):
            raise ValueError(f"{_flag(section, name)}: got {value!r}, wanted True or False")


def _check_float(obj, section: str, name: str, low: float, high: float | None = None,
                 low_open: bool = False, high_open: bool = True) -> None:  # fmt: skip
    """A finite number in [low, high) (or (low, ...) with low_open)."""
    value = getattr(obj, name)
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
    ok = ok and math.isfinite(value) and (value > low if low_open else value >= low)
    if ok and high is not None:
        ok = value < high if high_open else value <= high
    if not ok:
        lo = f"> {low}" if low_open else f">= {low}"
        hi = "" if high is None else f" and {'<' if high_open else '<='} {high}"
        raise ValueError(f"{_flag(section, name)}: got {value!r}, wanted a finite number {lo}{hi}")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Where the scenes come from. Training reads a data set, it never rewrites one: a missing
    synthetic set is generated into an absent or empty folder, nothing else is touched."""

    path: str = DEFAULT_DATA_PATH
    """Data set folder (manifest.json, train/, test/ in the cfjax schema)."""
    synthetic: bool | None = None
    """Generate a synthetic set into an absent or empty folder: None only at data/synth."""
    train_scenes: int = 2000
    """Train scenes to generate (only used when the set is generated)."""
    test_scenes: int = 200
    """Test scenes to generate (only used when the set is generated)."""
    twin_pairs: int = 0
    """Twin pairs to generate into twin/ (2 scenes each, identical model inputs but for
    one semantic fact; only used when the set is generated)."""
    seed: int = 0
    """Seed of a generated set."""
    bev_size: int = 64
    """BEV raster pixels per side: of a generated set, and what the data set must have."""
    vlm_dim: int = 64
    """Width of the VLM hidden states: of a generated set, and what the data set must have."""
    num_threads: int = 0
    """Background threads that read and pad training scenes (0: none; each batch is read by
    the thread that asks for it, the training loop's prefetch thread)."""
    withhold_vlm: bool = False
    """Give the model no VLM states (every token masked and zeroed) in training and
    evaluation: the BEV-only ablation of a model that reads them."""
    skip_bad_scenes: bool = False
    """Leave out scenes that fail the schema checks (counted, reported); default: stop."""
    scene_input: Literal["bev", "cameras"] = "bev"
    """The encoder's input: "bev" (the BEV raster) or "cameras" (the 4 camera images of a
    packed NAVSIM set's cam/ group, resized to --data.image-size)."""
    image_size: tuple[int, int] = (672, 1148)
    """(H, W) pixels each camera image is resized to (bicubic, as the release's
    PIL resize((1148, 672))); the encoder's image size with --data.scene-input cameras."""
    mask_vlm_pad_rows: bool = False
    """Mark the VLM states' leading tokenizer-pad rows (vlm_pad_rows) invalid in vlm_mask;
    default: every stored row valid, as the release."""

    def __post_init__(self):
        if not isinstance(self.path, str) or not self.path:
            raise ValueError(f"--data.path: got {self.path!r}, wanted a folder")
        if self.synthetic is not None and not isinstance(self.synthetic, bool):
            raise ValueError(
                f"--data.synthetic: got {self.synthetic!r}, wanted True, False or None"
            )
        _check_ints(self, "data", {"train_scenes": 1, "test_scenes": 1, "seed": 0,
                                   "bev_size": 8, "vlm_dim": 1, "num_threads": 0,
                                   "twin_pairs": 0})  # fmt: skip
        _check_bools(self, "data", ("skip_bad_scenes", "withhold_vlm", "mask_vlm_pad_rows"))
        _check_choice(self, "data", "scene_input", SCENE_INPUTS)
        size = self.image_size
        if not (isinstance(size, (tuple, list)) and len(size) == 2
                and all(_is_int(v) and v >= 1 for v in size)):  # fmt: skip
            raise ValueError(f"--data.image-size: got {size!r}, wanted two integers H W >= 1")
        object.__setattr__(self, "image_size", (int(size[0]), int(size[1])))

    @property
    def on_bad_scene(self) -> str:
        """The loader's `on_bad_scene` for `skip_bad_scenes`: "skip" or "raise"."""
        return "skip" if self.skip_bad_scenes else "raise"

    @property
    def may_generate(self) -> bool:
        """Whether a missing set at `path` is generated (see `synthetic`)."""
        if self.synthetic is None:
            return os.path.abspath(self.path) == os.path.abspath(DEFAULT_DATA_PATH)
        return self.synthetic


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Two stages; peak lr = base_lr * sqrt(global_batch / 64), linear warm-up, cosine to 0."""

    stage1_steps: int = 500
    """Update steps of stage I (Chain + scorer)."""
    stage2_steps: int = 300
    """Update steps of stage II (Flow + scorer); 0 skips stage II."""
    batch_size: int = 16
    """Global batch (all processes together); divisible by the device count."""
    base_lr: float = 2e-4
    """Learning rate at a global batch of 64."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    warmup_fraction: float = 0.1
    """Fraction of a stage's steps with linear warm-up, in [0, 1)."""
    seed: int = 0
    """Seed of initialisation, dropout, noise and the data order."""
    log_every: int = 20
    """Log metrics every this many steps (and at the last)."""
    checkpoint_every: int = 200
    """Save a checkpoint every this many steps (and at the last)."""
    eval_every: int = 0
    """Validate every this many steps; 0: only at the end of each stage."""
    keep_checkpoints: int = 3
    """Newest checkpoints kept per stage (plus the best by validation PDMS)."""
    fsdp: int = 1
    """Size of the FSDP mesh axis (parameters split over it); divides the device count."""
    online_pdm_targets: bool = True
    """Score every proposal with the PDM score inside the train step for the scorer targets."""

    def __post_init__(self):
        _check_ints(self, "train", {"stage1_steps": 1, "stage2_steps": 0, "batch_size": 1,
                                    "seed": 0, "log_every": 1, "checkpoint_every": 1,
                                    "eval_every": 0, "keep_checkpoints": 1,
                                    "fsdp": 1})  # fmt: skip
        _check_float(self, "train", "base_lr", 0.0, low_open=True)
        _check_float(self, "train", "weight_decay", 0.0)
        _check_float(self, "train", "warmup_fraction", 0.0, 1.0)
        _check_bools(self, "train", ("online_pdm_targets",))


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Validation (end of each stage, and every --train.eval-every steps) and the final
    evaluation on the test split. Partial batches are dropped (static shapes). The Flow's
    DDIM steps when planning are the model's (`--model.ddim-steps`)."""

    num_scenes: int = 200
    """Test scenes of the final evaluation, in whole batches (validation: 4 at most)."""
    batch_size: int = 16
    """Scenes per evaluation batch; the test split must hold at least one batch."""
    num_pictures: int = 6
    """BEV pictures of chosen trajectories written to pictures/."""

    def __post_init__(self):
        _check_ints(self, "eval", {"num_scenes": 1, "batch_size": 1, "num_pictures": 0})


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """One run: data, model, both training stages and evaluation, and how to treat an
    existing run folder."""

    name: str = "quickstart"
    """Name of the run; its folder is runs/<name> unless a run folder is given."""
    description: str = ""
    """One line saying what the run is for."""
    workdir: str = ""
    """Run folder; empty: runs/<name>."""
    resume: bool = False
    """Continue the run folder's newest readable checkpoint (a finished stage is loaded,
    not trained again)."""
    overwrite: bool = False
    """Delete the run folder and start over."""
    allow_config_change: bool = False
    """Resume although a field that changes the run differs from the run folder's
    config.json (the changes are listed in a warning)."""
    data: DataConfig = DataConfig()
    model: ChainFlowConfig = ChainFlowConfig.small(bev_channels=8)
    """The model; its BEV channels and raster size and its VLM width come from the data set
    (`for_dataset`)."""
    train: TrainConfig = TrainConfig()
    eval: EvalConfig = EvalConfig()

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name or "/" in self.name:
            raise ValueError(f"--name: got {self.name!r}, wanted a non-empty name without '/'")
        _check_bools(self, "", ("resume", "overwrite", "allow_config_change"))
        if self.resume and self.overwrite:
            raise ValueError("--resume and --overwrite exclude each other; pass one of them")
        for section, cls in (("data", DataConfig), ("model", ChainFlowConfig),
                             ("train", TrainConfig), ("eval", EvalConfig)):  # fmt: skip
            if not isinstance(getattr(self, section), cls):
                raise ValueError(f"RunConfig.{section}: wanted a {cls.__name__}")
        # What the model's own configs leave unchecked.
        _check_ints(self.model.encoder, "model.encoder", {"lora_rank": 0})

    @property
    def run_dir(self) -> str:
        return self.workdir or f"runs/{self.name}"


class DataSetError(ValueError):
    """The data set does not exist, is incomplete, or does not fit the run's config."""


# Model fields set from the data set's manifest (`for_dataset`); the data set's identity is
# compared on resume instead of them.
DATA_FIELDS = frozenset({
    "model.encoder.image_size", "model.encoder.in_channels", "model.encoder.num_views",
    "model.flow.vlm_dim", "model.scorer.vlm_dim",
})  # fmt: skip


def for_dataset(
    model: ChainFlowConfig, manifest: dict, data: DataConfig | None = None
) -> ChainFlowConfig:
    """`model` for the data set of `manifest`: the BEV raster's channels (len(bev_channels))
    and size (world.bev.size, square) as the encoder's input (with `data.scene_input`
    "cameras": 4 views of data.image_size, 3 channels), the VLM width (world.vlm_dim) as the
    scorer's and, with flow_context "vlm", the Flow's context width (with "bev" the Flow
    reads the scene tokens, of width d_model)."""
    world = manifest["world"]
    channels = len(manifest["bev_channels"])
    size = int(world["bev"]["size"])
    vlm_dim = int(world["vlm_dim"])
    patch = model.encoder.patch_size
    cameras = data is not None and data.scene_input == "cameras"
    if cameras:
        h, w = data.image_size
        if h % patch or w % patch:
            raise DataSetError(
                f"--data.image-size {h} {w} is not a multiple of the encoder's patch size "
                f"{patch}; pass --model.encoder.patch-size 14 (the release's ViT-S/14 with "
                f"--data.image-size 672 1148) or an image size that {patch} divides"
            )
    elif size % patch:
        raise DataSetError(
            f"the data set's BEV size {size} is not a multiple of the encoder's patch size "
            f"{patch}; use a data set whose --data.bev-size is a multiple of {patch}, or set "
            "--model.encoder.patch-size to a divisor of it"
        )
    d = model.encoder.d_model
    if cameras:
        encoder = dataclasses.replace(model.encoder, image_size=tuple(data.image_size),
                                      in_channels=3, num_views=NUM_CAMERAS)  # fmt: skip
    else:
        encoder = dataclasses.replace(model.encoder, image_size=(size, size),
                                      in_channels=channels)  # fmt: skip
    flow = dataclasses.replace(model.flow, vlm_dim=d if model.flow_context == "bev" else vlm_dim)
    scorer = dataclasses.replace(model.scorer, vlm_dim=vlm_dim)
    return dataclasses.replace(model, encoder=encoder, flow=flow, scorer=scorer)


# Fields that may change when a run resumes: they do not change what a stage computes
# (bookkeeping, evaluation, data-set generation parameters, the mesh layout, recomputation
# in the backward pass). Every other field of a finished or interrupted stage must match,
# unless explicitly allowed.
RESUMABLE_CHANGES = frozenset({
    "name", "description", "workdir", "resume", "overwrite", "allow_config_change",
    "data.synthetic", "data.train_scenes", "data.test_scenes", "data.twin_pairs", "data.seed",
    "data.num_threads",
    "model.flow.remat", "model.ddim_steps",
    "train.log_every", "train.checkpoint_every", "train.eval_every", "train.keep_checkpoints",
    "train.fsdp",
    "eval.num_scenes", "eval.batch_size", "eval.num_pictures",
})  # fmt: skip
# Fields stage I does not read (the Flow is built only in stage II): these and every field
# under the STAGE_TWO_ONLY_SECTIONS.
STAGE_TWO_ONLY = frozenset({"train.stage2_steps", "model.use_flow", "model.flow_context"})
STAGE_TWO_ONLY_SECTIONS = ("model.flow.",)


def flat_fields(config: RunConfig | dict) -> dict[str, object]:
    """{"train.base_lr": 0.0002, "model.chain.num_modes": 16, ...} of a RunConfig (or of its
    `dataclasses.asdict`), nested sections joined with dots."""
    tree = dataclasses.asdict(config) if dataclasses.is_dataclass(config) else config
    out: dict[str, object] = {}

    def walk(node: dict, prefix: str) -> None:
        for key, value in node.items():
            if isinstance(value, dict):
                walk(value, f"{prefix}{key}.")
            else:
                out[f"{prefix}{key}"] = value

    walk(tree, "")
    return out


def determining_fields(config: RunConfig, stage: int | None = None) -> dict[str, object]:
    """The fields that fix what a stage (1 or 2; None: the whole run) computes, apart from
    the data set (whose identity, including what `for_dataset` reads, is compared on its
    own)."""
    skip = RESUMABLE_CHANGES | DATA_FIELDS
    fields = {k: v for k, v in flat_fields(config).items() if k not in skip}
    if stage == 1:
        fields = {
            k: v for k, v in fields.items()
            if k not in STAGE_TWO_ONLY and not k.startswith(STAGE_TWO_ONLY_SECTIONS)
        }  # fmt: skip
    if stage == 2:
        fields.pop("train.stage1_steps", None)
    return fields


def flag(key: str) -> str:
    """The command-line flag of a dotted field: "model.chain.num_modes" ->
    "--model.chain.num-modes"."""
    return "--" + key.replace("_", "-")


def config_changes(stored: dict, config: RunConfig, stage: int | None = None) -> list[str]:
    """Determining fields of `config` that differ from `stored` (an `asdict` or flat dict),
    as "--train.seed: 0 -> 1" lines, in field order. A field the stored config lacks (older
    versions) is not compared."""
    old = flat_fields(stored) if any(isinstance(v, dict) for v in stored.values()) else stored
    changes = []
    for key, value in determining_fields(config, stage).items():
        if key in old and _as_json(old[key]) != _as_json(value):
            changes.append(f"{flag(key)}: {old[key]!r} -> {value!r}")
    return changes


def _as_json(value):
    # config.json holds JSON: tuples come back as lists, ints stay ints
    return list(value) if isinstance(value, tuple) else value


def config_from_dict(tree: dict, cls=RunConfig):
    """A config dataclass from its `dataclasses.asdict` (config.json): nested sections
    rebuilt as their dataclasses, lists back to tuples where the field is a tuple; fields the
    stored config lacks (written by an older version) keep their defaults, fields it has that
    `cls` no longer has are dropped."""
    import typing

    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in tree:
            continue
        value, hint = tree[f.name], hints[f.name]
        if dataclasses.is_dataclass(hint) and isinstance(value, dict):
            value = config_from_dict(value, hint)
        elif isinstance(value, list) and typing.get_origin(hint) is tuple:
            value = tuple(value)
        kwargs[f.name] = value
    return cls(**kwargs)
