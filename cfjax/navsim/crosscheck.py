"""Cross-check cfjax's JAX PDM score against navsim's own scores, candidate by candidate.

    python -m cfjax.navsim.crosscheck DIR
    python -m cfjax.navsim.crosscheck DIR --csv navsim.csv --predictions predictions.npz

DIR holds `metric_cache/<token>.npz` (exported navsim v1.1 metric caches), optionally
`logs/<log_name>.pkl` (OpenScene logs: each cache's token and timestamp are checked against
frame 3 of its log), and the navsim side of the comparison, either
- `navsim_scores.npz`: `token` (S,), `candidate_name` (K,), `candidate_poses` (S, K, 8, 3) and
  navsim's `PDMResults` fields (S, K); or
- `--csv`: the per-token CSV of navsim's `run_pdm_score_from_submission.py`, with the
  `--predictions` file (`cfjax.navsim.predictions`) that was submitted (one candidate each).

Every candidate is scored in float64 in the global frame with navsim's truncated microsecond
time grid and the 41-state PDM-Closed reference. The table gives the largest |cfjax - navsim|
per sub-score; then every mismatching candidate is listed. A candidate is exact when NC, DAC,
DDC, TTC and comfort are equal and EP and PDMS agree within 1e-6. The last line is

    navsim parity: E/N candidates exact (max |dEP| x, max |dPDMS| y)

N counts every candidate of the navsim side: a scene whose cache cannot be read is listed
with its token and counts as not exact (never dropped from N). Exit status 0 iff E == N.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import os
import pickle
import sys
import time
from pathlib import Path
from typing import Annotated

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from cfjax.metrics import PDMConfig, pdm_score
from cfjax.navsim.metric_cache import (
    MetricCacheError,
    load_metric_cache,
    scene_sizes,
    times_and_reference,
    to_pdm_scene,
)

# navsim PDMResults / CSV column -> cfjax PDMResult field.
SUBSCORES = {
    "no_at_fault_collisions": "nc",
    "drivable_area_compliance": "dac",
    "driving_direction_compliance": "ddc",
    "time_to_collision_within_bound": "ttc",
    "comfort": "comfort",
    "ego_progress": "ep",
    "score": "pdms",
}
DISCRETE = ("nc", "dac", "ddc", "ttc", "comfort")
EXTRA = {"progress_raw": "progress_raw", "collision_time_idx": "collision_time",
         "ttc_time_idx": "ttc_time"}  # fmt: skip
TOLERANCE = 1e-6


@functools.partial(jax.jit, static_argnames=("config",))
def score_global(scene, poses, knot_us, query_us, reference_states, config=PDMConfig()):
    """PDM result (B, K) of candidates `poses` (B, K, 8, 3) in a global float64 scene.

    The reference (B, 41, 11) is tracked as navsim tracks its proposal 0; each candidate is
    interpolated on the knot (B, 9) / query (B, 41) times [us] and tracked."""
    return pdm_score(scene, poses, knot_us, query_us, config, check=False,
                     reference_states=reference_states)  # fmt: skip


def score_caches(
    caches: list[dict], poses: np.ndarray, batch: int = 16, config: PDMConfig = PDMConfig()
) -> dict[str, np.ndarray]:
    """cfjax PDM fields (S, K) for S caches and their candidates `poses` (S, K, 8, 3).

    All scenes are padded to the set's largest sizes, so one compilation serves every batch
    of `batch` scenes (the last one is filled up with copies of its first scene)."""
    per = [scene_sizes(mc) for mc in caches]
    sizes = {k: max(p[k] for p in per) for k in per[0]}
    out: dict[str, list] = {}
    with jax.enable_x64(True):
        for lo in range(0, len(caches), batch):
            part = caches[lo : lo + batch]
            fill = batch - len(part) if len(caches) > batch else 0
            part = part + [part[0]] * fill
            scene = jax.tree.map(jnp.asarray, to_pdm_scene(part, sizes))
            tr = times_and_reference(part)
            p = np.concatenate([poses[lo : lo + batch], np.repeat(poses[lo : lo + 1], fill, 0)])
            res = score_global(
                scene,
                jnp.asarray(p, jnp.float64),
                jnp.asarray(tr["knot_us"], jnp.float64),
                jnp.asarray(tr["query_us"], jnp.float64),
                jnp.asarray(tr["reference_states"]),
                config,
            )
            for name in set(SUBSCORES.values()) | set(EXTRA.values()):
                out.setdefault(name, []).append(np.asarray(getattr(res, name))[: len(part) - fill])
    return {k: np.concatenate(v) for k, v in out.items()}


def check_log(logs: Path, mc: dict) -> str | None:
    """None if frame 3 of the cache's log has its token and timestamp, else why not."""
    path = logs / f"{mc.get('log_name', '')}.pkl"
    if not path.exists():
        return f"{path}: no such log for token {mc['token']}"
    with open(path, "rb") as fh:
        frames = pickle.load(fh)
    by_token = {f["token"]: f for f in frames}
    frame = by_token.get(str(mc["token"]))
    if frame is None:
        return f"{path}: token {mc['token']} is no frame of this log"
    if int(frame["timestamp"]) != int(mc["timestamp_us"]):
        return (f"{path}: token {mc['token']}: log timestamp {frame['timestamp']} us, cache "
                f"{int(mc['timestamp_us'])} us")  # fmt: skip
    return None


def navsim_side(folder: Path, csv_path: Path | None, predictions: Path | None) -> dict:
    """tokens (S,), names (K,), poses (S, K, 8, 3), scores {cfjax field: (S, K)}."""
    if csv_path is None:
        path = folder / "navsim_scores.npz"
        if not path.exists():
            raise FileNotFoundError(f"{path}: no navsim scores; pass --csv and --predictions "
                                    "for a run_pdm_score_from_submission CSV")  # fmt: skip
        with np.load(path, allow_pickle=False) as z:
            side = {
                "tokens": [str(t) for t in z["token"]],
                "names": [str(n) for n in z["candidate_name"]],
                "scene_names": [str(n) for n in z["scene_name"]] if "scene_name" in z else None,
                "poses": z["candidate_poses"],
                "scores": {v: z[k] for k, v in {**SUBSCORES, **EXTRA}.items() if k in z},
            }
        return side
    from cfjax.navsim.predictions import read_predictions

    if predictions is None:
        raise ValueError("--csv needs --predictions: the predictions.npz that was submitted")
    pred = read_predictions(predictions)
    index = {t: i for i, t in enumerate(pred["token"])}
    rows = []
    with open(csv_path, newline="") as fh:
        for row in csv.DictReader(fh):
            if row["token"] != "average":
                rows.append(row)
    missing = [r["token"] for r in rows if r["token"] not in index]
    if missing:
        raise ValueError(f"{predictions}: no poses for {len(missing)} CSV tokens: {missing}")
    invalid = [r["token"] for r in rows if r.get("valid", "True") != "True"]
    if invalid:
        raise ValueError(f"{csv_path}: navsim failed {len(invalid)} tokens: {invalid}")
    return {
        "tokens": [r["token"] for r in rows],
        "names": ["submitted"],
        "scene_names": None,
        "poses": np.stack([pred["poses"][index[r["token"]]] for r in rows])[:, None],
        "scores": {v: np.array([[float(r[k])] for r in rows]) for k, v in SUBSCORES.items()},
    }


@dataclasses.dataclass
class Args:
    folder: Annotated[Path, tyro.conf.Positional]
    """folder with metric_cache/, optionally logs/, and navsim_scores.npz"""
    csv: Path | None = None
    """navsim's per-token CSV (run_pdm_score_from_submission.py) instead of navsim_scores.npz"""
    predictions: Path | None = None
    """the predictions.npz that produced --csv"""
    scenes: int | None = None
    """check only the first this many scenes (a quick run); all by default"""
    only: tuple[str, ...] = ()
    """check only these scenes, by token or scene name"""
    batch: int = 16
    """scenes per jitted call"""
    check_logs: bool = True
    """check each cache's token and timestamp against frame 3 of its log in logs/"""
    list_mismatches: int = 50
    """print at most this many mismatching candidates"""


def crosscheck(args: Args, out=sys.stdout) -> dict:
    """Run the comparison, print the table; returns the counts and maxima."""
    start = time.perf_counter()
    side = navsim_side(args.folder, args.csv, args.predictions)
    rows = list(range(len(side["tokens"])))
    if args.only:
        labels = [side["tokens"], side["scene_names"] or side["tokens"]]
        unknown = [o for o in args.only if not any(o in lab for lab in labels)]
        if unknown:
            raise ValueError(f"--only: no scene has token or name {unknown}")
        rows = [i for i in rows if any(lab[i] in args.only for lab in labels)]
    rows = rows[: args.scenes] if args.scenes else rows
    side["poses"] = side["poses"][rows]
    side["scores"] = {n: v[rows] for n, v in side["scores"].items()}
    if side["scene_names"]:
        side["scene_names"] = [side["scene_names"][i] for i in rows]
    tokens = [side["tokens"][i] for i in rows]
    s, k = len(tokens), len(side["names"])
    caches, failed = {}, {}
    logs = args.folder / "logs"
    for t in tokens:
        try:
            caches[t] = load_metric_cache(args.folder / "metric_cache" / f"{t}.npz", t)
        except MetricCacheError as e:
            failed[t] = str(e)
            continue
        if args.check_logs and logs.is_dir():
            why = check_log(logs, caches[t])
            if why:
                failed[t] = why
                del caches[t]
    ok = [i for i, t in enumerate(tokens) if t in caches]
    print(f"navsim cross-check of {args.folder}: {s} scenes x {k} candidates = {s * k}; "
          f"{len(failed)} scenes failed to load, float64 global frame, navsim us time grid",
          file=out)  # fmt: skip
    for t, why in failed.items():
        print(f"  FAILED {t}: {why}", file=out)
    got = score_caches([caches[tokens[i]] for i in ok], side["poses"][ok], args.batch) if ok else {}
    want = {name: v[ok] for name, v in side["scores"].items()}
    diff = {}
    for name in want if ok else ():
        a, b = got[name], want[name]
        both_inf = np.isinf(a) & np.isinf(b) & (np.sign(a) == np.sign(b))
        with np.errstate(invalid="ignore"):
            diff[name] = np.where(both_inf, 0.0, np.abs(a - b))
    exact = np.zeros((s, k), bool)
    if ok:
        good = np.ones((len(ok), k), bool)
        for name in DISCRETE:
            good &= diff[name] == 0
        for name in ("ep", "pdms"):
            good &= diff[name] <= TOLERANCE
        exact[ok] = good
    names = side["scene_names"] or tokens
    print("\n| sub-score | max abs diff | candidates differing | worst (scene, candidate) |",
          file=out)  # fmt: skip
    print("|---|---:|---:|---|", file=out)
    for name, d in diff.items():
        tol = 0.0 if name in DISCRETE else TOLERANCE
        if d.size == 0:
            continue
        i, j = np.unravel_index(int(np.argmax(d)), d.shape)
        worst = f"{names[ok[i]]}, {side['names'][j]}" if d.max() > 0 else "-"
        print(f"| {name} | {d.max():.2e} | {int((d > tol).sum())} | {worst} |", file=out)
    bad = [(i, j) for i in range(s) for j in range(k) if not exact[i, j]]
    if bad:
        print(f"\n{len(bad)} candidates not exact:", file=out)
    pos = {i: n for n, i in enumerate(ok)}
    for i, j in bad[: args.list_mismatches]:
        if tokens[i] in failed:
            print(f"  {tokens[i]} {names[i]} {side['names'][j]}: cache not read", file=out)
            continue
        n = pos[i]
        parts = [f"{f} {got[f][n, j]:.6g}/{want[f][n, j]:.6g}"
                 for f in ("nc", "dac", "ddc", "ttc", "comfort", "ep", "pdms") if f in want
                 and diff[f][n, j] > (0 if f in DISCRETE else TOLERANCE)]  # fmt: skip
        print(f"  {tokens[i]} {names[i]} {side['names'][j]} (cfjax/navsim): {', '.join(parts)}",
              file=out)  # fmt: skip
    if len(bad) > args.list_mismatches:
        print(f"  ... and {len(bad) - args.list_mismatches} more", file=out)
    max_ep = float(diff["ep"].max()) if ok else float("nan")
    max_pdms = float(diff["pdms"].max()) if ok else float("nan")
    if not ok:
        print("no scene could be scored", file=out)
    e, n = int(exact.sum()), s * k
    print(f"({time.perf_counter() - start:.1f} s)", file=out)
    print(f"navsim parity: {e}/{n} candidates exact (max |dEP| {max_ep:.1e}, "
          f"max |dPDMS| {max_pdms:.1e})", file=out)  # fmt: skip
    return {
        "exact": e, "candidates": n, "failed_tokens": sorted(failed),
        "max_diff": {name: float(d.max()) if d.size else float("nan") for name, d in diff.items()},
        "exact_mask": exact, "tokens": tokens,
    }  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    args = tyro.cli(Args, args=argv)
    os.environ.setdefault("JAX_ENABLE_X64", "1")
    result = crosscheck(args)
    return 0 if result["exact"] == result["candidates"] else 1


if __name__ == "__main__":
    sys.exit(main())
