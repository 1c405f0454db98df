"""One training stage, end to end: set up, resume, step, log, checkpoint, validate.

The loop is model-agnostic: a `StageSpec` says how to build the model, which parameters
train, the loss, where batches come from and how to validate. cfjax.training.chainflow
builds the two ChainFlow-VLA stages from it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import time
from collections.abc import Callable
from typing import Any, Protocol

import jax
from flax import nnx
from tqdm.auto import tqdm

from cfjax.training import checkpoints as ck
from cfjax.training import optim
from cfjax.training import sharding as shd
from cfjax.training import state as st


class DataIterator(Protocol):
    """A checkpointable iterator of host batches (grain's DatasetIterator is one)."""

    def __next__(self) -> Any: ...

    def get_state(self) -> dict: ...

    def set_state(self, state: dict) -> None: ...


@dataclasses.dataclass
class StageSpec:
    """What one stage trains.

    make_model: rngs -> nnx.Module; trainable: an nnx filter for the trained parameters;
    loss_fn(model, batch, key) -> (loss, terms); make_data() -> DataIterator over training
    batches (per-process share of the global batch); validate(graphdef, params, frozen) ->
    metrics dict (must contain "val_pdms" for best-checkpoint tracking); init_params rewrites
    the fresh state (e.g. stage II from stage I).

    Checkpoints are saved every `checkpoint_every` steps, at every multiple of
    `validate_every` (> 0; 0 validates only at the end) and at `total_steps`; validation runs
    right after the save, so a failing validation never costs the checkpoint. `config` is
    stored with every checkpoint and must match on resume unless `allow_config_change`.
    """

    name: str
    make_model: Callable[[nnx.Rngs], nnx.Module]
    trainable: Any
    loss_fn: st.LossFn
    make_data: Callable[[], DataIterator]
    total_steps: int
    global_batch: int
    validate: Callable[[nnx.GraphDef, nnx.State, nnx.State], dict[str, float]] | None = None
    init_params: Callable[[nnx.State, nnx.State], tuple[nnx.State, nnx.State]] | None = None
    base_lr: float = 2e-4
    weight_decay: float = 1e-4
    warmup_fraction: float = 0.1
    seed: int = 0
    log_every: int = 20
    checkpoint_every: int = 200
    keep_checkpoints: int = 3
    fsdp: int = 1
    config: dict = dataclasses.field(default_factory=dict)
    progress: bool = True
    validate_every: int = 0
    allow_config_change: bool = False

    def check(self) -> None:
        """Raise ValueError naming the first field out of range (before anything is built)."""
        optim.check_hyperparameters(
            self.total_steps, self.global_batch, self.base_lr, self.weight_decay,
            self.warmup_fraction,
        )  # fmt: skip
        for name, low in (("log_every", 1), ("checkpoint_every", 1), ("keep_checkpoints", 1),
                          ("fsdp", 1), ("validate_every", 0)):  # fmt: skip
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise ValueError(
                    f"StageSpec {self.name!r}: {name} must be an integer >= {low}, got {value!r}"
                )

    def validates_at(self, step: int) -> bool:
        """Whether validation runs after the checkpoint of `step`."""
        if self.validate is None:
            return False
        return step == self.total_steps or (
            self.validate_every > 0 and step % self.validate_every == 0
        )

    def saves_at(self, step: int) -> bool:
        return (
            step % self.checkpoint_every == 0 or step == self.total_steps or self.validates_at(step)
        )


@dataclasses.dataclass
class StageResult:
    graphdef: nnx.GraphDef
    params: nnx.State
    frozen: nnx.State
    step: int
    metrics: dict[str, float]
    samples_per_second: float


class MetricWriter:
    """Metrics to `metrics.jsonl` and TensorBoard event files in the run folder.

    `enabled=False` writes nothing: in a multi-process run only process 0 writes, otherwise
    every process appends the same rows to the shared metrics.jsonl (and adds its own event
    file).
    """

    def __init__(self, folder: pathlib.Path, enabled: bool = True):
        self.enabled = enabled
        if not enabled:
            return
        from tensorboardX import SummaryWriter

        folder.mkdir(parents=True, exist_ok=True)
        self.jsonl = (folder / "metrics.jsonl").open("a")
        self.tb = SummaryWriter(str(folder / "tensorboard"))

    def write(self, step: int, metrics: dict[str, float]) -> None:
        if not self.enabled:
            return
        self.jsonl.write(json.dumps({"step": step, **metrics}) + "\n")
        self.jsonl.flush()
        for k, v in metrics.items():
            self.tb.add_scalar(k, v, step)
        self.tb.flush()

    def close(self) -> None:
        if self.enabled:
            self.jsonl.close()
            self.tb.close()


def run_stage(spec: StageSpec, workdir: pathlib.Path, mesh=None) -> StageResult:
    """Train one stage in `workdir`, resuming from its newest readable checkpoint.

    The caller applies the --resume / --overwrite rules (`ck.prepare_run_folder`) first.
    Every save checks that parameters and optimiser state are finite first
    (`st.NonFiniteStateError` otherwise, nothing written). A checkpoint of another layout or
    config raises `ck.CheckpointMismatchError`; an unreadable one is moved aside (see
    `ck.Checkpointer.restore_latest`). A finished stage (checkpoint at `total_steps`)
    returns at once with its parameters and recorded validation metrics; if its validation
    had failed, only the validation runs again.
    """
    spec.check()
    # --- Set up mesh, optimiser and state ---------------------------------------------
    mesh = mesh or shd.make_mesh(spec.fsdp)
    tx, schedule = optim.make_optimizer(
        spec.total_steps,
        spec.global_batch,
        spec.base_lr,
        spec.weight_decay,
        spec.warmup_fraction,
    )
    graphdef, state, shardings = st.init_train_state(
        spec.make_model, spec.trainable, tx, mesh, spec.seed, init_params=spec.init_params
    )
    train_step = st.make_train_step(graphdef, tx, spec.loss_fn, mesh, shardings)
    data = spec.make_data()
    rng = jax.random.key(spec.seed + 1)

    # --- Load checkpoint --------------------------------------------------------------
    lead = jax.process_index() == 0  # the one process that logs
    ckpt = ck.Checkpointer(workdir / "checkpoints", keep=spec.keep_checkpoints, cleanup_tmp=lead)
    writer = None
    bar = None
    try:
        restored = ckpt.restore_latest(state, spec.config, spec.allow_config_change)
        start = 0
        if restored is not None:
            state = jax.device_put(restored.train_state, shardings)
            if restored.data_state:
                data.set_state(restored.data_state)
            start = restored.step
        writer = MetricWriter(workdir, enabled=lead)

        def save(step: int) -> None:
            params = nnx.merge_state(state.params, state.frozen)
            ckpt.save(step, state, params, data.get_state(), spec.config)

        def validate(step: int) -> dict[str, float]:
            metrics = {
                k: float(v) for k, v in spec.validate(graphdef, state.params, state.frozen).items()
            }
            ckpt.record_metrics(step, metrics)
            prefix = "final/" if step == spec.total_steps else ""
            writer.write(step, {f"{prefix}{k}": v for k, v in metrics.items()})
            return metrics

        final_metrics: dict[str, float] = {}
        if restored is not None and spec.validates_at(start):
            if restored.metrics is None:  # saved, but its validation failed or was cut short
                restored.metrics = validate(start)
            if start == spec.total_steps:
                final_metrics = restored.metrics

        # --- Update steps ------------------------------------------------------------------
        bar = tqdm(
            total=spec.total_steps,
            initial=start,
            desc=spec.name,
            disable=not (spec.progress and lead),
            dynamic_ncols=True,
        )
        t_last, n_last, rate = time.perf_counter(), start, 0.0
        step = start
        for step in range(start + 1, spec.total_steps + 1):
            batch = shd.shard_batch(next(data), mesh)
            state, metrics = train_step(state, batch, rng)
            # Only the scalar total crosses to the host every step; all terms on log steps
            # or when the total is bad, so the error names the offending term.
            loss_ok = math.isfinite(float(metrics["loss"]))
            if not loss_ok or step % spec.log_every == 0 or step == spec.total_steps:
                host = {k: float(v) for k, v in jax.device_get(metrics).items()}
                if not loss_ok:
                    st.check_finite(host, step, ckpt.describe_newest())
                now = time.perf_counter()
                rate = (step - n_last) * spec.global_batch / max(now - t_last, 1e-9)
                t_last, n_last = now, step
                host.update(lr=float(schedule(step - 1)), samples_per_second=rate)
                writer.write(step, host)
                bar.set_postfix(
                    loss=f"{host['loss']:.3f}", lr=f"{host['lr']:.1e}", sps=f"{rate:.1f}"
                )
            bar.update(1)
            # --- Save, then validate: a validation error never costs the checkpoint --------
            if spec.saves_at(step):
                save(step)
            if spec.validates_at(step):
                metrics = validate(step)
                if step == spec.total_steps:
                    final_metrics = metrics
    finally:
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.close()
        ckpt.close()
    return StageResult(graphdef, state.params, state.frozen, step, final_metrics, rate)
