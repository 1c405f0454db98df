"""PDM score throughput on world scenes and on NAVSIM-sized scenes, beside the previous code.

    python benchmarks/pdm_score.py                      # all cases, oracle on 200 candidates
    python benchmarks/pdm_score.py --oracle-candidates 0 --cases world_8x64 navsim_8x64

Cases:
- world_BxK: synthetic-world scenes (test split) padded with the loader's `PadConfig`
  (96 polygons x 20 vertices, 16 agents, 128 centreline points), ego-centred, float32: the
  in-training path. Candidates: the expert with random speed scales and lateral offsets.
- navsim_BxK: synthetic scenes of real nuPlan sizes: 200 lane / roadblock polygons of 200
  vertices each over a 200 m square around the ego, 80 agents, a 1,000-point centreline.

Each case is timed for the current code and for a baseline module (default: the committed
`cfjax/metrics/pdm.py` at HEAD, loaded from `git show`), in the same run: compile (lower +
compile), then one warm-up and the median of `repeats` calls. Also recorded: the load
average, a 2048^3 float32 matmul reference, and a floor for the area test: the point-edge
tests an exact per-window cull cannot avoid (points x edges of the rings whose bounding box
meets the window's), counted on the batch, at the element rate of the packed point test
measured in the same run. The numpy + shapely oracle (tests/pdm_oracle.py) scores one
candidate at a time as NAVSIM's `pdm_score()` does. Writes benchmarks/results/pdm_score.json.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import pathlib
import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from cfjax.data import PadConfig, pad_scene, to_pdm_scene
from cfjax.metrics import AgentSpec, MapLayer, PDMScene, pdm_score, stack_scenes
from cfjax.metrics import areas as A
from cfjax.metrics.geometry import points_in_polygons_bits
from cfjax.world import WorldConfig, generate_scenes

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "benchmarks"))
from common import matmul_reference, median_time, write_json  # noqa: E402
from pdm_oracle import pdm_score_one  # noqa: E402


@dataclasses.dataclass
class Args:
    cases: tuple[str, ...] = ("world_8x64", "world_64x64", "navsim_8x64")
    repeats: int = 3
    baseline: str = "HEAD"  # git revision of cfjax/metrics/pdm.py to time beside; "" for none
    # A copy of the whole cfjax/metrics folder to time beside instead (`cp -r cfjax/metrics
    # DIR` before a change): pdm.py alone imports today's areas / collisions.
    baseline_dir: str = ""
    oracle_candidates: int = 200
    seed: int = 0
    out: str = "benchmarks/results/pdm_score.json"


def world_batch(n_scenes: int, k: int, seed: int):
    cfg = WorldConfig()
    records = generate_scenes(seed, "test", range(n_scenes), cfg)
    padded = [pad_scene(r, PadConfig(), cfg.bev.size) for r in records]
    batch = {key: np.stack([p[key] for p in padded]) for key in padded[0]}
    rng = np.random.default_rng(seed)
    cands = np.repeat(batch["expert"].astype(np.float32)[:, None], k, axis=1)
    cands[..., 0] *= rng.uniform(0.5, 1.3, (n_scenes, k, 1)).astype(np.float32)
    cands[..., 1] += rng.normal(0.0, 1.0, (n_scenes, k, 1)).astype(np.float32) * np.linspace(
        0.0, 1.0, 8, dtype=np.float32
    )
    scene = to_pdm_scene({key: jnp.asarray(v) for key, v in batch.items()})
    return scene, jnp.asarray(cands), batch, cands


def _strip(x0, x1, y0, y1, n):
    """A rectangle x0..x1, y0..y1 as a ring of n vertices (each long side subdivided)."""
    half = n // 2
    xs = np.linspace(x0, x1, half)
    return np.concatenate([np.stack([xs, np.full(half, y0)], -1),
                           np.stack([xs[::-1], np.full(n - half, y1)], -1)])  # fmt: skip


def navsim_scene(rng, n_polygons=200, n_vertices=200, n_agents=80, n_centre=1000):
    """A straight multi-lane road through a 200 m square with side streets: lanes and their
    roadblocks cut into pieces along x, cross streets, and agents moving along the lanes."""
    rings, layers, route = [], [], []
    lanes = np.arange(-3, 4) * 3.5  # 7 lane centres
    for x0 in np.arange(-100, 100, 20.0):
        for y in lanes:  # 10 pieces x 7 lanes = 70 lanes, 70 roadblock pieces
            rings.append(_strip(x0, x0 + 20, y - 1.75, y + 1.75, n_vertices))
            layers.append(MapLayer.LANE)
            route.append(abs(y) < 2)
        rings.append(_strip(x0, x0 + 20, -13, 13, n_vertices))
        layers.append(MapLayer.ROADBLOCK)
        route.append(False)
    while len(rings) < n_polygons:  # cross streets away from the main road
        x0 = rng.uniform(-100, 90)
        y0 = rng.choice([-1, 1]) * rng.uniform(15, 90)
        rings.append(_strip(x0, x0 + 8, y0, y0 + rng.uniform(5, 20), n_vertices))
        layers.append(MapLayer.LANE if rng.random() < 0.5 else MapLayer.ROADBLOCK)
        route.append(False)
    centre = np.stack([np.linspace(-100, 300, n_centre), np.zeros(n_centre)], -1)
    v0 = rng.uniform(6, 12)
    state = np.zeros(11)
    state[3] = v0
    t = 0.5 * np.arange(1, 9)
    reference = np.stack([v0 * t, np.zeros(8), np.zeros(8)], -1)
    scene = PDMScene.from_polygons(
        rings[:n_polygons], layers[:n_polygons], centre, on_route=route[:n_polygons],
        initial_state=state, reference_poses=reference, num_agents=n_agents,
    )  # fmt: skip
    agents = []
    for _ in range(n_agents):
        y = rng.choice(lanes) if rng.random() < 0.7 else rng.uniform(-90, 90)
        agents.append(AgentSpec(int(rng.choice([0, 0, 0, 1, 2, 3])), rng.uniform(-90, 90), y,
                                0.0, 4.6, 1.9, rng.uniform(-12, 12), 0.0))  # fmt: skip
    return scene.with_agents(agents)


def navsim_batch(n_scenes: int, k: int, seed: int):
    rng = np.random.default_rng(seed)
    scenes = [navsim_scene(rng) for _ in range(n_scenes)]
    scene = stack_scenes(scenes)
    t = 0.5 * np.arange(1, 9, dtype=np.float32)
    v0 = np.asarray(scene.initial_state[:, 3])[:, None, None]
    scale = rng.uniform(0.5, 1.3, (n_scenes, k, 1)).astype(np.float32)
    lateral = rng.normal(0.0, 1.5, (n_scenes, k, 1)).astype(np.float32)
    x = v0 * scale * t
    cands = np.stack([x, lateral * (t / 4.0) + 0 * x, 0 * x], -1).astype(np.float32)
    return scene, jnp.asarray(cands)


def load_baseline(revision: str):
    """cfjax/metrics/pdm.py at `revision` as a module (it imports today's cfjax otherwise)."""
    text = subprocess.run(["git", "show", f"{revision}:cfjax/metrics/pdm.py"], cwd=ROOT,
                          capture_output=True, text=True, check=True).stdout  # fmt: skip
    path = pathlib.Path(tempfile.mkdtemp()) / "pdm_baseline.py"
    path.write_text(text)
    spec = importlib.util.spec_from_file_location("pdm_baseline", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["pdm_baseline"] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def load_baseline_dir(folder: str):
    """`pdm` of a copy of cfjax/metrics (its `cfjax.metrics` imports pointed at the copy),
    loaded as the package `pdm_baseline_metrics`."""
    root = pathlib.Path(tempfile.mkdtemp())
    package = root / "pdm_baseline_metrics"
    package.mkdir()
    for src in pathlib.Path(folder).glob("*.py"):
        text = src.read_text().replace("cfjax.metrics", "pdm_baseline_metrics")
        (package / src.name).write_text(text)
    sys.path.insert(0, str(root))
    return importlib.import_module("pdm_baseline_metrics.pdm")


def time_scores(score_fns: dict, scene, cands, repeats: int) -> dict:
    """Compile each (lower + compile, in the given order), then one warm-up call each and
    `repeats` timed rounds that call them in turn (alternating, so that a change of load
    hits all alike); per function the median of its calls."""
    compiled, out = {}, {}
    for name, fn in score_fns.items():
        t0, c0 = time.perf_counter(), time.process_time()
        compiled[name] = jax.jit(fn).lower(scene, cands).compile()
        out[name] = {"compile_s": time.perf_counter() - t0,
                     "compile_cpu_s": time.process_time() - c0}  # fmt: skip
    times = {name: [] for name in compiled}
    for fn in compiled.values():
        jax.block_until_ready(fn(scene, cands))  # warm-up
    for _ in range(repeats):
        for name, fn in compiled.items():
            t = time.perf_counter()
            jax.block_until_ready(fn(scene, cands))
            times[name].append(time.perf_counter() - t)
    n = cands.shape[0] * cands.shape[1]
    for name, fn in compiled.items():
        result = fn(scene, cands)
        median = float(np.median(times[name]))
        out[name].update({
            "median_s": median, "min_s": min(times[name]), "max_s": max(times[name]),
            "repeats": repeats, "candidates_per_s": n / median,
            "us_per_candidate": 1e6 * median / n, "mean_pdms": float(jnp.mean(result.pdms)),
            "pdms": np.asarray(result.pdms),
            "fields": {f.name: np.asarray(getattr(result, f.name))
                       for f in dataclasses.fields(result)},
        })  # fmt: skip
    return out


def area_floor(scene, cands) -> dict:
    """Point-edge tests an exact per-window cull must do, counted on this batch, and the
    element rate of the packed point test (ns per point-edge) measured here."""
    from cfjax.metrics import simulate_trajectory

    init = scene.initial_state
    ref = scene.reference_poses[:, None]
    poses = jnp.concatenate([ref, cands], axis=1)
    states = jax.jit(simulate_trajectory)(init[:, None], poses)
    b, n = states.shape[:2]
    points, lo, hi = A._window_boxes(states, 4)
    near = A._near_polygons(scene, lo.reshape(b, n * 4, 2), hi.reshape(b, n * 4, 2))
    edges_per_ring = np.asarray(scene.polygon_vertex_mask.sum(-1))  # (B, P)
    near_edges = np.einsum("bwp,bp->bw", np.asarray(near, np.float64), edges_per_ring)
    tests = float(near_edges.sum() * points.shape[-3] * 6)  # windows x S steps x 6 points
    # Tighter: of those rings, only the edges whose y range meets the window's and whose
    # highest x reaches its lowest x (less the 1 cm margin): what an exact edge-level cull of
    # the +x ray must test (the chunk cull tests whole chunks of 32 of them).
    e = A._polygon_tables(scene)["edges"][:, :-1]  # (B, P, 9, V), padding y_lo = inf
    e = {k: np.asarray(e[:, :, i]) for i, k in enumerate(A._EDGE_KEYS)}
    lo_, hi_ = np.asarray(lo).reshape(b, n * 4, 2), np.asarray(hi).reshape(b, n * 4, 2)
    near_np = np.asarray(near)
    edge_tests = 0.0
    for i in range(b):
        keep = e["y_lo"][i][None] <= hi_[i, :, None, None, 1]
        keep &= e["y_hi"][i][None] >= lo_[i, :, None, None, 1]
        keep &= e["x_hi"][i][None] >= lo_[i, :, None, None, 0] - A._EDGE_MARGIN
        edge_tests += float((keep & near_np[i][..., None]).sum())
    edge_tests *= points.shape[-3] * 6
    # Element rate: 4096 windows x 66 points x 32 edges through the packed test.
    rng = np.random.default_rng(0)
    e = {k: jnp.asarray(rng.normal(size=(4096, 1, 32)), jnp.float32) for k in A._EDGE_KEYS}
    pts = jnp.asarray(rng.normal(size=(4096, 66, 2)), jnp.float32)
    slot = jnp.zeros((4096, 1, 32), jnp.int32)
    fn = jax.jit(lambda p, e, s: points_in_polygons_bits(p, e, s))
    t = median_time(lambda: fn(pts, {k: v[:, 0] for k, v in e.items()}, slot[:, 0]), repeats=5)
    ns = 1e9 * t["median_s"] / (4096 * 66 * 32)
    return {"point_edge_tests": tests, "ns_per_point_edge": ns,
            "floor_s": tests * ns * 1e-9, "point_edge_tests_edge_cull": edge_tests,
            "floor_edge_cull_s": edge_tests * ns * 1e-9, "candidates": b * (n - 1)}  # fmt: skip


def time_oracle(args: Args) -> dict:
    n_scenes = 8
    k = -(-args.oracle_candidates // n_scenes)
    _, _, batch, cands = world_batch(n_scenes, k, args.seed)
    names = [f.name for f in dataclasses.fields(PDMScene) if f.name != "polygon_object"]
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
    return {"candidates": len(pairs), "seconds": total, "candidates_per_s": len(pairs) / total}


def main(args: Args) -> dict:
    import os

    result: dict = {"load_average_before": list(os.getloadavg())}
    result["matmul_before"] = matmul_reference()
    if args.baseline_dir:
        baseline = load_baseline_dir(args.baseline_dir)
        result["baseline"] = f"copy of cfjax/metrics in {args.baseline_dir}"
    else:
        baseline = load_baseline(args.baseline) if args.baseline else None
        result["baseline"] = f"cfjax/metrics/pdm.py at {args.baseline}" if baseline else None
    rows = []
    for case in args.cases:
        kind, size = case.split("_")
        b, k = (int(x) for x in size.split("x"))
        scene, cands = (world_batch(b, k, args.seed)[:2] if kind == "world"
                        else navsim_batch(b, k, args.seed))  # fmt: skip
        row = {"case": case, "B": b, "K": k, "polygons": scene.polygon_layer.shape[-1],
               "vertices": scene.polygon_vertices.shape[-2],
               "agents": scene.agent_type.shape[-1],
               "centreline": scene.centerline.shape[-2]}  # fmt: skip
        fns = {"current": pdm_score}
        if baseline is not None:
            fns["baseline"] = baseline.pdm_score
        row.update(time_scores(fns, scene, cands, args.repeats))
        if baseline is not None:
            row["baseline_pdms_equal"] = bool(
                np.array_equal(row["current"]["pdms"], row["baseline"]["pdms"])
            )
            # Every output field, bit for bit (NaN nowhere expected; inf times compare equal).
            row["baseline_fields_equal"] = {
                name: bool(np.array_equal(value, row["baseline"]["fields"][name]))
                for name, value in row["current"]["fields"].items()
            }
        for key in ("current", "baseline"):
            if key in row:
                row[key].pop("pdms")
                row[key].pop("fields")
        row["area_floor"] = area_floor(scene, cands)
        rows.append(row)
        write_json("pdm_score", {**result, "cases": rows, "partial": True}, args.out)
        print(f"{case}: current {row['current']['candidates_per_s']:,.0f} cand/s "
              f"(compile {row['current']['compile_s']:.1f} s)"
              + (f", baseline {row['baseline']['candidates_per_s']:,.0f} cand/s "
                 f"(compile {row['baseline']['compile_s']:.1f} s), all fields equal "
                 f"{all(row['baseline_fields_equal'].values())}" if baseline else ""),
              flush=True)  # fmt: skip
    result["cases"] = rows
    if args.oracle_candidates:
        result["oracle"] = time_oracle(args)
    result["matmul_after"] = matmul_reference()
    result["load_average_after"] = list(os.getloadavg())
    print(
        f"\n{'case':>12} {'code':>9} {'compile s':>10} {'run s':>8} {'cand/s':>9} "
        f"{'us/cand':>8} {'floor us/cand':>14} {'x floor':>8} {'edge floor':>11} {'x':>6}"
    )
    for r in rows:
        floor = r["area_floor"]
        floor_us = 1e6 * floor["floor_s"] / floor["candidates"]
        edge_us = 1e6 * floor["floor_edge_cull_s"] / floor["candidates"]
        for key in ("current", "baseline"):
            if key not in r:
                continue
            c = r[key]
            print(f"{r['case']:>12} {key:>9} {c['compile_s']:>10.1f} {c['median_s']:>8.3f} "
                  f"{c['candidates_per_s']:>9,.0f} {c['us_per_candidate']:>8.1f} "
                  f"{floor_us:>14.2f} {c['us_per_candidate'] / floor_us:>8.0f} "
                  f"{edge_us:>11.2f} {c['us_per_candidate'] / edge_us:>6.0f}")  # fmt: skip
    print(
        f"matmul 2048^3 f32: {result['matmul_before']['gflops']:.0f} -> "
        f"{result['matmul_after']['gflops']:.0f} GFLOP/s; load average "
        f"{result['load_average_before'][0]:.1f} -> {result['load_average_after'][0]:.1f}"
    )
    if "oracle" in result:
        print(f"oracle: {result['oracle']['candidates_per_s']:.1f} cand/s")
    path = write_json("pdm_score", result, args.out)
    print(f"wrote {path}")
    return result


if __name__ == "__main__":
    main(tyro.cli(Args))
