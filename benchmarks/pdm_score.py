"""PDM score throughput: jitted JAX (`cfjax.metrics.pdm_score`) vs the numpy + shapely oracle.

    python benchmarks/pdm_score.py                       # B x K = 8 x 64 and 64 x 64
    python benchmarks/pdm_score.py --oracle-candidates 400

Scenes come from the synthetic world (test split), padded with the loader's `PadConfig`
(96 polygons x 20 vertices, 16 agents, 128 centerline points), ego-centred, float32: the
shapes and precision of the in-training path. Candidates are the expert's trajectory with
random speed scales and lateral offsets. Compile time is measured separately (lower +
compile); throughput is the median of `repeats` runs. The oracle (tests/pdm_oracle.py) scores
one candidate at a time as NAVSIM's `pdm_score()` does (reference and candidate simulated and
scored as a pair), so its rate does not depend on B x K: it is timed on `oracle_candidates`
candidates and the per-candidate time extrapolated. Writes benchmarks/results/pdm_score.json
with the load average beside the numbers: the 2 cores of this machine are shared, so the
process CPU time of each run is recorded too (it is much less sensitive to other jobs).
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from cfjax.data import PadConfig, pad_scene, to_pdm_scene
from cfjax.metrics import pdm_score
from cfjax.world import WorldConfig, generate_scenes

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))
from pdm_oracle import pdm_score_one  # noqa: E402


@dataclasses.dataclass
class Args:
    sizes: tuple[tuple[int, int], ...] = ((8, 64), (64, 64))
    repeats: int = 5
    oracle_candidates: int = 200
    seed: int = 0
    out: str = "benchmarks/results/pdm_score.json"


def make_batch(n_scenes: int, k: int, seed: int):
    cfg = WorldConfig()
    records = generate_scenes(seed, "test", range(n_scenes), cfg)
    padded = [pad_scene(r, PadConfig(), cfg.bev.size) for r in records]
    batch = {key: np.stack([p[key] for p in padded]) for key in padded[0]}
    rng = np.random.default_rng(seed)
    expert = batch["expert"].astype(np.float32)  # (B, 8, 3)
    scale = rng.uniform(0.5, 1.3, (n_scenes, k, 1)).astype(np.float32)
    lateral = rng.normal(0.0, 1.0, (n_scenes, k, 1)).astype(np.float32)
    ramp = np.linspace(0.0, 1.0, 8, dtype=np.float32)
    cands = np.repeat(expert[:, None], k, axis=1)
    cands[..., 0] *= scale
    cands[..., 1] += lateral * ramp
    scene = to_pdm_scene({key: jnp.asarray(v) for key, v in batch.items()})
    return scene, jnp.asarray(cands), batch, cands


def time_jax(n_scenes: int, k: int, args: Args) -> dict:
    scene, cands, _, _ = make_batch(n_scenes, k, args.seed)
    t0 = time.perf_counter()
    compiled = jax.jit(pdm_score).lower(scene, cands).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(scene, cands))  # warm-up
    runs, cpu = [], []
    for _ in range(args.repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        result = jax.block_until_ready(compiled(scene, cands))
        runs.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    run_s = float(np.median(runs))
    return {
        "B": n_scenes,
        "K": k,
        "compile_s": compile_s,
        "run_s_median": run_s,
        "run_s_all": runs,
        "cpu_s_median": float(np.median(cpu)),
        "candidates_per_s": n_scenes * k / run_s,
        "mean_pdms": float(jnp.mean(result.pdms)),
    }


def time_oracle(args: Args) -> dict:
    n_scenes = 8
    k = -(-args.oracle_candidates // n_scenes)
    _, _, batch, cands = make_batch(n_scenes, k, args.seed)
    names = [
        "initial_state", "polygon_vertices", "polygon_vertex_mask", "polygon_layer",
        "polygon_on_route", "centerline", "centerline_mask", "agent_box", "agent_velocity",
        "agent_present", "agent_type", "agent_is_dynamic", "reference_poses",
    ]  # fmt: skip
    scenes = [
        {n: np.asarray(batch[n][i], np.float64 if batch[n].dtype == np.float32 else None)
         for n in names}
        for i in range(n_scenes)
    ]  # fmt: skip
    pairs = [(i, j) for j in range(k) for i in range(n_scenes)][: args.oracle_candidates]
    t0 = time.perf_counter()
    for i, j in pairs:
        pdm_score_one(scenes[i], cands[i, j].astype(np.float64))
    total = time.perf_counter() - t0
    return {
        "candidates": len(pairs),
        "seconds": total,
        "ms_per_candidate": 1e3 * total / len(pairs),
        "candidates_per_s": len(pairs) / total,
    }


def main(args: Args) -> dict:
    result: dict = {
        "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "jax": jax.__version__,
        "device": str(jax.devices()[0]),
        "dtype": "float32, ego-centred world scenes",
        "padding": dataclasses.asdict(PadConfig()),
        "load_average_before": os.getloadavg()[0],
    }
    result["jax_runs"] = [time_jax(b, k, args) for b, k in args.sizes]
    result["oracle"] = time_oracle(args)
    result["load_average_after"] = os.getloadavg()[0]
    oracle_rate = result["oracle"]["candidates_per_s"]
    print(f"{'B x K':>9} {'compile s':>10} {'run s':>8} {'cpu s':>7} {'JAX cand/s':>11} "
          f"{'oracle cand/s':>14} {'ratio':>7}")  # fmt: skip
    for r in result["jax_runs"]:
        r["ratio_vs_oracle"] = r["candidates_per_s"] / oracle_rate
        print(f"{r['B']:>4} x {r['K']:<3} {r['compile_s']:>10.1f} {r['run_s_median']:>8.3f} "
              f"{r['cpu_s_median']:>7.3f} "
              f"{r['candidates_per_s']:>11.0f} {oracle_rate:>14.1f} "
              f"{r['ratio_vs_oracle']:>7.0f}")  # fmt: skip
    print(f"oracle: {result['oracle']['ms_per_candidate']:.1f} ms / candidate over "
          f"{result['oracle']['candidates']} candidates; load average "
          f"{result['load_average_before']:.1f} -> {result['load_average_after']:.1f} "
          f"on {result['cpus']} CPUs")  # fmt: skip
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    return result


if __name__ == "__main__":
    main(tyro.cli(Args))
