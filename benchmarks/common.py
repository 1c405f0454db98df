"""What every benchmark records beside its own numbers, so a figure can be judged later.

- `median_time(fn, warmup=1, repeats=3)`: warm-up calls first (the first call after
  compiling is often 2-3x slower than the next), then the median of `repeats` timed calls,
  each waited for with `jax.block_until_ready`.
- `matmul_reference()`: GFLOP/s of a float32 matmul on the default device, measured in the
  same run, so that a row can be read as a share of what this machine does at its best.
- `environment()`: commit, dirty flag, load average, device, jax version; `write_json` adds
  it to every results file.
"""

from __future__ import annotations

import json
import os
import pathlib
import platform
import subprocess
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

RESULTS = pathlib.Path(__file__).parent / "results"


def median_time(fn: Callable[[], object], warmup: int = 1, repeats: int = 3) -> dict:
    """Seconds per call of `fn` (no arguments): `warmup` untimed calls, then `repeats` timed
    ones. Returns {"median_s", "min_s", "max_s", "repeats"}."""
    if warmup < 1 or repeats < 3:
        raise ValueError(f"median_time: warmup {warmup} >= 1 and repeats {repeats} >= 3 wanted")
    for _ in range(warmup):
        jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return {
        "median_s": float(np.median(times)),
        "min_s": float(min(times)),
        "max_s": float(max(times)),
        "repeats": repeats,
    }


def matmul_reference(n: int = 2048, dtype=jnp.float32) -> dict:
    """GFLOP/s of an (n, n) @ (n, n) matmul (2 n^3 FLOPs), jitted, median of 5."""
    a = jax.random.normal(jax.random.key(0), (n, n), dtype)
    b = jax.random.normal(jax.random.key(1), (n, n), dtype)
    mm = jax.jit(jnp.matmul)
    t = median_time(lambda: mm(a, b), warmup=2, repeats=5)
    return {"n": n, "dtype": jnp.dtype(dtype).name, "gflops": 2 * n**3 / t["median_s"] / 1e9}


def _git(*args: str) -> str:
    try:
        out = subprocess.run(
            ["git", *args], capture_output=True, text=True, timeout=30, check=True,
            cwd=pathlib.Path(__file__).parent,
        )  # fmt: skip
        return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def environment() -> dict:
    """Commit (and whether the tree had uncommitted changes), load average, device."""
    dev = jax.devices()[0]
    return {
        "commit": _git("rev-parse", "HEAD"),
        "dirty": _git("status", "--porcelain", "--untracked-files=no") not in ("", "unknown"),
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "backend": jax.default_backend(),
        "device": getattr(dev, "device_kind", str(dev)),
        "jax": jax.__version__,
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def memory_peak_mib() -> float | None:
    """Peak bytes in use on the default device (accelerators), or None where the backend
    does not keep the statistic (CPU)."""
    stats = jax.devices()[0].memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    return None if peak is None else peak / 2**20


def write_json(name: str, payload: dict, out: str | os.PathLike | None = None) -> pathlib.Path:
    """Write `payload` plus `environment()` to benchmarks/results/<name>.json (or `out`)."""
    path = pathlib.Path(out) if out is not None else RESULTS / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"environment": environment(), **payload}, indent=2) + "\n")
    return path
