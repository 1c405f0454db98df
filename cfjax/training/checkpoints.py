"""Checkpoints with orbax's CheckpointManager.

Items per step: `train_state` (params, frozen state, optimiser state, step), `params` (the
inference weights: trainable + frozen, what `plan` needs), `data` (the data iterator's state,
JSON), `config` (the run's config, JSON), `layout` (key paths, shapes and dtypes of both
pytrees) and `checksums` (a content checksum of every array leaf and of the JSON items).
Saving is synchronous, and orbax writes each step to a temporary folder renamed on
completion, so a SIGKILL never leaves a half-written step that looks final.

Pytrees are stored as flat {leaf_00000: array, ...} dicts plus their key paths in JSON: this
survives any container types (nnx.State, optax states) and lets a restore check that the
structure it expects is the one on disk, naming the first path that differs.

Resume rules (`restore_latest`): a step written for another model (key paths, shapes or
dtypes differ) or another config raises `CheckpointMismatchError` at once, since falling back
to an older step of the same run cannot help. Only a step that cannot be read (I/O error,
missing or truncated files, a checksum that does not match, non-finite values) falls back to
the previous one; the unreadable step is moved to `<run>/unreadable/<step>-<utc>`, out of the
manager's folder, so training continues past it and saves that step again. Steps written
before checksums existed are restored unverified (their finiteness is still checked).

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
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from jax.experimental import multihost_utils
from orbax.checkpoint import checkpoint_managers as cm

from cfjax.training import state as st

BEST_METRIC = "val_pdms"
VALIDATION_FILE = "validation.json"
UNREADABLE_FOLDER = "unreadable"
CHECKSUM_FORMAT = 1
_ITEMS = ("train_state", "params", "data", "config", "layout", "checksums")


class RunFolderExistsError(FileExistsError):
    """The run folder has checkpoints and neither resume nor overwrite was asked for."""


class CheckpointMismatchError(ValueError):
    """A checkpoint belongs to another model layout or config than the one resuming it."""


class UnreadableCheckpointError(RuntimeError):
    """A checkpoint step cannot be read back as it was written (I/O error or corruption)."""


class CheckpointWriteError(OSError):
    """A checkpoint could not be written (e.g. the disk is full); the previous ones are kept."""


# --- Pytree <-> flat dicts -------------------------------------------------------------------


def _flatten(tree) -> tuple[dict[str, Any], list[str]]:
    leaves_with_path, _ = jax.tree_util.tree_flatten_with_path(tree)
    flat = {f"leaf_{i:05d}": leaf for i, (_, leaf) in enumerate(leaves_with_path)}
    paths = [jax.tree_util.keystr(p) for p, _ in leaves_with_path]
    return flat, paths


def _unflatten(abstract, flat: dict[str, Any]):
    treedef = jax.tree.structure(abstract)
    return jax.tree.unflatten(treedef, [flat[f"leaf_{i:05d}"] for i in range(len(flat))])


def _abstract_like(tree):
    def one(x):
        sharding = getattr(x, "sharding", None)
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding)

    return jax.tree.map(one, tree)


def _arrays(tree) -> list[list]:
    """[[shape, dtype], ...] of the leaves, as stored in the layout item."""

    def one(x) -> list:
        if not hasattr(x, "dtype"):
            x = np.asarray(x)
        return [list(x.shape), str(x.dtype)]

    return [one(x) for x in jax.tree.leaves(tree)]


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
    # The inference params item holds the same arrays as the train state: hash each once.
    memo: dict[int, tuple[np.ndarray, bool]] = {}
    parts = [
        memo[id(x)] if id(x) in memo else memo.setdefault(id(x), _leaf_partials(x)) for x in leaves
    ]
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


class Checkpointer:
    """Wraps `ocp.CheckpointManager` with cfjax's items, retention, checks and resume rules.

    `cleanup_tmp=True` removes temporary folders of interrupted saves when the manager opens;
    only the process that is about to write should ask for it (never a reader looking at a
    folder another process is writing).
    """

    def __init__(self, directory: str | pathlib.Path, keep: int = 3, cleanup_tmp: bool = False):
        if keep < 1:
            raise ValueError(f"keep must be >= 1 checkpoint, got {keep}")
        self.directory = pathlib.Path(directory).absolute()
        options = ocp.CheckpointManagerOptions(
            preservation_policy=_LatestAndRecordedBest(keep, self),
            enable_async_checkpointing=False,
            create=True,
            cleanup_tmp_directories=cleanup_tmp,
        )
        self.manager = ocp.CheckpointManager(self.directory, options=options, item_names=_ITEMS)

    def steps(self) -> list[int]:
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
        if step not in self.manager.all_steps():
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
        self.manager.reload()
        steps = self.steps()
        if not steps:
            return f"no checkpoint has been saved in {self.directory}"
        return (
            f"the newest checkpoint on disk is step {steps[-1]} ({self.directory / str(steps[-1])})"
        )

    def save(
        self,
        step: int,
        train_state: Any,
        params: Any,
        data_state: dict | None,
        config: dict,
        metrics: dict[str, float] | None = None,
    ) -> None:
        """Save `step`, after checking that every array leaf is finite.

        Raises `st.NonFiniteStateError` (nothing written) naming the first non-finite leaf of
        `train_state` (parameters or optimiser state), and `CheckpointWriteError` on a full
        disk (the partial step removed, the previous steps kept). `metrics` are recorded as
        validation metrics of the step (`record_metrics`).
        """
        # One pass over the host copy of each shard gives both the finiteness check and the
        # checksums.
        sums, finite = digest((train_state, params))
        _, state_paths = _flatten(train_state)
        _, param_paths = _flatten(params)
        if not finite.all():
            first = int(np.argmin(finite))
            where = (state_paths + [f"params{p}" for p in param_paths])[first]
            raise st.NonFiniteStateError(
                f"non-finite values in the train state at step {step} (first: {where}); "
                f"this step is not saved, {self.describe_newest()}. Lower the learning rate or "
                "check the data, then resume from that checkpoint (--resume)."
            )
        n_state = len(state_paths)
        data_state = _normalise(data_state or {})
        config = _normalise(config)
        flat_state, _ = _flatten(train_state)
        flat_params, _ = _flatten(params)
        checksums = {
            "format": CHECKSUM_FORMAT,
            "train_state": sums[:n_state].tolist(),
            "params": sums[n_state:].tolist(),
            "data": _json_digest(data_state),
            "config": _json_digest(config),
        }
        layout = {
            "train_state": state_paths,
            "params": param_paths,
            "train_state_arrays": _arrays(train_state),
            "params_arrays": _arrays(params),
        }
        self._forget_metrics(step)  # a stale record of a step moved aside earlier
        with _HeldThreadErrors() as held:
            try:
                self.manager.save(
                    step,
                    args=ocp.args.Composite(
                        train_state=ocp.args.StandardSave(flat_state),
                        params=ocp.args.StandardSave(flat_params),
                        data=ocp.args.JsonSave(data_state),
                        config=ocp.args.JsonSave(config),
                        layout=ocp.args.JsonSave(layout),
                        checksums=ocp.args.JsonSave(checksums),
                    ),
                    force=True,
                )
                self.manager.wait_until_finished()
            except Exception as err:
                if not _is_disk_full(err):
                    raise
                self._discard_partial(step)
                held.drop()
                free = shutil.disk_usage(self.directory).free
                raise CheckpointWriteError(
                    errno.ENOSPC,
                    f"no space left on device writing checkpoint step {step} to "
                    f"{self.directory} ({_bytes(free)} free); the partial step was removed "
                    f"and {self.describe_newest()}. Free some space, then resume (--resume).",
                ) from None
        if metrics:
            self.record_metrics(step, metrics)

    def _discard_partial(self, step: int) -> None:
        # Orbax writes on background threads even for a synchronous save, and a failed save
        # returns before they end: let them finish (or fail) before removing their folder.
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
        names = ["layout", "data", "config"] + (
            ["checksums"] if self._has_item(step, "checksums") else []
        )
        out = self.manager.restore(
            step, args=ocp.args.Composite(**{n: ocp.args.JsonRestore() for n in names})
        )
        return {n: out[n] for n in names}

    def _check_layout(self, step: int, layout: dict, item: str, abstract: Any) -> None:
        expected = _flatten(abstract)[1]
        on_disk = layout[item]
        where = self.directory / str(step)
        fix = (
            "The model or its configuration changed since this run was saved: resume with the "
            "same settings, pass --overwrite to start over, or use a new run folder."
        )
        if on_disk != expected:
            first = next(
                (f"{a!r} on disk vs {b!r} expected" for a, b in zip(on_disk, expected) if a != b),
                f"{len(on_disk)} leaves on disk vs {len(expected)} expected",
            )
            raise CheckpointMismatchError(f"{where}: {item} layout differs: {first}. {fix}")
        arrays = layout.get(f"{item}_arrays")
        if arrays is None:  # written before shapes were stored
            return
        for path, (shape, dtype), want in zip(expected, arrays, _arrays(abstract)):
            if [shape, dtype] != want:
                raise CheckpointMismatchError(
                    f"{where}: {item}{path} is {dtype}{shape} on disk but the model expects "
                    f"{want[1]}{want[0]}. {fix}"
                )

    def _verify(self, step: int, item: str, tree: Any, checksums: dict | None) -> None:
        """Raise `UnreadableCheckpointError` if `tree` differs from what was saved."""
        sums, finite = digest(tree)
        paths = _flatten(tree)[1]
        if not finite.all():
            raise UnreadableCheckpointError(
                f"{item}{paths[int(np.argmin(finite))]} has non-finite values"
            )
        if checksums is None:
            return
        stored = np.asarray(checksums[item], np.uint64).reshape(-1, len(_SEEDS))
        if stored.shape != sums.shape:
            raise UnreadableCheckpointError(
                f"{item} checksums cover {len(stored)} leaves, the item has {len(sums)}"
            )
        bad = np.flatnonzero(np.any(stored != sums, axis=1))
        if bad.size:
            raise UnreadableCheckpointError(
                f"checksum mismatch in {item}{paths[bad[0]]} ({bad.size} leaves differ): "
                "the files were changed or corrupted after saving"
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
        self._check_layout(step, items["layout"], "train_state", abstract_state)
        flat_abstract, _ = _flatten(_abstract_like(abstract_state))
        try:
            out = self.manager.restore(
                step,
                args=ocp.args.Composite(train_state=ocp.args.StandardRestore(flat_abstract)),
            )
            train_state = _unflatten(abstract_state, out["train_state"])
        except Exception as err:  # noqa: BLE001
            # Layout, shapes, dtypes and config were checked above, so what fails here is
            # reading the data: missing, truncated or corrupted files, or an I/O error.
            raise UnreadableCheckpointError(f"{type(err).__name__}: {str(err)[:300]}") from err
        self._verify(step, "train_state", train_state, checksums)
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
        with `allow_config_change`). A layout, shape or dtype mismatch raises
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

    def restore_params(self, step: int | None, abstract_params: Any) -> Any:
        """Inference parameters of `step` (default: the best by val PDMS, else the latest),
        checked against the layout and checksums saved with them."""
        if step is None:
            step = self.best_step() or self.manager.latest_step()
        if step is None:
            raise FileNotFoundError(f"no checkpoint in {self.directory}")
        items = self._read_json_items(step)
        self._check_layout(step, items["layout"], "params", abstract_params)
        flat_abstract, _ = _flatten(_abstract_like(abstract_params))
        out = self.manager.restore(
            step, args=ocp.args.Composite(params=ocp.args.StandardRestore(flat_abstract))
        )
        params = _unflatten(abstract_params, out["params"])
        try:
            self._verify(step, "params", params, items.get("checksums"))
        except UnreadableCheckpointError as err:
            raise UnreadableCheckpointError(
                f"checkpoint step {step} in {self.directory}: {err}"
            ) from None
        return params

    def close(self) -> None:
        self.manager.close()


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
        for c in (workdir.rglob("checkpoints") if workdir.is_dir() else [])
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
