"""Checkpoints with orbax's CheckpointManager: named trees, asynchronous saves, checked resume.

Items per step:

- `train_state`: the TrainState as nested dicts named by its key paths,
  `{"step", "params": {...}, "frozen": {...}, "opt_state": {"0": {"count", "mu": {...},
  "nu": {...}}, ...}}`, the names of `nnx.State.to_pure_dict` (an optax state by its tuple
  positions and field names). Orbax checks this structure on restore and a reader sees which
  array is which. The weights are stored once: the inference weights are `params` + `frozen`.
- `data` (the data iterator's state), `config` (what determines the stage), both JSON;
- `checksums`: a 32-bit content checksum of every array leaf, by key path, and a sha256 of
  each JSON item.

Saving is asynchronous: `save` returns once the arrays are on the host, orbax's threads write
them to a temporary folder that is renamed on completion (a SIGKILL never leaves a half-written
step that looks final), and a save in flight is waited for before the next save, before its
validation metrics are recorded, before a restore and at `close` (`loop.run_stage` closes in a
`finally`, so also when training raised). A write error, raised by the thread, is reported at
that wait, naming the step.

Resume rules (`restore_latest`): a step written for another model (key paths, shapes or dtypes
differ, e.g. after the model's layers were stacked) or another config raises
`CheckpointMismatchError` at once, naming the first differing key path or field, since falling
back to an older step of the same run cannot help. Only a step that cannot be read (I/O
error, missing or truncated files, a checksum that does not match, non-finite values) falls
back to the previous one; the unreadable step is moved to `<run>/unreadable/<step>-<utc>`, out
of the manager's folder, so training continues past it and saves that step again.

Saving checks first that every leaf is finite (a NaN update is never saved) and turns a full
disk into one `CheckpointWriteError` line naming the folder and its free space, with the
partial step removed.

Retention: the newest `keep` steps plus the best by validation PDMS. Validation runs after a
step is saved (so that a failing validation never costs a checkpoint), but orbax only takes
metrics at save time; the metrics are therefore recorded beside the steps, in
`validation.json` of the checkpoint folder, and a preservation policy reads that record.
"""

from __future__ import annotations

import dataclasses
import datetime
import errno
import hashlib
import json
import logging
import os
import pathlib
import shutil
import threading
import warnings
import weakref
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx
from jax.experimental import multihost_utils
from orbax.checkpoint import checkpoint_managers as cm

from cfjax.training import state as st

BEST_METRIC = "val_pdms"
VALIDATION_FILE = "validation.json"
UNREADABLE_FOLDER = "unreadable"
CHECKPOINT_FOLDER = "checkpoints"
CHECKSUM_FORMAT = 2  # 1: per-leaf list of the flat leaf_NNNNN layout; 2: by key path
_JSON_ITEMS = ("data", "config", "checksums")


class RunFolderExistsError(FileExistsError):
    """The run folder has checkpoints and neither resume nor overwrite was asked for."""


class CheckpointMismatchError(ValueError):
    """A checkpoint belongs to another model layout or config than the one resuming it."""


class UnreadableCheckpointError(RuntimeError):
    """A checkpoint step cannot be read back as it was written (I/O error or corruption)."""


class CheckpointWriteError(OSError):
    """A checkpoint could not be written (e.g. the disk is full); the previous ones are kept."""


# --- Pytrees <-> named nested dicts -----------------------------------------------------------

Names = tuple[str, ...]


def _key_name(key: Any) -> str:
    for attr in ("key", "name", "idx"):  # DictKey / FlattenedIndexKey, GetAttrKey, SequenceKey
        if hasattr(key, attr):
            return str(getattr(key, attr))
    return str(key)


def _path(names: Names) -> str:
    return "/".join(names)


def named_leaves(tree: Any) -> list[tuple[Names, Any]]:
    """[(key-path names, leaf)] in `jax.tree.leaves` order.

    An nnx.Variable is named like its module path, without a trailing "value", as
    `nnx.State.to_pure_dict` names it; sequence positions become "0", "1", ...
    """
    nodes, _ = jax.tree_util.tree_flatten_with_path(
        tree, is_leaf=lambda x: isinstance(x, nnx.Variable)
    )
    out = []
    for path, node in nodes:
        names = tuple(_key_name(k) for k in path)
        leaves = jax.tree.leaves(node) if isinstance(node, nnx.Variable) else [node]
        out += [(names, leaf) for leaf in leaves]
    return out


def to_named(tree: Any) -> dict:
    """The pytree as nested dicts keyed by its key-path names (what `train_state` stores)."""
    return _nest(named_leaves(tree))


def _nest(pairs: Sequence[tuple[Names, Any]]) -> dict:
    """Nested dicts of [(names, leaf)]."""
    nested: dict = {}
    for names, leaf in pairs:
        node = nested
        for name in names[:-1]:
            node = node.setdefault(name, {})
        if not isinstance(node, dict) or names[-1] in node:
            raise ValueError(f"two leaves of the tree are named {_path(names)!r}")
        node[names[-1]] = leaf
    return nested


def _flat(nested: Any, prefix: Names = ()) -> dict[Names, Any]:
    """{names: leaf} of nested dicts (a restored item or its metadata tree)."""
    if not isinstance(nested, dict):
        return {prefix: nested}
    out: dict[Names, Any] = {}
    for key, value in nested.items():
        out.update(_flat(value, prefix + (str(key),)))
    return out


def from_named(like: Any, nested: dict) -> Any:
    """Inverse of `to_named`: the leaves of `nested` in the structure of `like`."""
    flat = _flat(nested)
    leaves = [flat[names] for names, _ in named_leaves(like)]
    return jax.tree.unflatten(jax.tree.structure(like), leaves)


def _target(leaf: Any) -> jax.ShapeDtypeStruct:
    """What orbax restores `leaf` as: its shape, dtype and sharding (default: device 0)."""
    sharding = getattr(leaf, "sharding", None)
    if sharding is None:
        sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=sharding)


def _common(a: Names, b: Names) -> int:
    """Length of the common prefix of two key paths."""
    n = 0
    while n < min(len(a), len(b)) and a[n] == b[n]:
        n += 1
    return n


def _describe(shape: Sequence[int], dtype: Any) -> str:
    return f"{jnp.dtype(dtype) if not isinstance(dtype, str) else dtype}{list(shape)}"


# --- Content checksum and finiteness ------------------------------------------------------------
#
# Per leaf: a 32-bit sum over its elements of h(position, bits) mod 2^32, where h is
# murmur3's finaliser of (bits * odd + position * odd + c). h is a bijection of the bits for
# a fixed position, so any change of a single element changes the sum; a change of several
# elements goes unnoticed with probability about 2^-32 (a seed more in `_SEEDS` adds 32
# bits, at the cost of hashing every element once more). Integer addition is associative,
# so each process sums the shards it holds (only replica 0 of each, so nothing counts
# twice) at their global positions, and one all-gather adds the per-process partial sums:
# the value depends neither on the sharding nor on the number of processes, and every
# process gets the same one. It runs on the host copy of each shard (numpy, nothing to
# compile: one jitted reduction over a model's hundreds of leaves took longer to compile
# than the save itself).

_SEEDS = ((0x9E3779B1, 0x85EBCA77, 0x27D4EB2F),)


def _np_hash_sum(words: np.ndarray, position: np.ndarray, seed: tuple[int, int, int]) -> int:
    """sum_i fmix32(bits_i * m1 + position_i * m2 + c) mod 2^32 (murmur3's finaliser, a
    bijection of uint32), in place to keep it to a few passes over memory."""
    m_bits, m_pos, c = (np.uint32(v) for v in seed)
    h = words * m_bits
    tmp = np.broadcast_to(position, h.shape) * m_pos
    h += tmp
    h += c
    for shift, mult in ((16, 0x85EBCA6B), (13, 0xC2B2AE35), (16, None)):
        np.right_shift(h, np.uint32(shift), out=tmp)
        h ^= tmp
        if mult is not None:
            h *= np.uint32(mult)
    return int(h.sum(dtype=np.uint64)) % 2**32


def _np_words(x: np.ndarray) -> np.ndarray:
    """The array's bits as uint32, same shape (64-bit types get a trailing axis of 2)."""
    x = np.ascontiguousarray(x)
    if x.dtype == np.bool_:
        return x.astype(np.uint32)
    size = x.dtype.itemsize
    if size == 4:
        return x.view(np.uint32)
    if size > 4:
        return x.view(np.uint32).reshape(x.shape + (size // 4,))
    return x.view({1: np.uint8, 2: np.uint16}[size]).astype(np.uint32)


def _host_shards(leaf) -> tuple[tuple[int, ...], list[tuple[tuple, np.ndarray]]]:
    """(global shape, [(index slices, host data)]) of the shards this process sums."""
    if isinstance(leaf, jax.Array):
        if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            leaf = jax.random.key_data(leaf)
        shards = [
            (s.index, np.asarray(s.data)) for s in leaf.addressable_shards if s.replica_id == 0
        ]
        return leaf.shape, shards
    data = np.asarray(leaf)
    return data.shape, [(tuple(slice(None) for _ in data.shape), data)]


def _leaf_partials(leaf) -> tuple[np.ndarray, bool]:
    """((n_seeds,) uint64 partial sums mod 2^32 over this process's shards, all finite)."""
    shape, shards = _host_shards(leaf)
    total = np.zeros(len(_SEEDS), np.uint64)
    finite = True
    for index, data in shards:
        if jnp.issubdtype(data.dtype, jnp.inexact):  # jnp's test knows bfloat16 & co
            values = data if data.dtype.kind in "fc" else data.astype(np.float32)
            finite = finite and bool(np.isfinite(values).all())
        words = _np_words(data)
        full = tuple(shape) + words.shape[len(shape) :]
        index = tuple(index) + (slice(None),) * (len(full) - len(index))
        position = np.zeros((), np.uint32)
        stride = 1
        for axis in reversed(range(len(full))):
            start = index[axis].start or 0
            along = np.arange(start, start + words.shape[axis], dtype=np.uint64) * stride
            shape_1 = [1] * len(full)
            shape_1[axis] = -1
            position = position + (along % 2**32).astype(np.uint32).reshape(shape_1)
            stride = (stride * full[axis]) % 2**32
        for k, seed in enumerate(_SEEDS):
            total[k] = (int(total[k]) + _np_hash_sum(words, position, seed)) % 2**32
    return total, finite


def digest(tree) -> tuple[np.ndarray, np.ndarray]:
    """((n_leaves, n_seeds) uint64 checksums in [0, 2^32), (n_leaves,) bool all-finite).

    Every process must call it (multi-process runs add the partial sums with one all-gather).
    """
    leaves = jax.tree.leaves(tree)
    parts = [_leaf_partials(x) for x in leaves]
    sums = np.array([p[0] for p in parts], np.uint64).reshape(-1, len(_SEEDS))
    finite = np.array([p[1] for p in parts], np.bool_)
    if jax.process_count() > 1 and leaves:
        both = np.concatenate([sums.astype(np.uint32), finite[:, None].astype(np.uint32)], 1)
        gathered = np.asarray(multihost_utils.process_allgather(both)).astype(np.uint64)
        sums = gathered[..., :-1].sum(0) % 2**32
        finite = gathered[..., -1].min(0).astype(np.bool_)
    return sums, finite


def _json_digest(obj: Any) -> str:
    text = json.dumps(obj, sort_keys=True, default=lambda o: np.asarray(o).tolist())
    return hashlib.sha256(text.encode()).hexdigest()


def _normalise(obj: Any) -> Any:
    """What a JSON round trip makes of `obj` (tuples become lists, numpy scalars numbers)."""
    return json.loads(json.dumps(obj, default=lambda o: np.asarray(o).tolist()))


def first_difference(on_disk: Any, now: Any, path: str = "") -> str | None:
    """The first dotted field where two JSON-like values differ, as "field: a on disk, b now"."""
    if isinstance(on_disk, dict) and isinstance(now, dict):
        for key in list(on_disk) + [k for k in now if k not in on_disk]:
            field = f"{path}.{key}" if path else str(key)
            if key not in now:
                return f"{field}: {on_disk[key]!r} on disk, absent now"
            if key not in on_disk:
                return f"{field}: absent on disk, {now[key]!r} now"
            found = first_difference(on_disk[key], now[key], field)
            if found:
                return found
        return None
    if isinstance(on_disk, list) and isinstance(now, list) and len(on_disk) == len(now):
        for i, (a, b) in enumerate(zip(on_disk, now)):
            found = first_difference(a, b, f"{path}[{i}]")
            if found:
                return found
        return None
    if on_disk != now or type(on_disk) is not type(now):
        return f"{path or '(top level)'}: {on_disk!r} on disk, {now!r} now"
    return None


# --- Multi-process helpers ---------------------------------------------------------------------


def _all_true(flag: bool) -> bool:
    """`flag` and-ed over every process (each process may fail to read on its own)."""
    if jax.process_count() == 1:
        return flag
    flags = multihost_utils.process_allgather(np.array([flag], np.bool_))
    return bool(np.all(flags))


def _sync(name: str) -> None:
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices(name)


def _is_disk_full(err: BaseException) -> bool:
    while err is not None:
        if isinstance(err, OSError) and err.errno in (errno.ENOSPC, errno.EDQUOT):
            return True
        if "No space left on device" in str(err) or "ENOSPC" in str(err):
            return True
        err = err.__cause__ or err.__context__
    return False


def _bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n} B"


class _HeldThreadErrors(logging.Filter):
    """Hold back, while active, the tracebacks orbax logs for errors in its writer threads.

    A full disk makes every writer thread log its own traceback; the caller raises one short
    error instead and `drop`s them. Otherwise they are logged when the block ends.
    """

    def __init__(self) -> None:
        super().__init__()
        self.records: list[logging.LogRecord] = []
        self.logger = logging.getLogger("absl")

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno >= logging.ERROR and "raised an exception" in str(record.msg):
            self.records.append(record)
            return False
        return True

    def drop(self) -> None:
        self.records = []

    def __enter__(self) -> _HeldThreadErrors:
        self.logger.addFilter(self)
        return self

    def __exit__(self, *exc) -> None:
        self.logger.removeFilter(self)
        for record in self.records:
            self.logger.handle(record)


# --- Retention ---------------------------------------------------------------------------------


@dataclasses.dataclass
class _LatestAndRecordedBest(cm.PreservationPolicy):
    """Keep the newest `n` steps and the one with the highest recorded `BEST_METRIC`."""

    n: int
    checkpointer: Checkpointer

    def should_preserve(self, checkpoints: Sequence[Any], *, context: Any) -> Sequence[bool]:
        best = self.checkpointer.best_step([c.step for c in checkpoints])
        first_kept = len(checkpoints) - self.n
        return [i >= first_kept or c.step == best for i, c in enumerate(checkpoints)]


@dataclasses.dataclass
class Restored:
    step: int
    train_state: Any
    data_state: dict | None
    config: dict | None
    metrics: dict[str, float] | None = None


_RETRAIN = (
    "The model's parameter tree changed since this checkpoint was written (e.g. its layers are "
    "now stacked, or a module was added or renamed): retrain (--overwrite, or a new run "
    "folder), or load it with the cfjax version that wrote it."
)


# Orbax numbers every save with one process-wide operation counter, which its writer threads
# read back while the save is in flight. Two saves in flight at once in one process (two stages
# trained side by side in threads) read each other's numbers and remove each other's temporary
# folders. So a save starts only once every other Checkpointer's save in this process has
# finished (`_ONE_SAVE` makes the check and the start one step); each write still runs in the
# background of its own training.
_ONE_SAVE = threading.Lock()
_OPEN: weakref.WeakSet = weakref.WeakSet()
_OPEN_LOCK = threading.Lock()  # a set is not safe to change while another thread lists it


class Checkpointer:
    """Wraps `ocp.CheckpointManager` with cfjax's items, retention, checks and resume rules.

    `cleanup_tmp=True` removes temporary folders of interrupted saves when the manager opens;
    only the process that is about to write should ask for it (never a reader looking at a
    folder another process is writing). Use it as a context manager, or call `close`, so that
    a save in flight is waited for.

    Several Checkpointers may be open at once in one process, each in its own thread and
    folder; their saves are then written one after another (a save waits for the others').
    """

    def __init__(self, directory: str | pathlib.Path, keep: int = 3, cleanup_tmp: bool = False):
        if keep < 1:
            raise ValueError(f"keep must be >= 1 checkpoint, got {keep}")
        self.directory = pathlib.Path(directory).absolute()
        options = ocp.CheckpointManagerOptions(
            preservation_policy=_LatestAndRecordedBest(keep, self),
            enable_async_checkpointing=True,
            create=True,
            cleanup_tmp_directories=cleanup_tmp,
        )
        handlers = {"train_state": ocp.PyTreeCheckpointHandler()}
        handlers.update({name: ocp.JsonCheckpointHandler() for name in _JSON_ITEMS})
        self.manager = ocp.CheckpointManager(
            self.directory, options=options, item_handlers=handlers
        )
        self._pending: int | None = None  # the step whose save is in flight
        self._held: _HeldThreadErrors | None = None
        with _OPEN_LOCK:
            _OPEN.add(self)

    def __enter__(self) -> Checkpointer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def steps(self) -> list[int]:
        """The steps on disk (a save in flight is waited for)."""
        self.wait_until_finished()
        return sorted(self.manager.all_steps())

    # --- Validation metrics recorded beside the steps ------------------------------------------

    def _record_path(self) -> pathlib.Path:
        return self.directory / VALIDATION_FILE

    def recorded_metrics(self) -> dict[int, dict[str, float]]:
        """{step: validation metrics} for the steps on disk that have them."""
        path = self._record_path()
        if not path.exists():
            return {}
        try:
            record = json.loads(path.read_text())
        except (OSError, ValueError) as err:
            warnings.warn(
                f"{path} is unreadable ({err}); best-checkpoint tracking starts afresh",
                stacklevel=2,
            )
            return {}
        on_disk = set(self.manager.all_steps())
        return {int(k): v for k, v in record.items() if int(k) in on_disk}

    def _write_record(self, record: dict[int, dict[str, float]]) -> None:
        if jax.process_index() != 0:
            return
        path = self._record_path()
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps({str(k): v for k, v in sorted(record.items())}, indent=1))
        os.replace(tmp, path)  # atomic: a crash leaves the old record or the new one

    def record_metrics(self, step: int, metrics: dict[str, float]) -> None:
        """Record validation `metrics` of the saved `step` (for `best_step` and retention)."""
        if step not in self.steps():
            raise ValueError(f"no checkpoint of step {step} in {self.directory} to record for")
        record = self.recorded_metrics()
        record[step] = {k: float(v) for k, v in metrics.items()}
        self._write_record(record)
        _sync(f"cfjax_record_{step}")  # every process's retention then reads the same record

    def _forget_metrics(self, step: int) -> None:
        path = self._record_path()
        if path.exists():
            try:
                record = {int(k): v for k, v in json.loads(path.read_text()).items()}
            except (OSError, ValueError):
                record = {}
            if step in record:
                del record[step]
                self._write_record(record)

    def best_step(self, among: Sequence[int] | None = None) -> int | None:
        """The step with the highest recorded `BEST_METRIC` (among `among`, default: on disk)."""
        record = self.recorded_metrics()
        steps = set(self.manager.all_steps() if among is None else among)
        scored = [(m[BEST_METRIC], s) for s, m in record.items() if s in steps and BEST_METRIC in m]
        return max(scored)[1] if scored else None

    # --- Save ----------------------------------------------------------------------------------

    def describe_newest(self) -> str:
        """One phrase naming the newest checkpoint actually on disk, for error messages."""
        self.wait_until_finished()
        self.manager.reload()
        steps = sorted(self.manager.all_steps())
        if not steps:
            return f"no checkpoint has been saved in {self.directory}"
        return (
            f"the newest checkpoint on disk is step {steps[-1]} ({self.directory / str(steps[-1])})"
        )

    def save(
        self,
        step: int,
        train_state: Any,
        data_state: dict | None,
        config: dict,
        metrics: dict[str, float] | None = None,
    ) -> None:
        """Start saving `step`, after checking that every array leaf is finite.

        Returns once the arrays are copied to the host; the files are written in the
        background (`wait_until_finished`). A save still in flight is waited for first.
        Raises `st.NonFiniteStateError` (nothing written) naming the first non-finite leaf
        (parameters or optimiser state), and `CheckpointWriteError` on a full disk (the
        partial step removed, the previous steps kept), here or at the wait. `metrics` are
        recorded as validation metrics of the step (`record_metrics`, which waits).
        """
        self.wait_until_finished()
        # One pass over the host copy of each shard gives both the finiteness check and the
        # checksums.
        leaves = named_leaves(train_state)
        sums, finite = digest(train_state)
        if not finite.all():
            where = _path(leaves[int(np.argmin(finite))][0])
            raise st.NonFiniteStateError(
                f"non-finite values in the train state at step {step} (first: {where}); "
                f"this step is not saved, {self.describe_newest()}. Lower the learning rate or "
                "check the data, then resume from that checkpoint (--resume)."
            )
        data_state = _normalise(data_state or {})
        config = _normalise(config)
        checksums = {
            "format": CHECKSUM_FORMAT,
            "train_state": {_path(n): s.tolist() for (n, _), s in zip(leaves, sums)},
            "data": _json_digest(data_state),
            "config": _json_digest(config),
        }
        self._forget_metrics(step)  # a stale record of a step moved aside earlier
        with _ONE_SAVE:
            with _OPEN_LOCK:
                others = [c for c in _OPEN if c is not self]
            for other in others:
                other._wait_from_another_thread()
            self._held = _HeldThreadErrors().__enter__()
            self._pending = step
            try:
                self.manager.save(
                    step,
                    args=ocp.args.Composite(
                        train_state=ocp.args.PyTreeSave(to_named(train_state)),
                        data=ocp.args.JsonSave(data_state),
                        config=ocp.args.JsonSave(config),
                        checksums=ocp.args.JsonSave(checksums),
                    ),
                    force=True,
                )
            except Exception as err:  # noqa: BLE001 - orbax / tensorstore raise bare Exceptions
                self._failed(err)
        if metrics:
            self.record_metrics(step, metrics)

    def _wait_from_another_thread(self) -> None:
        """Wait for this Checkpointer's save in flight from a thread that does not own it.

        Its write error, if any, is left to its owner: orbax raises a save's error once in
        every thread that waits for it, so the owner still gets it at its own wait.
        """
        if self._pending is None:
            return
        try:
            self.manager.wait_until_finished()
        except Exception:  # noqa: BLE001, S110 - raised again in the owner's thread
            pass

    def wait_until_finished(self) -> None:
        """Wait for the save in flight, if any; a write error is raised here (a full disk as
        one `CheckpointWriteError` line, the partial step removed)."""
        if self._pending is None:
            return
        try:
            self.manager.wait_until_finished()
        except Exception as err:  # noqa: BLE001
            self._failed(err)
        self._pending = None
        self._held, held = None, self._held
        if held is not None:
            held.__exit__()

    def _failed(self, err: Exception) -> None:
        """Handle an error of the save of `self._pending`: re-raise it, a full disk as
        `CheckpointWriteError` with the partial step removed."""
        step, self._pending = self._pending, None
        self._held, held = None, self._held
        try:
            if not _is_disk_full(err):
                raise err
            self._discard_partial(step)
            if held is not None:
                held.drop()
            free = shutil.disk_usage(self.directory).free
            raise CheckpointWriteError(
                errno.ENOSPC,
                f"no space left on device writing checkpoint step {step} to {self.directory} "
                f"({_bytes(free)} free); the partial step was removed and "
                f"{self.describe_newest()}. Free some space, then resume (--resume).",
            ) from None
        finally:
            if held is not None:
                held.__exit__()

    def _discard_partial(self, step: int) -> None:
        # A failed save returns before orbax's writer threads end: let them finish (or fail)
        # before removing their folder.
        try:
            self.manager.wait_until_finished()
        except Exception:  # noqa: BLE001 - the first error is the one reported
            pass
        for thread in threading.enumerate():
            if thread is not threading.current_thread() and "orbax" in type(thread).__module__:
                thread.join(timeout=60)
        if jax.process_index() == 0:
            for tmp in self.directory.glob(f"{step}.orbax-checkpoint-tmp*"):
                shutil.rmtree(tmp, ignore_errors=True)
        _sync(f"cfjax_discard_{step}")
        self.manager.reload()

    # --- Restore -------------------------------------------------------------------------------

    def _has_item(self, step: int, item: str) -> bool:
        return (self.directory / str(step) / item).is_dir()

    def _read_json_items(self, step: int) -> dict[str, Any]:
        names = [n for n in _JSON_ITEMS if n != "checksums" or self._has_item(step, n)]
        out = self.manager.restore(
            step, args=ocp.args.Composite(**{n: ocp.args.JsonRestore() for n in names})
        )
        return {n: out[n] for n in names}

    def _stored_arrays(self, step: int) -> dict[Names, Any]:
        """{names: orbax array metadata (shape, dtype)} of the `train_state` item on disk."""
        metadata = self.manager.item_metadata(step)["train_state"]
        tree = getattr(metadata, "tree", metadata)
        if not isinstance(tree, dict):
            raise UnreadableCheckpointError("the train_state item has no readable metadata")
        return _flat(tree)

    def _check_tree(
        self, step: int, on_disk: dict[Names, Any], expected: list[tuple[Names, Any]], what: str
    ) -> None:
        """Raise `CheckpointMismatchError` naming the first key path, shape or dtype of
        `expected` ([(names, abstract leaf)], stored under `what`) that differs on disk."""
        where = self.directory / str(step)
        if on_disk and all(n[0].startswith("leaf_") for n in on_disk):
            raise CheckpointMismatchError(
                f"{where} was written by an older cfjax (a flat leaf_NNNNN layout without key "
                "paths), which this version cannot map onto the model: retrain (--overwrite, or "
                "a new run folder), or load it with the cfjax version that wrote it."
            )
        wanted = dict(expected)
        missing = next((n for n, _ in expected if n not in on_disk), None)
        extras = [n for n in on_disk if n not in wanted]
        # The stored path nearest the missing one (longest common prefix) says most, e.g.
        # blocks/0/kernel on disk for blocks/kernel in a model whose layers were stacked.
        extra = max(extras, key=lambda n: _common(n, missing or ()), default=None)
        if missing is not None or extra is not None:
            parts = []
            if missing is not None:
                leaf = wanted[missing]
                parts.append(
                    f"the model has {what}{_path(missing)} ({_describe(leaf.shape, leaf.dtype)}), "
                    "absent from the checkpoint"
                )
            if extra is not None:
                meta = on_disk[extra]
                parts.append(
                    f"the checkpoint has {what}{_path(extra)} "
                    f"({_describe(meta.shape, meta.dtype)}), absent from the model"
                )
            raise CheckpointMismatchError(
                f"{where}: the checkpoint's key paths differ from the model's ({len(on_disk)} "
                f"arrays on disk, {len(wanted)} in the model): {'; '.join(parts)}. {_RETRAIN}"
            )
        for names, leaf in expected:
            meta = on_disk[names]
            stored = _describe(meta.shape, meta.dtype)
            if stored != _describe(leaf.shape, leaf.dtype):
                raise CheckpointMismatchError(
                    f"{where}: {what}{_path(names)} is {stored} on disk but the model expects "
                    f"{_describe(leaf.shape, leaf.dtype)}. {_RETRAIN}"
                )

    def _read_arrays(self, step: int, on_disk: dict[Names, Any], wanted: dict[Names, Any]):
        """{names: array} of the `wanted` stored leaves ({names: abstract}), restored onto the
        abstract leaves' shardings; every other stored leaf is skipped."""
        nested = _nest(
            [(n, _target(wanted[n]) if n in wanted else ocp.PLACEHOLDER) for n in on_disk]
        )
        restore_args = ocp.checkpoint_utils.construct_restore_args(nested)
        out = self.manager.restore(
            step,
            args=ocp.args.Composite(
                train_state=ocp.args.PyTreeRestore(nested, restore_args=restore_args)
            ),
        )
        return {n: v for n, v in _flat(out["train_state"]).items() if n in wanted}

    def _verify(self, arrays: dict[Names, Any], checksums: dict | None, what: str = "") -> None:
        """Raise `UnreadableCheckpointError` if the restored `arrays` differ from what was
        saved (checksums by key path) or are not finite."""
        names = list(arrays)
        sums, finite = digest([arrays[n] for n in names])
        if not finite.all():
            bad = names[int(np.argmin(finite))]
            raise UnreadableCheckpointError(f"{what}{_path(bad)} has non-finite values")
        if checksums is None or checksums.get("format") != CHECKSUM_FORMAT:
            return  # written before checksums by key path existed: restored unverified
        stored = checksums["train_state"]
        bad = [n for n, s in zip(names, sums) if stored.get(_path(n)) != s.tolist()]
        if bad:
            raise UnreadableCheckpointError(
                f"checksum mismatch in {what}{_path(bad[0])} ({len(bad)} arrays differ): the "
                "files were changed or corrupted after saving"
            )

    def _restore_step(
        self, step: int, abstract_state: Any, config: dict | None, allow_config_change: bool
    ) -> Restored:
        """Restore one step; mismatches raise CheckpointMismatchError, anything unreadable
        raises UnreadableCheckpointError naming the cause."""
        where = self.directory / str(step)
        try:
            items = self._read_json_items(step)
            checksums = items.get("checksums")
            if checksums is not None:
                for name in ("data", "config"):
                    if _json_digest(items[name]) != checksums[name]:
                        raise UnreadableCheckpointError(f"checksum mismatch in the {name} item")
            on_disk = self._stored_arrays(step)
        except UnreadableCheckpointError:
            raise
        except Exception as err:  # noqa: BLE001 - orbax / tensorstore raise bare Exceptions
            raise UnreadableCheckpointError(f"{type(err).__name__}: {str(err)[:300]}") from err
        if config is not None:
            found = first_difference(items["config"], _normalise(config))
            if found and not allow_config_change:
                raise CheckpointMismatchError(
                    f"{where} was saved with another config: {found}. Resume with the same "
                    "settings, pass --allow-config-change to continue with the new ones, "
                    "--overwrite to start over, or use a new run folder."
                )
            if found:
                warnings.warn(f"resuming {where} with a changed config: {found}", stacklevel=3)
        expected = named_leaves(abstract_state)
        self._check_tree(step, on_disk, expected, "train_state ")
        try:
            arrays = self._read_arrays(step, on_disk, dict(expected))
        except Exception as err:  # noqa: BLE001
            # Key paths, shapes, dtypes and config were checked above, so what fails here is
            # reading the data: missing, truncated or corrupted files, or an I/O error.
            raise UnreadableCheckpointError(f"{type(err).__name__}: {str(err)[:300]}") from err
        self._verify(arrays, checksums, "train_state ")
        train_state = from_named(abstract_state, _nest(list(arrays.items())))
        return Restored(step, train_state, items["data"], items["config"])

    def _move_aside(self, step: int) -> pathlib.Path:
        """Move an unreadable step out of the manager's folder (kept for inspection)."""
        stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%S.%fZ")
        target = self.directory.parent / UNREADABLE_FOLDER / f"{step}-{stamp}"
        if jax.process_index() == 0:
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.move(str(self.directory / str(step)), str(target))
            self._forget_metrics(step)
        _sync(f"cfjax_move_aside_{step}")
        self.manager.reload()
        return target

    def restore_latest(
        self,
        abstract_state: Any,
        config: dict | None = None,
        allow_config_change: bool = False,
    ) -> Restored | None:
        """Restore the newest readable step; None if there is none.

        `abstract_state`: a pytree of arrays (or ShapeDtypeStructs with shardings) like the
        state to restore. `config`: if given, the stored config must equal it, else
        `CheckpointMismatchError` names the first differing dotted field (a warning instead
        with `allow_config_change`). A key-path, shape or dtype mismatch raises
        `CheckpointMismatchError` naming the first differing path. A step that cannot be read
        (I/O error, missing or truncated files, checksum mismatch, non-finite values) is
        moved to `<run>/unreadable/` with a warning naming it, and the previous one is tried.
        Every process takes the same decision (an unreadable step on any process counts).
        """
        moved = False
        for step in reversed(self.steps()):
            try:
                restored = self._restore_step(step, abstract_state, config, allow_config_change)
                reason = None
            except UnreadableCheckpointError as err:
                reason = str(err)
            if _all_true(reason is None):
                restored.metrics = self.recorded_metrics().get(step)
                return restored
            target = self._move_aside(step)
            warnings.warn(
                f"checkpoint {self.directory / str(step)} (step {step}) is unreadable "
                f"({reason or 'on another process'}); moved it to {target} and trying the "
                "previous one",
                stacklevel=2,
            )
            moved = True
        if moved:
            warnings.warn(
                f"no readable checkpoint left in {self.directory}: starting from step 0 (the "
                f"unreadable steps are in {self.directory.parent / UNREADABLE_FOLDER})",
                stacklevel=2,
            )
        return None

    def params_step(self, step: int | None = None) -> int:
        """`step`, or by default the best by validation PDMS, else the newest step."""
        steps = self.steps()
        if step is None:
            step = self.best_step() or (steps[-1] if steps else None)
        if step is None:
            raise FileNotFoundError(f"no checkpoint in {self.directory}")
        if step not in steps:
            raise FileNotFoundError(f"no checkpoint of step {step} in {self.directory}: {steps}")
        return step

    def restore_params(self, step: int | None, abstract_params: Any) -> Any:
        """The model state (trainable + frozen) of `step` (default: `params_step`).

        `abstract_params`: the model's whole nnx.State (`nnx.split(model)[1]`, e.g. of
        `nnx.eval_shape`), arrays or ShapeDtypeStructs; leaves without a sharding go to
        device 0. Only the weights are read, not the optimiser state. A key-path, shape or
        dtype difference raises `CheckpointMismatchError` naming the first; a checksum or
        finiteness failure `UnreadableCheckpointError`.
        """
        step = self.params_step(step)
        where = self.directory / str(step)
        try:
            checksums = self._read_json_items(step).get("checksums")
            stored = self._stored_arrays(step)
        except UnreadableCheckpointError as err:
            raise UnreadableCheckpointError(f"checkpoint {where}: {err}") from None
        # The state's trainable and frozen parts are stored apart; the model sees one tree.
        on_disk = {n[1:]: m for n, m in stored.items() if n[0] in ("params", "frozen")}
        stored_as = {n[1:]: n for n in stored if n[0] in ("params", "frozen")}
        expected = named_leaves(abstract_params)
        self._check_tree(step, on_disk, expected, "")
        wanted = {stored_as[n]: leaf for n, leaf in expected}
        arrays = self._read_arrays(step, stored, wanted)
        try:
            self._verify(arrays, checksums)
        except UnreadableCheckpointError as err:
            raise UnreadableCheckpointError(f"checkpoint {where}: {err}") from None
        model = {n[1:]: v for n, v in arrays.items()}
        return from_named(abstract_params, _nest(list(model.items())))

    def close(self) -> None:
        """Wait for the save in flight (raising its write error, if any), then close."""
        try:
            self.wait_until_finished()
        finally:
            with _OPEN_LOCK:
                _OPEN.discard(self)
            self.manager.close()


def restore_params(
    stage_dir: str | pathlib.Path, step: int | None = None, *, abstract_state: Any
) -> tuple[Any, int]:
    """(model state, step) of a trained stage folder (the `workdir` of `loop.run_stage`,
    holding `checkpoints/`): the best step by validation PDMS, else the newest, or `step`.

    `abstract_state`: the model's whole nnx.State, e.g.
    `nnx.split(nnx.eval_shape(lambda: ChainFlow(cfg, rngs=nnx.Rngs(0))))[1]`; its leaves
    without a sharding are restored onto device 0. Raises FileNotFoundError without
    checkpoints, `CheckpointMismatchError` naming the first differing key path when the model
    is not the one that was trained, `UnreadableCheckpointError` on corrupted files.
    """
    folder = pathlib.Path(stage_dir) / CHECKPOINT_FOLDER
    if not folder.is_dir():
        raise FileNotFoundError(f"no {CHECKPOINT_FOLDER}/ folder in {stage_dir}")
    with Checkpointer(folder) as ckpt:
        step = ckpt.params_step(step)
        return ckpt.restore_params(step, abstract_state), step


def prepare_run_folder(workdir: str | pathlib.Path, resume: bool, overwrite: bool) -> pathlib.Path:
    """Apply the explicit --resume / --overwrite rules to a run folder.

    A folder with checkpoints needs exactly one of the two flags: --resume continues from the
    newest readable step, --overwrite deletes the folder first. An empty or missing folder is
    created.
    """
    workdir = pathlib.Path(workdir)
    if resume and overwrite:
        raise ValueError("--resume and --overwrite exclude each other")
    # Checkpoints may sit in stage sub-folders (stage1/checkpoints, stage2/checkpoints).
    found = {
        str(c.relative_to(workdir)): sorted(int(p.name) for p in c.iterdir() if p.name.isdigit())
        for c in (workdir.rglob(CHECKPOINT_FOLDER) if workdir.is_dir() else [])
        if c.is_dir()
    }
    found = {k: v for k, v in found.items() if v}
    if found and overwrite:
        shutil.rmtree(workdir)
    elif found and not resume:
        where = "; ".join(f"{k}: steps {v}" for k, v in sorted(found.items()))
        raise RunFolderExistsError(
            f"{workdir} already has checkpoints ({where}); pass --resume to continue from the "
            "newest or --overwrite to start over"
        )
    workdir.mkdir(parents=True, exist_ok=True)
    return workdir


def save_json(path: pathlib.Path, obj: Any) -> None:
    path.write_text(json.dumps(obj, indent=2, default=lambda o: np.asarray(o).tolist()))
