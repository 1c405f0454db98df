"""Run configuration: frozen dataclasses shared by the launcher, the loop and evaluation.

The named configs (quickstart, paper, the ablations) live in `experiments/configs.py`. Every
field is checked when the dataclass is built, so a bad value fails before any data is read
or any step is trained; the error names the command-line flag (`--train.base-lr`, ...).
Each field's docstring is its `--help` text.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import os
from typing import Literal

# as cfjax.models.layers.COMPUTE_DTYPES and cfjax.diffusion.MAX_SAMPLING_STEPS (kept here so
# that configs import without JAX)
COMPUTE_DTYPES = ("float32", "bfloat16")
MAX_DDIM_STEPS = 16
DEFAULT_DATA_PATH = "data/synth"


def _flag(section: str, name: str) -> str:
    return f"--{section}.{name.replace('_', '-')}" if section else f"--{name.replace('_', '-')}"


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
    seed: int = 0
    """Seed of a generated set."""
    bev_size: int = 64
    """BEV raster pixels per side: of a generated set, and what the data set must have."""
    vlm_dim: int = 64
    """Width of the VLM hidden states: of a generated set, and what the data set must have."""
    num_threads: int = 0
    """Background threads that read and pad training scenes (0: in the training thread)."""
    skip_bad_scenes: bool = False
    """Leave out scenes that fail the schema checks (counted, reported); default: stop."""

    def __post_init__(self):
        if not isinstance(self.path, str) or not self.path:
            raise ValueError(f"--data.path: got {self.path!r}, wanted a folder")
        if self.synthetic is not None and not isinstance(self.synthetic, bool):
            raise ValueError(
                f"--data.synthetic: got {self.synthetic!r}, wanted True, False or None"
            )
        _check_ints(self, "data", {"train_scenes": 1, "test_scenes": 1, "seed": 0,
                                   "bev_size": 8, "vlm_dim": 1, "num_threads": 0})  # fmt: skip
        _check_bools(self, "data", ("skip_bad_scenes",))

    @property
    def may_generate(self) -> bool:
        """Whether a missing set at `path` is generated (see `synthetic`)."""
        if self.synthetic is None:
            return os.path.abspath(self.path) == os.path.abspath(DEFAULT_DATA_PATH)
        return self.synthetic


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """The ChainFlow-VLA model (cfjax.models.chainflow.ChainFlowConfig is built from it and
    the data set's BEV channels, raster size and VLM width)."""

    preset: Literal["tiny", "small", "paper"] = "small"
    """Model sizes: small (CPU), paper (the release's), tiny (tests and smoke runs)."""
    d_model: int | None = None
    """Must equal the preset's width (set by the preset; None: the preset's)."""
    num_modes: int | None = None
    """K, the Chain's proposals per scene (None: the preset's)."""
    dit_blocks: int | None = None
    """DiT blocks of the Flow (None: the preset's)."""
    num_refiner_layers: int | None = None
    """Refiner layers of the Chain (None: the preset's)."""
    use_flow: bool = True
    """Train stage II (the Flow); False: Chain + scorer only."""
    flow_context: Literal["vlm", "bev"] = "vlm"
    """What the Flow cross-attends to: VLM states (paper) or BEV scene tokens (Table 3)."""
    flow_space: Literal["residual", "trajectory"] = "residual"
    """What the Flow denoises: the residual to the proposal (the paper) or the trajectory."""
    use_proposal_tokens: bool = False
    """Feed the Chain's proposals to the DiT as extra context tokens."""
    flow_prediction: Literal["epsilon", "sample"] = "epsilon"
    """What the DiT predicts: the noise (the release) or the clean residual (sample)."""
    # Sample: with a few hundred stage-II steps DDIM amplifies the eps model's shrunken
    # predictions, while a sample model starts as "proposal unchanged".
    lora_rank: int = 8
    """Rank of the encoder's LoRA adapters on q and v (0: none)."""
    remat_dit: bool = False
    """Recompute DiT activations in the backward pass (less memory, more time)."""
    compute_dtype: Literal["float32", "bfloat16"] = "float32"
    """Activations and matmuls in bfloat16 (parameters, optimiser, losses stay float32)."""
    # Meant for GPUs; on a CPU measure first (benchmarks/train.py --bf16).

    def __post_init__(self):
        _check_choice(self, "model", "preset", ("tiny", "small", "paper"))
        _check_ints(
            self, "model",
            {"d_model": 1, "num_modes": 1, "dit_blocks": 1, "num_refiner_layers": 0,
             "lora_rank": 0},
            optional=("d_model", "num_modes", "dit_blocks", "num_refiner_layers"),
        )  # fmt: skip
        _check_bools(self, "model", ("use_flow", "use_proposal_tokens", "remat_dit"))
        _check_choice(self, "model", "flow_context", ("vlm", "bev"))
        _check_choice(self, "model", "flow_space", ("residual", "trajectory"))
        _check_choice(self, "model", "flow_prediction", ("epsilon", "sample"))
        _check_choice(self, "model", "compute_dtype", COMPUTE_DTYPES)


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
    evaluation on the test split. Partial batches are dropped (static shapes)."""

    num_scenes: int = 200
    """Test scenes of the final evaluation, in whole batches (validation: 4 at most)."""
    ddim_steps: int = 4
    """DDIM steps of the Flow when planning (1 .. 16)."""
    batch_size: int = 16
    """Scenes per evaluation batch; the test split must hold at least one batch."""
    num_pictures: int = 6
    """BEV pictures of chosen trajectories written to pictures/."""

    def __post_init__(self):
        _check_ints(self, "eval", {"num_scenes": 1, "ddim_steps": 1, "batch_size": 1,
                                   "num_pictures": 0})  # fmt: skip
        if self.ddim_steps > MAX_DDIM_STEPS:
            raise ValueError(
                f"--eval.ddim-steps: got {self.ddim_steps}, wanted 1 .. {MAX_DDIM_STEPS}"
            )


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """One run: data, model, both training stages and evaluation."""

    name: str = "quickstart"
    """Name of the run; its folder is runs/<name> unless a run folder is given."""
    description: str = ""
    """One line saying what the run is for."""
    workdir: str = ""
    """Run folder; empty: runs/<name>."""
    data: DataConfig = DataConfig()
    model: ModelConfig = ModelConfig()
    train: TrainConfig = TrainConfig()
    eval: EvalConfig = EvalConfig()

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name or "/" in self.name:
            raise ValueError(f"--name: got {self.name!r}, wanted a non-empty name without '/'")
        for section, cls in (("data", DataConfig), ("model", ModelConfig),
                             ("train", TrainConfig), ("eval", EvalConfig)):  # fmt: skip
            if not isinstance(getattr(self, section), cls):
                raise ValueError(f"RunConfig.{section}: wanted a {cls.__name__}")

    @property
    def run_dir(self) -> str:
        return self.workdir or f"runs/{self.name}"


# Fields that may change when a run resumes: they do not change what a stage computes
# (bookkeeping, evaluation, data-set generation parameters, the mesh layout). Every other
# field of a finished or interrupted stage must match, unless explicitly allowed.
RESUMABLE_CHANGES = frozenset({
    "name", "description", "workdir",
    "data.synthetic", "data.train_scenes", "data.test_scenes", "data.seed", "data.num_threads",
    "model.remat_dit",
    "train.log_every", "train.checkpoint_every", "train.eval_every", "train.keep_checkpoints",
    "train.fsdp",
    "eval.num_scenes", "eval.ddim_steps", "eval.batch_size", "eval.num_pictures",
})  # fmt: skip
# Fields stage I does not read (the Flow is built only in stage II).
STAGE_TWO_ONLY = frozenset({
    "train.stage2_steps", "model.use_flow", "model.dit_blocks", "model.flow_context",
    "model.flow_space", "model.use_proposal_tokens", "model.flow_prediction",
})  # fmt: skip


def flat_fields(config: RunConfig | dict) -> dict[str, object]:
    """{"train.base_lr": 0.0002, ...} of a RunConfig (or of its `dataclasses.asdict`)."""
    tree = dataclasses.asdict(config) if dataclasses.is_dataclass(config) else config
    out: dict[str, object] = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update({f"{key}.{k}": v for k, v in value.items()})
        else:
            out[key] = value
    return out


def determining_fields(config: RunConfig, stage: int | None = None) -> dict[str, object]:
    """The fields that fix what a stage (1 or 2; None: the whole run) computes."""
    fields = {k: v for k, v in flat_fields(config).items() if k not in RESUMABLE_CHANGES}
    if stage == 1:
        fields = {k: v for k, v in fields.items() if k not in STAGE_TWO_ONLY}
    if stage == 2:
        fields.pop("train.stage1_steps", None)
    return fields


def config_changes(stored: dict, config: RunConfig, stage: int | None = None) -> list[str]:
    """Determining fields of `config` that differ from `stored` (an `asdict` or flat dict),
    as "--train.seed: 0 -> 1" lines, in field order. A field the stored config lacks (older
    versions) is not compared."""
    old = flat_fields(stored) if any(isinstance(v, dict) for v in stored.values()) else stored
    changes = []
    for key, value in determining_fields(config, stage).items():
        if key in old and _as_json(old[key]) != _as_json(value):
            section, _, name = key.rpartition(".")
            changes.append(f"{_flag(section, name)}: {old[key]!r} -> {value!r}")
    return changes


def _as_json(value):
    # config.json holds JSON: tuples come back as lists, ints stay ints
    return list(value) if isinstance(value, tuple) else value
