"""Train-step throughput on this machine: quickstart and paper model sizes, with and without
the online PDM targets (so their cost is visible), and the memory peak.

    JAX_PLATFORMS=cpu python benchmarks/train.py [--data data/synth] [--steps 5] [--bf16]

`--bf16` adds rows with bfloat16 compute (float32 parameters) for the quickstart model, next
to their float32 twins (bfloat16 is meant for GPUs; XLA:CPU also compiles it more slowly).

Batches come from the synthetic data set (generated into a temp folder if `--data` is
missing). The paper-size model reads the same 64 x 64 BEV rasters (ViT-S/14 width and depth,
patch 8, one view) instead of 4 cameras at 1148 x 672, which this CPU cannot train in a
benchmark's time. Prints a table and writes benchmarks/results/train.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import platform
import resource
import tempfile
import time

import jax
import numpy as np

from cfjax.training import chainflow as C
from cfjax.training import optim
from cfjax.training import sharding as shd
from cfjax.training import state as st
from experiments.configs import get_config

RESULTS = pathlib.Path(__file__).parent / "results" / "train.json"


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def bench(
    config,
    manifest,
    preset: str,
    stage: int,
    batch: int,
    online: bool,
    steps: int,
    dtype: str = "float32",
):
    model = dataclasses.replace(config.model, preset=preset, compute_dtype=dtype)
    cfg = dataclasses.replace(
        config,
        model=model,
        train=dataclasses.replace(config.train, batch_size=batch, online_pdm_targets=online),
    )
    mcfg = C.model_config(cfg.model, manifest)
    if stage == 1:
        mcfg = dataclasses.replace(mcfg, use_flow=False)
    spec = C._stage_spec(cfg, mcfg, stage, 100)
    mesh = shd.make_mesh()
    tx, _ = optim.make_optimizer(100, batch)
    graphdef, state, shardings = st.init_train_state(spec.make_model, spec.trainable, tx, mesh, 0)
    n_params = sum(int(x.size) for x in jax.tree.leaves(state.params))
    step = st.make_train_step(graphdef, tx, spec.loss_fn, mesh, shardings)
    data = spec.make_data()
    rng = jax.random.key(0)
    batch0 = shd.shard_batch(next(data), mesh)
    t0 = time.perf_counter()
    compiled = step.lower(state, batch0, rng).compile()
    compile_s = time.perf_counter() - t0
    mem = compiled.memory_analysis()
    temp_mib = getattr(mem, "temp_size_in_bytes", 0) / 2**20 if mem is not None else float("nan")
    state, m = compiled(state, batch0, rng)
    jax.block_until_ready(m)
    times = []
    for _ in range(steps):
        b = shd.shard_batch(next(data), mesh)
        t = time.perf_counter()
        state, m = compiled(state, b, rng)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t)
    med = float(np.median(times))
    return {
        "preset": preset,
        "compute_dtype": dtype,
        "stage": stage,
        "batch": batch,
        "online_pdm_targets": online,
        "trainable_params": n_params,
        "compile_s": round(compile_s, 2),
        "step_s_median": round(med, 4),
        "samples_per_s": round(batch / med, 2),
        "xla_temp_mib": round(temp_mib, 1),
        "host_rss_peak_mib": round(_rss_mib(), 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default="data/synth")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--skip-paper", action="store_true")
    ap.add_argument("--bf16", action="store_true", help="add bfloat16-compute rows (small)")
    ap.add_argument("--out", default=str(RESULTS), help="where to write the JSON results")
    args = ap.parse_args()
    config = get_config("quickstart")
    data = pathlib.Path(args.data)
    tmp = None
    if not (data / "manifest.json").exists():
        tmp = tempfile.mkdtemp(prefix="cfjax_bench_")
        data = pathlib.Path(tmp) / "synth"
    config = dataclasses.replace(
        config,
        data=dataclasses.replace(
            config.data, path=str(data), synthetic=True, train_scenes=128, test_scenes=16
        ),
    )
    manifest = C.ensure_dataset(config.data)
    runs = [
        ("small", 1, 16, True, "float32"),
        ("small", 1, 16, False, "float32"),
        ("small", 2, 16, True, "float32"),
        ("small", 2, 16, False, "float32"),
    ]
    if args.bf16:
        runs += [("small", 1, 16, False, "bfloat16"), ("small", 2, 16, False, "bfloat16")]
    if not args.skip_paper:
        runs += [("paper", 2, 2, True, "float32"), ("paper", 2, 2, False, "float32")]
    rows = []
    for preset, stage, batch, online, dtype in runs:
        row = bench(config, manifest, preset, stage, batch, online, args.steps, dtype)
        rows.append(row)
        print(json.dumps(row), flush=True)
    # The cost of the online targets: step time with minus without, same preset and stage.
    for r in rows:
        if r["online_pdm_targets"]:
            twin = next(
                x for x in rows
                if x["preset"] == r["preset"] and x["stage"] == r["stage"]
                and x["compute_dtype"] == r["compute_dtype"] and not x["online_pdm_targets"]
            )  # fmt: skip
            r["pdm_targets_s"] = round(r["step_s_median"] - twin["step_s_median"], 4)
    head = (
        f"{'preset':7} {'dtype':8} {'stage':>5} {'batch':>5} {'PDM tgt':>7} {'params':>11} "
        f"{'compile s':>9} {'step s':>8} {'samples/s':>9} {'XLA temp MiB':>12} {'RSS MiB':>8}"
    )
    print(head)
    for r in rows:
        print(
            f"{r['preset']:7} {r['compute_dtype']:8} {r['stage']:>5} {r['batch']:>5} "
            f"{str(r['online_pdm_targets']):>7} "
            f"{r['trainable_params']:>11,} {r['compile_s']:>9.1f} {r['step_s_median']:>8.3f} "
            f"{r['samples_per_s']:>9.2f} {r['xla_temp_mib']:>12.1f} {r['host_rss_peak_mib']:>8.0f}"
        )
    out = {
        "machine": platform.machine(),
        "cpus": __import__("os").cpu_count(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "load_average": __import__("os").getloadavg(),
        "rows": rows,
    }
    path = pathlib.Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
