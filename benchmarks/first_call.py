"""First-call cost of each entry point README's "Using the pieces" snippet shows.

Each step runs once in a fresh process with an empty persistent compilation cache (so the
figure is what a new user pays), then again in the same process (the warm cost), and the run
repeats the whole process `--repeats` times with the cache left from the first process (what
a user pays on the next run). Prints a table and writes benchmarks/results/first_call.json.

    python benchmarks/first_call.py --data data/synth/test
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

STEPS = (
    "import",
    "rollout_unicycle",
    "inverse_unicycle",
    "loader batch",
    "jit(pdm_score)",
    "ChainFlow(small) eager",
    "jit_init(ChainFlow(small))",
    "jit(plan)",
)


def _child(data: str) -> None:
    """One process: every step timed (first call, then a second call where it makes sense)."""
    out = {}
    t = time.perf_counter()
    import jax
    import jax.numpy as jnp
    from flax import nnx

    import cfjax
    from cfjax import kinematics as K
    from cfjax.data.loader import make_iterator, to_pdm_scene
    from cfjax.metrics.pdm import pdm_score
    from cfjax.models import chainflow as cf

    cfjax.enable_compilation_cache(os.environ["CFJAX_FIRST_CALL_CACHE"])
    out["import"] = [time.perf_counter() - t]

    def timed(name, fn, twice=True):
        times = []
        for _ in range(2 if twice else 1):
            t = time.perf_counter()
            value = jax.block_until_ready(fn())
            times.append(time.perf_counter() - t)
        out[name] = times
        return value

    poses, _ = timed("rollout_unicycle", lambda: K.rollout_unicycle(10.0, jnp.zeros((64, 8, 2))))
    timed("inverse_unicycle", lambda: K.inverse_unicycle(poses, 10.0))
    batch = timed(
        "loader batch", lambda: next(make_iterator(data, batch_size=8, shuffle=False)), False
    )
    score = jax.jit(pdm_score)
    scenes, expert = to_pdm_scene(batch), jnp.asarray(batch["expert"])[:, None]
    timed("jit(pdm_score)", lambda: score(scenes, expert).pdms)
    model = timed(
        "ChainFlow(small) eager",
        lambda: cf.ChainFlow(cf.ChainFlowConfig.small(bev_channels=8), rngs=nnx.Rngs(0)),
        False,
    )
    from cfjax.models.layers import jit_init

    small = cf.ChainFlowConfig.small(bev_channels=8)
    timed(
        "jit_init(ChainFlow(small))",
        lambda: jit_init(lambda: cf.ChainFlow(small, rngs=nnx.Rngs(0))),
        False,
    )
    graphdef, state = nnx.split(model)
    plan = jax.jit(cf.plan, static_argnums=(0, 3))
    timed("jit(plan)", lambda: plan(graphdef, state, batch, 4).trajectory)
    print(json.dumps(out))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default="data/synth/test", help="a test split folder")
    ap.add_argument("--repeats", type=int, default=2, help="processes after the cold one")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        _child(args.data)
        return
    sys.path.insert(0, str(pathlib.Path(__file__).parent))
    import common

    cache = tempfile.mkdtemp(prefix="cfjax_first_call_")
    env = {**os.environ, "CFJAX_FIRST_CALL_CACHE": cache, "JAX_PLATFORMS": "cpu"}
    runs = []
    for _ in range(1 + args.repeats):
        loads = os.getloadavg()[0]
        proc = subprocess.run(
            [sys.executable, __file__, "--child", "--data", args.data],
            env=env, capture_output=True, text=True, timeout=3600, check=False,
        )  # fmt: skip
        if proc.returncode:
            raise SystemExit(f"first_call child failed:\n{proc.stderr[-3000:]}")
        runs.append(
            {"load_start": loads, "steps": json.loads(proc.stdout.strip().splitlines()[-1])}
        )
    print(f"{'step':<24} {'cold cache, 1st':>16} {'2nd call':>9} {'warm cache, 1st':>16}")
    rows = []
    for name in STEPS:
        cold = runs[0]["steps"][name]
        warm = sorted(r["steps"][name][0] for r in runs[1:])
        warm_med = warm[len(warm) // 2] if warm else float("nan")
        second = cold[1] if len(cold) > 1 else float("nan")
        print(f"{name:<24} {cold[0]:>15.2f}s {second:>8.3f}s {warm_med:>15.2f}s")
        rows.append({"step": name, "cold_first_s": cold[0], "second_call_s": second,
                     "warm_cache_first_s_median": warm_med})  # fmt: skip
    path = common.write_json("first_call", {"rows": rows, "runs": runs, "data": args.data})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
