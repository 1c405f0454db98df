"""Start-up shared by the launchers (`cfjax.experiments.train`, `cfjax.experiments.main`):
the persistent compilation cache, multi-host start-up and one-line errors.

Multi-host start-up is opt-in through the environment, read before any JAX computation:

    CFJAX_DISTRIBUTED=1        start jax.distributed (unset, 0, false, no: one process)
    CFJAX_COORDINATOR=host:port  address of process 0's coordinator
    CFJAX_NUM_PROCESSES=N      number of processes
    CFJAX_PROCESS_ID=i         this process, 0 .. N-1

Unset address / count / id fall back to JAX's own cluster auto-detection (SLURM, Open MPI,
Cloud TPU, ...). Every process runs the same command; only process 0 writes the run folder's
reports.
"""

from __future__ import annotations

import os

_TRUE, _FALSE = ("1", "true", "yes", "on"), ("", "0", "false", "no", "off")
DEFAULT_CACHE = ".cache/jax"


def enable_compilation_cache(directory: str | os.PathLike | None = None) -> str:
    """Turn on JAX's persistent compilation cache in `directory` (default:
    $JAX_COMPILATION_CACHE_DIR, else .cache/jax under the working directory) and return its
    absolute path. Compiled programs are then written there and a later process that
    compiles the same program (same shapes, flags and JAX version) loads it instead:
    compiling the train steps, `plan` and the PDM score costs tens of CPU-seconds each."""
    import jax

    path = os.path.abspath(
        directory or os.environ.get("JAX_COMPILATION_CACHE_DIR") or DEFAULT_CACHE
    )
    jax.config.update("jax_compilation_cache_dir", path)
    return path


def _int_env(name: str, low: int) -> int | None:
    raw = os.environ.get(name)
    if raw is None or raw == "":
        return None
    try:
        value = int(raw)
    except ValueError:
        value = None
    if value is None or value < low:
        raise SystemExit(f"error: {name}={raw!r}: wanted an integer >= {low}")
    return value


def distributed_from_env() -> bool:
    """Start jax.distributed as CFJAX_* asks (see the module docstring); returns whether it
    did. Call it before any JAX computation."""
    flag = os.environ.get("CFJAX_DISTRIBUTED", "").strip().lower()
    if flag in _FALSE:
        return False
    if flag not in _TRUE:
        raise SystemExit(f"error: CFJAX_DISTRIBUTED={flag!r}: wanted 1 (on) or 0 (off)")
    address = os.environ.get("CFJAX_COORDINATOR") or None
    if address is not None and ":" not in address:
        raise SystemExit(f"error: CFJAX_COORDINATOR={address!r}: wanted host:port")
    count = _int_env("CFJAX_NUM_PROCESSES", 1)
    index = _int_env("CFJAX_PROCESS_ID", 0)
    if count is not None and index is not None and index >= count:
        raise SystemExit(
            f"error: CFJAX_PROCESS_ID={index} must be below CFJAX_NUM_PROCESSES={count}"
        )
    from cfjax.training import sharding as shd

    try:
        shd.maybe_initialize_distributed(
            True, coordinator_address=address, num_processes=count, process_id=index
        )
    except (ValueError, RuntimeError) as err:
        raise SystemExit(
            f"error: CFJAX_DISTRIBUTED=1 but jax.distributed.initialize failed ({err}); set "
            "CFJAX_COORDINATOR, CFJAX_NUM_PROCESSES and CFJAX_PROCESS_ID, or run under a "
            "cluster manager JAX detects"
        ) from err
    import jax

    print(
        f"jax.distributed: process {jax.process_index()} of {jax.process_count()}, "
        f"{jax.local_device_count()} local / {jax.device_count()} devices",
        flush=True,
    )
    return True


def reported_errors() -> tuple[tuple[type[BaseException], ...], tuple[type[BaseException], ...]]:
    """(errors the user fixes by changing the command, faults of the run itself): both are
    printed as their one-line message without a traceback, the first with exit code 2, the
    second with 1. Every message names the file, field or step and says what to do."""
    from cfjax.data.schema import DataError
    from cfjax.training import checkpoints as ck
    from cfjax.training import state as st
    from cfjax.training.pipeline import ConfigChangedError, DataSetError

    usage = (
        DataSetError, DataError, ConfigChangedError, ck.RunFolderExistsError,
        ck.CheckpointMismatchError,
    )  # fmt: skip
    faults = (ck.CheckpointWriteError, st.NonFiniteLossError)
    return usage, faults


def exit_code(fn, *args, **kwargs) -> int:
    """Run `fn`; a `reported_errors` error is printed as one `error: ...` line (no traceback)
    and becomes exit code 2 (the user's to fix) or 1 (the run stopped); success is 0."""
    import sys

    usage, faults = reported_errors()
    try:
        fn(*args, **kwargs)
    except usage as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except faults as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    return 0
