"""Plan every scene of a packed NAVSIM set and score it with cfjax's JAX PDM score.

    python -m cfjax.navsim.evaluate RUN_DIR --data PACKED [--out DIR] [--ddim-steps N]
                                    [--batch-size B] [--split S] [--times navsim|ideal]
    python -m cfjax.navsim.evaluate --constant-velocity --data PACKED --out DIR

PACKED is a data set of `python -m cfjax.data.navsim pack`. RUN_DIR is a run folder
(`cfjax.load_planner`: stage II if trained, else stage I, the best checkpoint); its BEV
raster, channels and VLM width must be the packed set's. --constant-velocity plans with the
constant-velocity baseline instead (keep |v| and heading for 4 s), no run needed.

Writes into DIR (default RUN_DIR/navsim/<split>[_ddimN]):
    predictions.npz     `cfjax.navsim.predictions` format: token (N,), poses (N, 8, 3) f32
                        in the frame-3 rear-axle frame, meta (method, run, steps, data set)
    cfjax_scores.npz    per token, named as navsim's PDMResults: no_at_fault_collisions,
                        drivable_area_compliance, driving_direction_compliance,
                        time_to_collision_within_bound, ego_progress, comfort, score;
                        progress_raw [m] (float64 copies of float32 results), near_reach
                        (bool); failed_token, skipped_token, meta
    cfjax_scores.md     N, scored, failed and skipped tokens, the mean of every sub-score

Scoring follows navsim's `pdm_score` path: each chosen trajectory is interpolated on navsim's
truncated microsecond grid (`--times navsim`, from `timestamp_us`, relative to t0; `ideal`:
exact 0.5 s / 0.1 s steps) and tracked, PDM-Closed's 41 stored reference states are tracked
as proposal 0, all in the float32 ego frame. Nothing is dropped silently: tokens that failed
the pack (the packed manifest's list), scenes the loader skipped and plans with non-finite
poses are printed and listed in the report, and the means cover the scored tokens only,
with their count. near_reach marks a plan with a pose within 50 m of the pack's reach box
edge: map objects / agents outside the box were dropped, so such a score may differ from
navsim's.

Known difference: nuPlan's TTC arccos quirk (`cfjax.metrics.PDMConfig.nan_relative_angle`).
navsim computes an agent's relative angle in float64 global (UTM) coordinates; for an agent
exactly on the ego's heading line the dot product can round to 1.0000000000000002, arccos is
NaN and the agent is ignored (TTC 1). Whether that rounding happens depends on the float64
global values themselves, down to pose changes below 1e-5 m, and the packed set does not hold
them (its geometry is float32 in the frame-3 ego frame, and it stores no global origin), so
this path cannot reproduce it: here the angle is a plain 0 degrees and TTC is 0. On the
bridge fixture, token `728010d2db6b8af6`: navsim's TTC is 0 for the fixture's constant-
velocity candidate and 1 for this module's constant-velocity poses (< 1e-5 m from it); this
module gives 0 for both (NC is 0 there, so the PDMS agrees). `cfjax.navsim.crosscheck` scores
the exported float64 global caches and reproduces both; read such TTC mismatches with it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from cfjax.data.schema import DataError, decode_token

SUBSCORES = ("pdms", "nc", "dac", "ddc", "ttc", "ep", "comfort")
# cfjax PDMResult field -> navsim v1.1 `PDMResults` field (the CSV column), the names
# cfjax_scores.npz uses so `navsim_bridge/compare_scores.py` reads it as navsim's own.
NAVSIM_NAMES = {"nc": "no_at_fault_collisions", "dac": "drivable_area_compliance",
                "ddc": "driving_direction_compliance", "ttc": "time_to_collision_within_bound",
                "ep": "ego_progress", "comfort": "comfort", "pdms": "score"}  # fmt: skip
REACH_MARGIN = 50.0  # m: a pose this close to the reach box edge is flagged near_reach


def _times(timestamp_us: np.ndarray, mode: str) -> tuple[np.ndarray, np.ndarray]:
    """Knot (B, 9) and query (B, 41) times [us] relative to t0, float32 (exact: < 2^24)."""
    from cfjax.navsim.metric_cache import navsim_times_us

    t0 = np.asarray(timestamp_us, np.int64)
    if mode == "navsim":
        knots, queries = navsim_times_us(t0)
        knots, queries = knots - t0[:, None], queries - t0[:, None]
    elif mode == "ideal":
        knots = np.broadcast_to(500_000 * np.arange(9), (len(t0), 9))
        queries = np.broadcast_to(100_000 * np.arange(41), (len(t0), 41))
    else:
        raise ValueError(f"--times: {mode!r}, wanted 'navsim' or 'ideal'")
    return knots.astype(np.float32), queries.astype(np.float32)


def _fill(batch: dict, size: int) -> tuple[dict, int]:
    """The batch filled up to `size` rows with copies of its first (one static shape for
    every batch, so one compilation); returns (batch, real rows)."""
    real = len(batch["scene_id"])
    if real == size:
        return batch, real
    return {k: np.concatenate([v, np.repeat(v[:1], size - real, 0)]) for k, v in
            batch.items()}, real  # fmt: skip


def score_batch(batch: dict, poses, times: str = "navsim") -> dict[str, np.ndarray]:
    """cfjax PDM fields (B,) of one chosen trajectory (B, 8, 3) per scene of a packed batch."""
    from cfjax.data.loader import to_pdm_scene
    from cfjax.navsim.crosscheck import score_global

    scene = jax.tree.map(jnp.asarray, to_pdm_scene(batch))
    knots, queries = _times(batch["timestamp_us"], times)
    res = score_global(scene, jnp.asarray(poses, jnp.float32)[:, None], jnp.asarray(knots),
                       jnp.asarray(queries), jnp.asarray(batch["reference_states"]))  # fmt: skip
    return {n: np.asarray(getattr(res, n))[:, 0].astype(np.float64)
            for n in (*SUBSCORES, "progress_raw")}  # fmt: skip


def evaluate_packed(
    data: str | os.PathLike,
    planner: tuple | None = None,
    num_steps: int = 10,
    batch_size: int = 16,
    split: str | None = None,
    times: str = "navsim",
    inputs=None,
) -> dict:
    """Plan and score every scene of a packed split.

    planner: (graphdef, state) of a ChainFlow (`cfjax.models.chainflow.plan`, `num_steps`
    DDIM steps), or None for constant velocity. inputs: the shard groups the planner reads
    (`cfjax.data.loader.SceneInputs`, `cfjax.training.pipeline.scene_inputs` of its run;
    None: no VLM states, no cameras). Returns {"token" (N,), "poses" (N, 8, 3),
    each sub-score (N,), "near_reach" (N,), "failed" {token: why}, "skipped" {token: why},
    "split", "manifest"}; N counts the scored tokens.
    """
    from cfjax.data.loader import SceneInputs, make_iterator, pad_config
    from cfjax.data.navsim import read_packed_manifest, split_info
    from cfjax.training.evaluate import _plan_jit, constant_velocity

    data = str(data)
    manifest = read_packed_manifest(data)
    nav = manifest["navsim"]
    splits = sorted(manifest["splits"])
    if split is None:
        if len(splits) != 1:
            raise ValueError(f"{data}: splits {splits}; pass --split")
        split = splits[0]
    if split not in manifest["splits"]:
        raise ValueError(f"{data}: no split {split!r} (it has {splits})")
    if not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"--batch-size: {batch_size!r}, wanted an integer >= 1")
    inputs = SceneInputs(vlm=False) if inputs is None else inputs
    pad = pad_config(manifest, read_vlm=bool(inputs.vlm))
    n_scenes = int(manifest["splits"][split]["scenes"])
    size = max(1, min(batch_size, n_scenes))
    it = make_iterator(os.path.join(data, split), size, pad=pad, shuffle=False, num_epochs=1,
                       drop_remainder=False, on_bad_scene="skip", inputs=inputs)  # fmt: skip
    skipped = {t: "failed in the pack (see the packed set's failures.jsonl)"
               for t in split_info(manifest, split)["failed_tokens"]}  # fmt: skip
    for why in it.skipped_scenes:
        skipped[f"scene-{len(skipped)}"] = f"skipped by the loader: {why}"
    reach = float(nav["reach_m"])
    rows: dict[str, list] = {}
    failed: dict[str, str] = {}
    for batch in it:
        batch, real = _fill(batch, size)
        if planner is None:
            poses = np.asarray(constant_velocity(jnp.asarray(batch["ego_status"])))
        else:
            dev = {k: jnp.asarray(v) for k, v in batch.items()}
            poses = np.asarray(_plan_jit(planner[0], planner[1], dev, num_steps).trajectory)
        scores = score_batch(batch, poses, times)
        tokens = [decode_token(t) for t in batch["token"][:real]]
        finite = np.isfinite(poses).all(axis=(1, 2))
        near = (np.abs(poses[..., :2]) > reach - REACH_MARGIN).any(axis=(1, 2))
        for i, t in enumerate(tokens):
            if not finite[i]:
                failed[t] = "non-finite planned poses"
                continue
            rows.setdefault("token", []).append(t)
            rows.setdefault("poses", []).append(poses[i].astype(np.float32))
            rows.setdefault("near_reach", []).append(bool(near[i]))
            for n, v in scores.items():
                rows.setdefault(n, []).append(v[i])
    out = {k: np.asarray(v) for k, v in rows.items()}
    if not rows:
        out = {"token": np.zeros((0,), "<U16"), "poses": np.zeros((0, 8, 3), np.float32),
               "near_reach": np.zeros((0,), bool),
               **{n: np.zeros((0,)) for n in (*SUBSCORES, "progress_raw")}}  # fmt: skip
    out.update(failed=failed, skipped=skipped, split=split, manifest=manifest)
    return out


def summary_markdown(result: dict, title: str) -> str:
    """The report: counts, the mean of each sub-score (in %), the failed / skipped tokens."""
    n = len(result["token"])
    total = n + len(result["failed"]) + len(result["skipped"])
    lines = [f"# {title}", "",
             f"N = {total} tokens of split {result['split']}: {n} scored, "
             f"{len(result['failed'])} failed, {len(result['skipped'])} skipped; the means "
             f"are over the {n} scored tokens. {int(np.sum(result['near_reach']))} plans come "
             f"within {REACH_MARGIN:g} m of the reach box edge (near_reach).", "",
             "| " + " | ".join(s.upper() if s != "comfort" else "C" for s in SUBSCORES)
             + " | scored |", "|" + "---:|" * (len(SUBSCORES) + 1)]  # fmt: skip
    means = [f"{100 * float(np.mean(result[s])):.2f}" if n else "-" for s in SUBSCORES]
    lines.append("| " + " | ".join(means) + f" | {n} |")
    for what in ("failed", "skipped"):
        if result[what]:
            lines += ["", f"{what} tokens:"] + [f"- {t}: {why}" for t, why in
                                                 sorted(result[what].items())]  # fmt: skip
    return "\n".join(lines) + "\n"


def write_outputs(result: dict, out: str | os.PathLike, meta: dict, title: str) -> None:
    """predictions.npz, cfjax_scores.npz and cfjax_scores.md into `out` (atomic each)."""
    from cfjax.navsim.predictions import write_predictions

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_predictions(out / "predictions.npz", result["token"], result["poses"], meta=meta)
    arrays = {"token": result["token"].astype("<U16"),
              "near_reach": result["near_reach"].astype(bool),
              **{NAVSIM_NAMES[n]: result[n].astype(np.float64) for n in SUBSCORES},
              "progress_raw": result["progress_raw"].astype(np.float64),
              "failed_token": np.array(sorted(result["failed"]), dtype="<U64"),
              "skipped_token": np.array(sorted(result["skipped"]), dtype="<U64"),
              "meta": np.asarray(json.dumps(meta, sort_keys=True))}  # fmt: skip
    tmp = out / f"cfjax_scores.npz.tmp{os.getpid()}.npz"
    np.savez(tmp, **arrays)
    os.replace(tmp, out / "cfjax_scores.npz")
    tmp = out / f"cfjax_scores.md.tmp{os.getpid()}"
    tmp.write_text(summary_markdown(result, title))
    os.replace(tmp, out / "cfjax_scores.md")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m cfjax.navsim.evaluate",
                                description=__doc__.split("\n\n")[0])  # fmt: skip
    p.add_argument("run_dir", nargs="?", default=None, help="run folder (cfjax.load_planner)")
    p.add_argument("--data", required=True, help="packed NAVSIM set (cfjax.data.navsim pack)")
    p.add_argument("--out", default=None, help="output folder (default RUN_DIR/navsim/SPLIT)")
    p.add_argument("--split", default=None, help="split of the packed set (default: its only)")
    p.add_argument("--ddim-steps", type=int, default=0, help="DDIM steps; 0: the run's own")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument(
        "--times",
        choices=("navsim", "ideal"),
        default="navsim",
        help="interpolation time grid of the score (navsim's truncated us grid)",
    )
    p.add_argument(
        "--constant-velocity",
        action="store_true",
        help="plan with the constant-velocity baseline (no run folder)",
    )
    args = p.parse_args(argv)
    start = time.time()
    try:
        if args.constant_velocity == (args.run_dir is not None):
            raise ValueError("give a RUN_DIR or --constant-velocity (exactly one)")
        if args.ddim_steps < 0:
            raise ValueError(f"--ddim-steps: {args.ddim_steps}, wanted >= 0")
        if args.out is None and args.run_dir is None:
            raise ValueError("--constant-velocity needs --out")
        from cfjax.data.navsim import read_packed_manifest

        splits = sorted(read_packed_manifest(args.data)["splits"])
        if args.split is not None and args.split not in splits:
            raise ValueError(f"{args.data}: no split {args.split!r} (it has {splits})")
        planner, steps, inputs = None, 0, None
        meta = {"method": "constant_velocity", "data": os.path.abspath(args.data),
                "times": args.times}  # fmt: skip
        if args.run_dir is not None:
            import cfjax
            from cfjax.training.pipeline import check_fits, scene_inputs

            cfjax.enable_compilation_cache()
            graphdef, state, config = cfjax.load_planner(args.run_dir)
            check_fits(config, read_packed_manifest(args.data),
                       Path(args.data) / "manifest.json")  # fmt: skip
            inputs = scene_inputs(config, config.model)
            steps = args.ddim_steps or config.model.ddim_steps
            planner = (graphdef, state)
            meta.update(method=config.name, run_dir=os.path.abspath(args.run_dir),
                        ddim_steps=steps)  # fmt: skip
        result = evaluate_packed(args.data, planner, steps, args.batch_size, args.split,
                                 args.times, inputs)  # fmt: skip
        meta.update(split=result["split"],
                    tokens_sha256=result["manifest"]["navsim"]["splits"][result["split"]][
                        "tokens_sha256"])  # fmt: skip
        out = args.out or os.path.join(args.run_dir, "navsim", result["split"] + (
            f"_ddim{args.ddim_steps}" if args.ddim_steps else ""))  # fmt: skip
        title = f"cfjax PDM score of {meta['method']} on {result['split']} ({args.data})"
        write_outputs(result, out, meta, title)
    except (FileNotFoundError, ValueError, DataError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    n = len(result["token"])
    pdms = f"{100 * float(np.mean(result['pdms'])):.2f}" if n else "-"
    print(f"navsim evaluate {meta['method']} on {result['split']}: N = "
          f"{n + len(result['failed']) + len(result['skipped'])} tokens, {n} scored "
          f"(PDMS {pdms} over them), {len(result['failed'])} failed, "
          f"{len(result['skipped'])} skipped ({time.time() - start:.1f} s) -> {out}")  # fmt: skip
    for what in ("failed", "skipped"):
        for t, why in sorted(result[what].items()):
            print(f"  {what}: {t}: {why}")
    return 1 if result["failed"] or result["skipped"] else 0


if __name__ == "__main__":
    sys.exit(main())
