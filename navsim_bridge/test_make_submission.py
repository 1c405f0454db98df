"""Hand-run tests of make_submission.py in the navsim env (not in CI: they need navsim).

    ~/navsim-env/bin/python navsim_bridge/test_make_submission.py FIXTURE_DIR WORK_DIR [--all]

FIXTURE_DIR is shared/fixtures/navsim_bridge. Its metric caches are npz exports, and navsim's
scorer reads lzma pickles of `MetricCache`, so step 0 rebuilds those pickles from the npz
arrays with navsim's and nuPlan's own classes (EgoState, InterpolatedTrajectory, PDMPath,
PDMDrivableMap, PDMObservation of PDMOccupancyMaps, Agent / StaticObject, `MetricCache.dump`)
and writes the metadata CSV in the layout of nuPlan's `save_cache_metadata`. The rebuild is
exact for everything the npz holds (raw polygon corners, rings, states, times). One member is
not in the npz: a track's first-seen box heading (`unique_objects[token].box.center.heading`,
used by the TTC and collision-type checks); it is taken from the first-seen box's corners
(FL - RL) and may differ from navsim's by rounding. Step 0 checks the rebuild by reading it
back with export.py's metric-cache stage and comparing every array with the fixture's npz.

Then, on submission_check/predictions.npz:
1. a submission pickle is written; it loads with navsim's classes, has the documented keys and
   the same float32 poses with Trajectory's default sampling; the report says N and 0
   fallbacks;
2. navsim's unmodified run_pdm_score_from_submission.py scores it (through --score) and its CSV
   equals the fixture's navsim_pdm_score_from_submission.csv; on a hand-written pickle that
   lacks a token, the script crashes without a CSV and --score reports exit 3;
3. a missing token is an error naming it; with --constant-velocity-fallback --logs it is
   filled with the constant-velocity trajectory of the log's frame-3 ego velocity, printed and
   listed in the report;
4. extra and duplicate tokens, non-finite poses, a bad pose shape and disagreeing token
   sources are errors naming the tokens;
5. with --all: all 43 scenes, every candidate of one kind (`expert`), scored by navsim and
   cross-checked with compare_scores.py against navsim_scores.npz.
Prints one line per check; exits non-zero on the first failure.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import pickle
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import export  # noqa: E402  (navsim_bridge/export.py: its metric-cache reader)
import make_submission as M  # noqa: E402

FIELDS = (
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "ego_progress",
    "time_to_collision_within_bound",
    "comfort",
    "driving_direction_compliance",
    "score",
)


# --------------------------------------------------------------------------- step 0: caches


def rebuild_metric_cache(npz: Path, root: Path):
    """The lzma MetricCache pickle of a fixture npz export, at navsim's path under root."""
    from navsim.planning.metric_caching.metric_cache import MetricCache
    from navsim.planning.simulation.planner.pdm_planner.observation.pdm_observation import (
        PDMObservation,
    )
    from navsim.planning.simulation.planner.pdm_planner.observation.pdm_occupancy_map import (
        PDMDrivableMap,
        PDMOccupancyMap,
    )
    from navsim.planning.simulation.planner.pdm_planner.utils.pdm_path import PDMPath
    from nuplan.common.actor_state.agent import Agent
    from nuplan.common.actor_state.ego_state import EgoState
    from nuplan.common.actor_state.oriented_box import OrientedBox
    from nuplan.common.actor_state.scene_object import SceneObjectMetadata
    from nuplan.common.actor_state.state_representation import StateSE2, StateVector2D, TimePoint
    from nuplan.common.actor_state.static_object import StaticObject
    from nuplan.common.actor_state.tracked_objects_types import TrackedObjectType
    from nuplan.common.actor_state.vehicle_parameters import get_pacifica_parameters
    from nuplan.common.maps.maps_datatypes import SemanticMapLayer
    from nuplan.planning.simulation.trajectory.interpolated_trajectory import InterpolatedTrajectory
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling
    from shapely.geometry import MultiPolygon, Polygon

    with np.load(npz, allow_pickle=False) as z:
        a = {k: z[k] for k in z.files}
    token, log_name = str(a["token"]), str(a["log_name"])
    vehicle = get_pacifica_parameters()

    def ego(s, t_us):  # s = ego_state_to_state_array layout
        return EgoState.build_from_rear_axle(
            StateSE2(*s[:3]), StateVector2D(*s[3:5]), StateVector2D(*s[5:7]),
            tire_steering_angle=float(s[7]), time_point=TimePoint(int(t_us)),
            vehicle_parameters=vehicle, angular_vel=float(s[9]), angular_accel=float(s[10]),
            tire_steering_rate=float(s[8]),
        )  # fmt: skip

    ego_state = ego(a["ego_state"], a["timestamp_us"])
    trajectory = InterpolatedTrajectory(
        [ego(s, t) for s, t in zip(a["trajectory_sampled_states"], a["trajectory_sampled_time_us"])]
    )
    centerline = PDMPath([StateSE2(*s) for s in a["centerline_states_se2"]])
    # drivable map: rings -> (Multi)Polygons per object
    offs = np.concatenate([[0], np.cumsum(a["drivable_area_map_ring_num_vertices"])])
    parts: dict[int, list] = {}
    for r, (o, _part, ext) in enumerate(zip(a["drivable_area_map_ring_object"],
                                        a["drivable_area_map_ring_part"],
                                        a["drivable_area_map_ring_is_exterior"])):  # fmt: skip
        ring = a["drivable_area_map_ring_vertices"][offs[r] : offs[r + 1]]
        obj = parts.setdefault(int(o), [])
        if ext:
            obj.append([ring, []])
        else:
            obj[-1][1].append(ring)
    geoms = []
    for i, kind in enumerate(a["drivable_area_map_geom_type"]):
        polys = [Polygon(shell, holes) for shell, holes in parts[i]]
        geoms.append(MultiPolygon(polys) if kind == "MultiPolygon" else polys[0])
    drivable = PDMDrivableMap(
        [str(t) for t in a["drivable_area_map_tokens"]],
        [SemanticMapLayer(int(v)) for v in a["drivable_area_map_map_types"]],
        np.array(geoms, dtype=object),
    )
    # observation: the 51 occupancy maps from the raw corners; first-seen objects
    tracks = [str(t) for t in a["observation_tokens"]]
    unique = {}
    for j, t in enumerate(tracks):
        first = int(np.flatnonzero(a["observation_present"][j])[0])
        x, y, h, length, width = a["observation_box"][j, first]
        box = OrientedBox(StateSE2(x, y, h), length, width, 1.5)
        meta = SceneObjectMetadata(int(a["timestamp_us"]), t, j, t)
        kind = TrackedObjectType(int(a["unique_objects_type"][j]))
        if a["unique_objects_is_agent"][j]:
            unique[t] = Agent(kind, box, StateVector2D(*a["unique_objects_velocity"][j]), meta)
        else:
            unique[t] = StaticObject(kind, box, meta)
    maps = []
    for step in range(a["observation_present"].shape[1]):
        idx = np.flatnonzero(a["observation_present"][:, step])
        maps.append(
            PDMOccupancyMap(
                [tracks[j] for j in idx], [Polygon(a["observation_corners"][j, step]) for j in idx]
            )
        )
    obs = PDMObservation(TrajectorySampling(num_poses=50, interval_length=0.1),
                         TrajectorySampling(num_poses=40, interval_length=0.1), 100,
                         observation_sample_res=1)  # fmt: skip
    assert len(maps) == obs._observation_samples + 1
    obs._occupancy_maps, obs._unique_objects = maps, unique
    obs._collided_track_ids, obs._initialized = [], True
    path = export.metric_cache_path(root, log_name, token)
    MetricCache(path, trajectory, ego_state, obs, centerline,
                [str(t) for t in a["route_lane_ids"]], drivable).dump()  # fmt: skip
    return path


def build_caches(fixture: Path, tokens: list[str], root: Path) -> dict:
    """Rebuild the caches of `tokens` under root with metadata; max |diff| of the re-export."""
    entries, worst = [], {}
    for t in tokens:
        npz = fixture / "metric_cache" / f"{t}.npz"
        path = rebuild_metric_cache(npz, root)
        entries.append(str(path))
        got = export.export_metric_cache(t, path)
        with np.load(npz, allow_pickle=False) as z:
            for name, v in got.items():
                want = z["timestamp_us"] if name == "cache_time_us" else z[name]
                assert v.shape == want.shape, (t, name, v.shape, want.shape)
                if v.dtype.kind in "fi":
                    d = float(np.abs(v.astype(float) - want.astype(float)).max()) if v.size else 0
                    worst[name] = max(worst.get(name, 0.0), d)
                else:
                    assert (v == want).all(), (t, name)
    # the layout of nuPlan's save_cache_metadata (a `file_name` column; not imported: it
    # pulls psutil, which the bridge env does not install)
    (root / "metadata").mkdir(parents=True, exist_ok=True)
    (root / "metadata" / f"{root.name}_metadata_node_0.csv").write_text(
        "file_name\n" + "".join(f"{e}\n" for e in entries)
    )
    return worst


def check_rebuild(worst: dict) -> str:
    """Every re-exported array equals the fixture's; observation_box (derived from the
    corners by the exporter) to rounding."""
    bad = {k: v for k, v in worst.items() if v > (1e-12 if k == "observation_box" else 0)}
    assert not bad, f"the rebuilt caches differ from the fixture: {bad}"
    off = ", ".join(f"{k} {v:.1e}" for k, v in worst.items() if v)
    return f"all {len(worst)} numeric arrays identical" + (f" except {off}" if off else "")


# --------------------------------------------------------------------------- helpers


def run(*argv: str) -> tuple[int, str, str]:
    """make_submission.main in-process; (exit status, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = M.main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


def expect_error(what: str, needles: list[str], *argv) -> None:
    rc, out, err = run(*argv)
    assert rc == 2, (what, rc, out, err)
    missing = [n for n in needles if n not in err]
    assert not missing, (what, missing, err)
    print(f"   {what}: exit 2, {err.strip()[:160]}")


def write_npz(path: Path, token, poses) -> Path:
    np.savez(path, token=np.asarray(token, dtype=str), poses=np.asarray(poses))
    return path


def read_csv(path: Path) -> dict[str, dict]:
    with open(path, newline="") as fh:
        return {r["token"]: r for r in csv.DictReader(fh)}


def compare_csv(got: Path, want: Path) -> float:
    a, b = read_csv(got), read_csv(want)
    assert list(a) == list(b), f"CSV token rows differ: {list(a)} vs {list(b)}"
    worst = 0.0
    for t in a:
        assert a[t]["valid"] == b[t]["valid"] == "True", t
        for f in FIELDS:
            worst = max(worst, abs(float(a[t][f]) - float(b[t][f])))
    return worst


# --------------------------------------------------------------------------- main


def main() -> int:
    fixture, work = Path(sys.argv[1]), Path(sys.argv[2])
    run_all = "--all" in sys.argv[3:]
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    sub = fixture / "submission_check"
    preds = sub / "predictions.npz"
    with np.load(preds, allow_pickle=False) as z:
        tokens, poses = [str(t) for t in z["token"]], z["poses"]
    n = len(tokens)
    start = time.time()

    cache = work / "metric_cache"
    worst = check_rebuild(build_caches(fixture, tokens, cache))
    print(
        f"0. rebuilt {n} lzma metric caches from the npz exports; export.py's metric-cache "
        f"stage reads them back equal to the fixture ({worst}): ok"
    )

    # 1. the submission pickle
    out = work / "submission.pkl"
    rc, so, se = run(preds, "--out", out, "--metric-cache", cache, "--team-name", "cfjax test",
                     "--authors", "A. B.", "--email", "a@b.c", "--institution", "X",
                     "--country", "Y")  # fmt: skip
    assert rc == 0, (rc, so, se)
    assert f"N = {n} tokens x 1 seed(s), 0 constant-velocity fallbacks" in so, so
    from navsim.common.dataclasses import Trajectory
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

    with open(out, "rb") as fh:
        s = pickle.load(fh)
    keys = ["team_name", "authors", "email", "institution", "country / region", "predictions"]
    assert list(s) == keys and s["team_name"] == "cfjax test" and s["country / region"] == "Y"
    assert len(s["predictions"]) == 1 and sorted(s["predictions"][0]) == sorted(tokens)
    default = TrajectorySampling(time_horizon=4, interval_length=0.5)
    for i, t in enumerate(tokens):
        traj = s["predictions"][0][t]
        assert type(traj) is Trajectory and traj.trajectory_sampling == default
        assert traj.poses.dtype == np.float32 and np.array_equal(traj.poses, poses[i]), t
    rep = json.loads(out.with_name(out.name + ".report.json").read_text())
    assert rep["num_tokens"] == n and rep["seeds"][0]["fallbacks"] == []
    print(
        f"1. submission of {n} tokens: keys {keys}, navsim Trajectory float32 (8, 3), "
        f"default sampling, poses equal to predictions.npz: ok"
    )
    print("   stdout: " + so.strip().splitlines()[-1])

    # 2. navsim's scorer on it
    rc, so, se = run(preds, "--out", out, "--metric-cache", cache, "--score", work / "score")
    assert rc == 0, (rc, so, se)
    got = sorted((work / "score").glob("*.csv"))[-1]
    d = compare_csv(got, sub / "navsim_pdm_score_from_submission.csv")
    assert d <= 1e-12, d
    print(
        f"2. run_pdm_score_from_submission.py on the rebuilt caches: {got.name} equals the "
        f"fixture's CSV ({n} tokens + average, max |diff| {d:.1e}): ok"
    )
    print("   " + [ln for ln in so.splitlines() if ln.startswith("navsim PDMS")][0])

    # 2b. navsim's scorer on a pickle that lacks a token (written by hand): it crashes
    with open(out, "rb") as fh:
        short = pickle.load(fh)
    del short["predictions"][0][tokens[0]]
    with open(work / "short.pkl", "wb") as fh:
        pickle.dump(short, fh)
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = M.score(work / "short.pkl", cache, work / "score_short", tokens[1:])
    assert rc == 3 and "navsim scoring FAILED" in buf.getvalue(), buf.getvalue()
    assert not list((work / "score_short").glob("*.csv"))
    print(
        f"   a pickle without {tokens[0]}: navsim's scorer exits without a CSV, reported as "
        "exit 3: ok"
    )

    # 3. a missing token
    drop = tokens[2]
    keep = [i for i, t in enumerate(tokens) if t != drop]
    part = write_npz(work / "missing.npz", [tokens[i] for i in keep], poses[keep])
    expect_error("missing token", [drop, "1 of the split's 6 tokens", "--constant-velocity"],
                 part, "--out", work / "m.pkl", "--metric-cache", cache)  # fmt: skip
    rc, so, se = run(part, "--out", work / "fb.pkl", "--metric-cache", cache,
                     "--constant-velocity-fallback", "--logs", fixture / "logs",
                     "--score", work / "score_fb")  # fmt: skip
    assert rc == 0, (rc, so, se)
    assert f"fallback: {drop}" in so and "1 constant-velocity fallbacks" in so, so
    rep = json.loads((work / "fb.pkl.report.json").read_text())
    fb = rep["seeds"][0]["fallbacks"]
    assert [f["token"] for f in fb] == [drop], fb
    with open(work / "fb.pkl", "rb") as fh:
        cv = pickle.load(fh)["predictions"][0][drop].poses
    frames = [f for p in (fixture / "logs").glob("*.pkl") for f in [pickle.loads(p.read_bytes())]
              if f[3]["token"] == drop][0]  # fmt: skip
    v = np.hypot(*frames[3]["ego_dynamic_state"][:2])
    want = np.stack([0.5 * np.arange(1, 9) * v, np.zeros(8), np.zeros(8)], -1)
    assert np.abs(cv - want).max() < 1e-5 and abs(fb[0]["speed_mps"] - v) < 1e-6
    with np.load(fixture / "navsim_scores.npz", allow_pickle=False) as z:
        row = [str(t) for t in z["token"]].index(drop)
        col = [str(c) for c in z["candidate_name"]].index("constant_velocity")
        cv_fixture = z["candidate_poses"][row, col]
        cv_score = float(z["score"][row, col])
    csv_fb = read_csv(sorted((work / "score_fb").glob("*.csv"))[-1])
    print(
        f"3. missing {drop}: error without the fallback; with it, filled at |v| = {v:.3f} m/s "
        f"(log frame 3), printed, in the report, scored by navsim: ok"
    )
    print(
        f"   CV poses vs the fixture's constant_velocity candidate: max |diff| "
        f"{np.abs(cv - cv_fixture).max():.1e}; navsim score {float(csv_fb[drop]['score']):.6f} "
        f"vs fixture {cv_score:.6f}"
    )
    print("   " + [ln for ln in so.splitlines() if ln.startswith("  fallback")][0].strip())

    # 4. bad inputs
    print("4. bad inputs:")
    extra = "0123456789abcdef"
    more = write_npz(work / "extra.npz", tokens + [extra], np.concatenate([poses, poses[:1]]))
    expect_error("extra token", [extra, "not in the split"], more, "--out", work / "x.pkl",
                 "--metric-cache", cache)  # fmt: skip
    dup = write_npz(work / "dup.npz", tokens + [tokens[1]], np.concatenate([poses, poses[1:2]]))
    expect_error("duplicate token", [tokens[1], "duplicate"], dup, "--out", work / "x.pkl",
                 "--metric-cache", cache)  # fmt: skip
    bad = poses.copy()
    bad[4, 3, 2] = np.nan
    expect_error("non-finite pose", [tokens[4], "non-finite"],
                 write_npz(work / "nan.npz", tokens, bad), "--out", work / "x.pkl",
                 "--metric-cache", cache)  # fmt: skip
    expect_error("bad shape", ["(6, 8, 3)"], write_npz(work / "shape.npz", tokens, poses[:, :6]),
                 "--out", work / "x.pkl", "--metric-cache", cache)  # fmt: skip
    expect_error("bad token string", ["'ABC'"], write_npz(work / "tok.npz", ["ABC"] + tokens[1:],
                 poses), "--out", work / "x.pkl", "--metric-cache", cache)  # fmt: skip
    (work / "tokens.txt").write_text("\n".join(tokens[:-1]) + "\n")
    expect_error(
        "token sources disagree",
        [tokens[-1], "disagree"],
        preds,
        "--out",
        work / "x.pkl",
        "--metric-cache",
        cache,
        "--tokens",
        work / "tokens.txt",
    )
    expect_error("fallback without logs", [drop, "--logs"], part, "--out", work / "x.pkl",
                 "--metric-cache", cache, "--constant-velocity-fallback")  # fmt: skip
    expect_error("no token source", ["no token source"], preds, "--out", work / "x.pkl")
    assert not (work / "x.pkl").exists()
    rc, so, se = run(preds, "--out", work / "navtest.pkl", "--split", "navtest")
    assert rc == 2 and "6 tokens are not in the split" in se, se
    print(
        "   --split navtest reads navsim's navtest token list: the fixture's tokens are "
        "extra: exit 2: ok"
    )

    if run_all:
        full = work / "all"
        full.mkdir()
        with np.load(fixture / "navsim_scores.npz", allow_pickle=False) as z:
            all_tokens = [str(t) for t in z["token"]]
            col = [str(c) for c in z["candidate_name"]].index("expert")
            write_npz(full / "predictions.npz", all_tokens, z["candidate_poses"][:, col])
            np.savez(
                full / "cfjax_scores.npz",
                token=np.array(all_tokens),
                **{f: z[f][:, col] for f in FIELDS},
            )  # navsim's own values, as cfjax's
        t0 = time.time()
        check_rebuild(build_caches(fixture, all_tokens, full / "metric_cache"))
        rc, so, se = run(
            full / "predictions.npz",
            "--out",
            full / "submission.pkl",
            "--metric-cache",
            full / "metric_cache",
            "--score",
            full / "score",
        )
        assert rc == 0, (rc, so, se)
        got = sorted((full / "score").glob("*.csv"))[-1]
        cmp = subprocess.run(
            [
                sys.executable,
                str(HERE / "compare_scores.py"),
                str(got),
                str(full / "cfjax_scores.npz"),
            ],
            capture_output=True,
            text=True,
        )
        print(
            f"5. all {len(all_tokens)} scenes, candidate 'expert' ({time.time() - t0:.0f} s): "
            + [ln for ln in so.splitlines() if ln.startswith("navsim PDMS")][0]
        )
        print("   compare_scores.py vs navsim_scores.npz: " + cmp.stdout.strip().splitlines()[-1])
        assert cmp.returncode == 0, cmp.stdout
    print(f"all checks passed ({time.time() - start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
