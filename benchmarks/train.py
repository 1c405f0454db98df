"""Train-step throughput: model sizes, the online PDM targets, bf16, and the input pipeline's
overlap with the step.

    JAX_PLATFORMS=cpu python benchmarks/train.py [--data data/synth] [--steps 5] [--bf16]
        [--skip-paper] [--only-overlap] [--overlap-steps 8]

Step rows (`bench`): the compiled train step alone, batches already on the device; the
median of `--steps` timed steps after one warm-up step; compile time and XLA's temp memory.

Overlap rows (`bench_overlap`, the small model's stage I, no PDM targets): `--overlap-steps`
steps fed from the grain loader as `loop.run_stage` feeds them, in three ways:

- "sync": load, `shard_batch`, step, then read the loss on the host every step (what the
  loop did before: the host loads only while the device idles);
- "inline": load in the step's thread, no per-step host read (JAX's asynchronous dispatch
  lets the next load run while the step computes);
- "prefetch N": `loop.DevicePrefetch`, a thread N batches ahead (host load and
  host-to-device copy both off the step's thread).

Each is timed `--repeats` times after one untimed warm-up round (median, min, max of the time
per step); "load" is the host loader alone (next + shard_batch, no step). On a CPU the
loader's and the step's threads share the same cores, so overlap can gain at most the load's
share; on an accelerator the step runs on the device and the load can hide entirely.

Batches come from the synthetic data set (generated into a temp folder if `--data` is
missing). The paper-size model reads the same 64 x 64 BEV rasters (ViT-S/14 width and depth,
patch 8, one view) instead of 4 cameras at 1148 x 672, which this CPU cannot train in a
benchmark's time. Prints a table and writes benchmarks/results/train.json with the commit,
the load average and a 2048^3 float32 matmul reference measured in the same run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import resource
import sys
import tempfile
import time

import jax

sys.path.insert(0, str(pathlib.Path(__file__).parent))
import common  # noqa: E402

from cfjax.experiments.configs import get_config, paper_model, small_model  # noqa: E402
from cfjax.training import loop, optim  # noqa: E402
from cfjax.training import pipeline as P  # noqa: E402
from cfjax.training import sharding as shd  # noqa: E402
from cfjax.training import state as st  # noqa: E402
from cfjax.training.config import for_dataset  # noqa: E402

PRESETS = {"small": small_model, "paper": paper_model}


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _setup(config, manifest, preset: str, stage: int, batch: int, online: bool, dtype: str,
           num_threads: int = 0):  # fmt: skip
    """(spec, mesh, compiled step, state, rng, first device batch) of one configuration."""
    model = dataclasses.replace(PRESETS[preset](), dtype=dtype)
    cfg = dataclasses.replace(
        config,
        model=model,
        data=dataclasses.replace(config.data, num_threads=num_threads),
        train=dataclasses.replace(config.train, batch_size=batch, online_pdm_targets=online),
    )
    mcfg = for_dataset(cfg.model, manifest)
    if stage == 1:
        mcfg = dataclasses.replace(mcfg, use_flow=False)
    spec = P._stage_spec(cfg, mcfg, stage, 100, manifest=manifest)
    mesh = shd.make_mesh()
    tx, _ = optim.make_optimizer(100, batch)
    graphdef, state, shardings = st.init_train_state(spec.make_model, spec.trainable, tx, mesh, 0)
    step = st.make_train_step(graphdef, tx, spec.loss_fn, mesh, shardings)
    data = spec.make_data()
    batch0 = shd.shard_batch(next(data), mesh)
    rng = jax.random.key(0)
    t0 = time.perf_counter()
    compiled = step.lower(state, batch0, rng).compile()
    compile_s = time.perf_counter() - t0
    return spec, mesh, data, compiled, compile_s, state, rng, batch0


def bench(config, manifest, preset: str, stage: int, batch: int, online: bool, steps: int,
          dtype: str = "float32") -> dict:  # fmt: skip
    spec, mesh, data, compiled, compile_s, state, rng, batch0 = _setup(
        config, manifest, preset, stage, batch, online, dtype
    )
    mem = compiled.memory_analysis()
    temp_mib = getattr(mem, "temp_size_in_bytes", 0) / 2**20 if mem is not None else float("nan")
    n_params = sum(int(x.size) for x in jax.tree.leaves(state.params))
    batches = [shd.shard_batch(next(data), mesh) for _ in range(steps + 1)]
    box = {"state": state}

    def one():
        box["state"], m = compiled(box["state"], batches[one.i % len(batches)], rng)
        one.i += 1
        return m

    one.i = 0
    t = common.median_time(one, warmup=1, repeats=max(steps, 3))
    return {
        "preset": preset,
        "compute_dtype": dtype,
        "stage": stage,
        "batch": batch,
        "online_pdm_targets": online,
        "trainable_params": n_params,
        "compile_s": round(compile_s, 2),
        "step_s_median": round(t["median_s"], 4),
        "step_s_min": round(t["min_s"], 4),
        "step_s_max": round(t["max_s"], 4),
        "samples_per_s": round(batch / t["median_s"], 2),
        "xla_temp_mib": round(temp_mib, 1),
        "host_rss_peak_mib": round(_rss_mib(), 1),
    }


def bench_overlap(config, manifest, steps: int, repeats: int, batch: int = 16,
                  num_threads: int = 0, prefetch: int = 2) -> list[dict]:  # fmt: skip
    """Seconds per step of `steps` steps fed by the loader, sync / inline / prefetch."""
    spec, mesh, data, compiled, _, state, rng, _ = _setup(
        config, manifest, "small", 1, batch, False, "float32", num_threads
    )
    box = {"state": state}

    def load_only():
        for _ in range(steps):
            out = shd.shard_batch(next(data), mesh)
        return out

    def sync():
        for _ in range(steps):
            b = shd.shard_batch(next(data), mesh)
            box["state"], m = compiled(box["state"], b, rng)
            float(m["loss"])  # the old loop's per-step host read
        return m

    def inline():
        for _ in range(steps):
            b = shd.shard_batch(next(data), mesh)
            box["state"], m = compiled(box["state"], b, rng)
        return m

    def ahead():
        batches = loop.DevicePrefetch(data, mesh, prefetch, steps)
        try:
            for _ in range(steps):
                b, _ = next(batches)
                box["state"], m = compiled(box["state"], b, rng)
        finally:
            batches.close()
        return m

    rows = []
    for mode, fn in (("load", load_only), ("sync", sync), ("inline", inline),
                     (f"prefetch {prefetch}", ahead)):  # fmt: skip
        t = common.median_time(fn, warmup=1, repeats=repeats)
        rows.append({
            "mode": mode, "batch": batch, "steps": steps, "num_threads": num_threads,
            "s_per_step_median": round(t["median_s"] / steps, 4),
            "s_per_step_min": round(t["min_s"] / steps, 4),
            "s_per_step_max": round(t["max_s"] / steps, 4),
            "repeats": repeats,
        })  # fmt: skip
        print(json.dumps(rows[-1]), flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default="data/synth")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--skip-paper", action="store_true")
    ap.add_argument("--bf16", action="store_true", help="add bfloat16-compute rows (small)")
    ap.add_argument("--only-overlap", action="store_true", help="only the input-pipeline rows")
    ap.add_argument("--overlap-steps", type=int, default=8, help="steps per timed round")
    ap.add_argument("--repeats", type=int, default=3, help="timed rounds (>= 3)")
    ap.add_argument("--num-threads", type=int, default=0, help="grain threads of the loader")
    ap.add_argument("--out", default=None, help="where to write the JSON results")
    args = ap.parse_args()
    config = get_config("quickstart")
    data = pathlib.Path(args.data)
    if not (data / "manifest.json").exists():
        data = pathlib.Path(tempfile.mkdtemp(prefix="cfjax_bench_")) / "synth"
    config = dataclasses.replace(
        config,
        data=dataclasses.replace(
            config.data,
            path=str(data),
            synthetic=True,
            train_scenes=128,
            test_scenes=16,
            twin_pairs=0,
        ),
    )
    manifest = P.ensure_dataset(config.data)
    reference = common.matmul_reference()
    print(f"matmul reference: {reference['gflops']:.1f} GFLOP/s", flush=True)
    overlap = bench_overlap(
        config, manifest, args.overlap_steps, args.repeats, num_threads=args.num_threads
    )
    runs = [] if args.only_overlap else [
        ("small", 1, 16, True, "float32"),
        ("small", 1, 16, False, "float32"),
        ("small", 2, 16, True, "float32"),
        ("small", 2, 16, False, "float32"),
    ]  # fmt: skip
    if args.bf16 and not args.only_overlap:
        runs += [("small", 1, 16, False, "bfloat16"), ("small", 2, 16, False, "bfloat16")]
    if not (args.skip_paper or args.only_overlap):
        runs += [("paper", 2, 2, True, "float32"), ("paper", 2, 2, False, "float32")]
    rows = []
    for preset, stage, batch, online, dtype in runs:
        row = bench(config, manifest, preset, stage, batch, online, args.steps, dtype)
        rows.append(row)
        print(json.dumps(row), flush=True)
    # The cost of the online targets: step time with minus without, same preset and stage.
    for r in rows:
        twin = [
            x for x in rows
            if x["preset"] == r["preset"] and x["stage"] == r["stage"]
            and x["compute_dtype"] == r["compute_dtype"] and not x["online_pdm_targets"]
        ]  # fmt: skip
        if r["online_pdm_targets"] and twin:
            r["pdm_targets_s"] = round(r["step_s_median"] - twin[0]["step_s_median"], 4)
    if rows:
        print(
            f"{'preset':7} {'dtype':8} {'stage':>5} {'batch':>5} {'PDM tgt':>7} {'params':>11} "
            f"{'compile s':>9} {'step s':>8} {'samples/s':>9} {'XLA temp MiB':>12} "
            f"{'RSS MiB':>8}"
        )
    for r in rows:
        print(
            f"{r['preset']:7} {r['compute_dtype']:8} {r['stage']:>5} {r['batch']:>5} "
            f"{str(r['online_pdm_targets']):>7} "
            f"{r['trainable_params']:>11,} {r['compile_s']:>9.1f} {r['step_s_median']:>8.3f} "
            f"{r['samples_per_s']:>9.2f} {r['xla_temp_mib']:>12.1f} {r['host_rss_peak_mib']:>8.0f}"
        )
    print(f"\ninput pipeline (small, stage I, batch 16, {args.overlap_steps} steps per round)")
    print(f"{'mode':12} {'s/step median':>13} {'min':>8} {'max':>8}")
    for r in overlap:
        print(
            f"{r['mode']:12} {r['s_per_step_median']:>13.4f} {r['s_per_step_min']:>8.4f} "
            f"{r['s_per_step_max']:>8.4f}"
        )
    payload = {"matmul_reference": reference, "rows": rows, "overlap": overlap}
    path = common.write_json("train", payload, args.out)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
