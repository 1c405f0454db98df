"""One training stage, end to end: set up, resume, step, log, checkpoint, validate.

The loop is model-agnostic: a `StageSpec` says how to build the model, which parameters
train, the loss, where batches come from and how to validate. cfjax.training.pipeline
builds the two ChainFlow-VLA stages from it.

No step waits for the host: batches are loaded and put on the devices by a background
thread (`DevicePrefetch`), the finiteness of the loss terms is tracked on the device and
read on log and save steps only, and checkpoints are written asynchronously.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import pathlib
import queue
import threading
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
from cfjax.training.config import TrainConfig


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
    batches (per-process share of the global batch `train.batch_size`); validate(graphdef,
    params, frozen) -> metrics dict (must contain "val_pdms" for best-checkpoint tracking);
    init_params rewrites the fresh state (e.g. stage II from stage I).

    `train` holds the optimiser settings (peak lr from `base_lr` and the global batch, weight
    decay, warm-up), logging, checkpointing, retention and the FSDP mesh axis; `total_steps`
    is this stage's number of updates, and the stage's initialisation and noise seed is
    `train.seed + 10 * stage`. Checkpoints are saved every `train.checkpoint_every` steps, at
    every multiple of `train.eval_every` (> 0; 0 validates only at the end) and at
    `total_steps`; validation runs once the save is on disk, so a failing validation never
    costs the checkpoint. `config` is stored with every checkpoint and must match on resume
    unless `allow_config_change`. `prefetch`: batches a background thread loads and puts on
    the devices ahead of the step (0: loaded in the step's thread, between steps).
    """

    name: str
    make_model: Callable[[nnx.Rngs], nnx.Module]
    trainable: Any
    loss_fn: st.LossFn
    make_data: Callable[[], DataIterator]
    total_steps: int
    train: TrainConfig
    stage: int = 1
    validate: Callable[[nnx.GraphDef, nnx.State, nnx.State], dict[str, float]] | None = None
    init_params: Callable[[nnx.State, nnx.State], tuple[nnx.State, nnx.State]] | None = None
    config: dict = dataclasses.field(default_factory=dict)
    progress: bool = True
    allow_config_change: bool = False
    prefetch: int = 2

    @property
    def seed(self) -> int:
        return self.train.seed + 10 * self.stage

    def check(self) -> None:
        """Raise ValueError naming the first field out of range (before anything is built)."""
        if not isinstance(self.train, TrainConfig):
            raise ValueError(f"StageSpec {self.name!r}: train must be a TrainConfig")
        t = self.train
        optim.check_hyperparameters(
            self.total_steps, t.batch_size, t.base_lr, t.weight_decay, t.warmup_fraction
        )
        for name, low in (("stage", 0), ("prefetch", 0)):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise ValueError(
                    f"StageSpec {self.name!r}: {name} must be an integer >= {low}, got {value!r}"
                )

    def validates_at(self, step: int) -> bool:
        """Whether validation runs after the checkpoint of `step`."""
        if self.validate is None:
            return False
        every = self.train.eval_every
        return step == self.total_steps or (every > 0 and step % every == 0)

    def saves_at(self, step: int) -> bool:
        return (
            step % self.train.checkpoint_every == 0
            or step == self.total_steps
            or self.validates_at(step)
        )


class DevicePrefetch:
    """(device batch, data state after it), `size` batches ahead of the step.

    A background thread reads host batches from `data`, puts them onto the mesh
    (`shd.shard_batch`: device_put with the batch sharding) and queues them with the
    iterator's state after each, so host loading and the host-to-device copy overlap the
    running step, and a checkpoint stores the state of the last batch trained on, not of the
    last one loaded. Reads exactly `count` batches. An error in the thread is raised by the
    `next` that would have returned its batch. `size` 0 loads in the caller's thread.
    """

    def __init__(self, data: DataIterator, mesh, size: int, count: int):
        self._data, self._mesh, self._left = data, mesh, count
        self._thread = None
        if size > 0 and count > 0:
            self._queue: queue.Queue = queue.Queue(size)
            self._stop = threading.Event()
            self._thread = threading.Thread(target=self._fill, name="cfjax-prefetch", daemon=True)
            self._thread.start()

    def _load(self) -> tuple[Any, dict]:
        batch = shd.shard_batch(next(self._data), self._mesh)
        return batch, copy.deepcopy(self._data.get_state())

    def _fill(self) -> None:
        try:
            for _ in range(self._left):
                item = (self._load(), None)
                while not self._put(item):
                    if self._stop.is_set():
                        return
        except BaseException as err:  # noqa: BLE001 - handed to the consumer
            while not self._put((None, err)) and not self._stop.is_set():
                pass

    def _put(self, item) -> bool:
        try:
            self._queue.put(item, timeout=0.1)
            return True
        except queue.Full:
            return False

    def __next__(self) -> tuple[Any, dict]:
        if self._thread is None:
            if self._left <= 0:
                raise StopIteration
            self._left -= 1
            return self._load()
        item, err = self._queue.get()
        if err is not None:
            raise err
        return item

    def close(self) -> None:
        if self._thread is not None:
            self._stop.set()
            self._thread.join()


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


def _set_up(spec: StageSpec, mesh, abstract: bool = False):
    """(mesh, lr schedule, graphdef, train state, its shardings, jitted train step)."""
    t = spec.train
    mesh = mesh or shd.make_mesh(t.fsdp)
    tx, schedule = optim.make_optimizer(
        spec.total_steps, t.batch_size, t.base_lr, t.weight_decay, t.warmup_fraction
    )
    graphdef, state, shardings = st.init_train_state(
        spec.make_model, spec.trainable, tx, mesh, spec.seed,
        init_params=None if abstract else spec.init_params, abstract=abstract,
    )  # fmt: skip
    train_step = st.make_train_step(graphdef, tx, spec.loss_fn, mesh, shardings)
    return mesh, schedule, graphdef, state, shardings, train_step


def lower_stage(spec: StageSpec, mesh=None) -> jax.stages.Lowered:
    """The stage's train step lowered from shapes alone: no state is built, no step runs.
    The shapes of one batch are read from `spec.make_data()`; `spec.init_params` is not
    called (it only rewrites values). Its program is the one `run_stage` compiles, so its
    `.compile()` ahead, with JAX's persistent compilation cache on, is what `run_stage`
    then loads instead of compiling."""
    spec.check()
    mesh, _, _, state, _, train_step = _set_up(spec, mesh, abstract=True)
    count = jax.process_count()  # the step sees the global batch; the loader gives a share
    sharding = shd.batch_sharding(mesh)

    # As `shd.shard_batch` puts it: without the sharding, the program differs in a few
    # function names, which is enough to miss the compilation cache.
    def like_on_device(x):
        dtype = jax.dtypes.canonicalize_dtype(x.dtype)  # e.g. an int64 id becomes int32
        return jax.ShapeDtypeStruct((x.shape[0] * count, *x.shape[1:]), dtype, sharding=sharding)

    batch = jax.tree.map(like_on_device, next(spec.make_data()))
    rng = jax.eval_shape(lambda: jax.random.key(spec.seed + 1))
    return train_step.lower(state, batch, rng)


class StageStopped(KeyboardInterrupt):
    """A stage told to stop (`run_stage(stop=...)`) between two steps: what was saved stays
    and the next run resumes from it, as after Ctrl-C."""


def run_stage(
    spec: StageSpec, workdir: pathlib.Path, mesh=None, stop: threading.Event | None = None
) -> StageResult:
    """Train one stage in `workdir`, resuming from its newest readable checkpoint.

    The caller applies the --resume / --overwrite rules (`ck.prepare_run_folder`) first.
    A non-finite loss term raises `st.NonFiniteLossError` at the next log or save step,
    naming the first bad step and term (nothing after it is saved). Every save checks that
    parameters and optimiser state are finite first (`st.NonFiniteStateError` otherwise,
    nothing written). A checkpoint of another layout or config raises
    `ck.CheckpointMismatchError`; an unreadable one is moved aside (see
    `ck.Checkpointer.restore_latest`). A finished stage (checkpoint at `total_steps`)
    returns at once with its parameters and recorded validation metrics; if its validation
    had failed, only the validation runs again. `stop` (set by another thread, e.g. on
    Ctrl-C while stages train side by side) raises `StageStopped` before the next step.
    """
    spec.check()
    t = spec.train
    mesh, schedule, graphdef, state, shardings, train_step = _set_up(spec, mesh)
    data = spec.make_data()
    rng = jax.random.key(spec.seed + 1)

    # --- Load checkpoint --------------------------------------------------------------
    lead = jax.process_index() == 0  # the one process that logs
    ckpt = ck.Checkpointer(workdir / ck.CHECKPOINT_FOLDER, keep=t.keep_checkpoints,
                           cleanup_tmp=lead)  # fmt: skip
    writer = bar = batches = None
    try:
        restored = ckpt.restore_latest(state, spec.config, spec.allow_config_change)
        start = 0
        if restored is not None:
            state = jax.device_put(restored.train_state, shardings)
            if restored.data_state:
                data.set_state(restored.data_state)
            start = restored.step
        writer = MetricWriter(workdir, enabled=lead)

        def validate(step: int) -> dict[str, float]:
            ckpt.wait_until_finished()  # the step is on disk before validation can fail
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
        batches = DevicePrefetch(data, mesh, spec.prefetch, spec.total_steps - start)
        t_last, n_last, rate = time.perf_counter(), start, 0.0
        step, watch = start, None
        for step in range(start + 1, spec.total_steps + 1):
            if stop is not None and stop.is_set():
                raise StageStopped(f"{spec.name} stopped before step {step} of {workdir}")
            batch, data_state = next(batches)
            state, metrics = train_step(state, batch, rng)
            # The finiteness of every term is kept on the device (no host sync per step) and
            # read on log and save steps; the error names the first bad step and term.
            watch = st.watch_finite(watch or st.start_finite_watch(metrics), metrics, state.step)
            logs = step % t.log_every == 0 or step == spec.total_steps
            if logs or spec.saves_at(step):
                st.check_watch(watch, ckpt.describe_newest)
            if logs:
                host = {k: float(v) for k, v in jax.device_get(metrics).items()}
                now = time.perf_counter()
                rate = (step - n_last) * t.batch_size / max(now - t_last, 1e-9)
                t_last, n_last = now, step
                host.update(lr=float(schedule(step - 1)), samples_per_second=rate)
                writer.write(step, host)
                bar.set_postfix(
                    loss=f"{host['loss']:.3f}", lr=f"{host['lr']:.1e}", sps=f"{rate:.1f}"
                )
            bar.update(1)
            # --- Save, then validate: a validation error never costs the checkpoint --------
            if spec.saves_at(step):
                ckpt.save(step, state, data_state, spec.config)
            if spec.validates_at(step):
                metrics = validate(step)
                if step == spec.total_steps:
                    final_metrics = metrics
    finally:
        if batches is not None:
            batches.close()
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.close()
        ckpt.close()  # waits for the save in flight
    return StageResult(graphdef, state.params, state.frozen, step, final_metrics, rate)
