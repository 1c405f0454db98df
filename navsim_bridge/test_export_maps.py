"""Hand-run tests of export.py's optional map input (--maps, group "map") in the navsim env
(not in CI: they need navsim and nuplan-devkit; no nuPlan map is needed).

    ~/navsim-env/bin/python navsim_bridge/test_export_maps.py FIXTURE_DIR WORK_DIR

FIXTURE_DIR is shared/fixtures/navsim_bridge; WORK_DIR is wiped and rebuilt. There is no real
nuPlan map here, so, as the fixture itself was built, a duck-typed map stands in for nuPlan's:
the function navsim's `NavSimScenario.map_api` calls, `navsim_scenario.get_maps_api` (nuPlan's
map_factory), is monkeypatched in the exporter's process to return `FakeMap`, built from NT = 8
fixture scenes:
- per scene, every LANE / LANE_CONNECTOR object of its metric cache's drivable map, with its
  polygon (the cache's rings) and a known baseline: the route centreline's vertices inside the
  polygon for on-route lanes, else the polygon's exterior ring as an open polyline; speed
  limits cycle 13.9 / None / 11.1 m/s;
- an "edge" lane 200 m east of the ego (inside the default 213 m query square; speed limit 0)
  and a "far" lane 243 m east (outside it);
- the fixture's scenes are separate worlds placed in one UTM frame, so the fake map answers a
  query with the objects of the scene whose frame-3 ego is at the query point (the fixture's
  generator had one fake map per scene), selected as NuPlanMap does: polygon meets the square;
- bad inputs: one token's log names an unknown map, one scene has a lane with a NaN baseline
  vertex, one a lane connector whose `baseline_path` raises (a missing baseline row).
Checks:
0. `staging_inputs.map_arrays` refuses a 1-point baseline, a negative / infinite / NaN speed
   limit, an unknown layer and an object given twice, naming the field;
1. export with --metric-cache --maps: the printed counts, and every exported scene's "map"
   arrays equal the fake map's objects byte for byte (ids, layers, vertex counts, float64
   baselines, speed limits with NaN for None), sorted by (id, layer); the query (every call
   recorded by the fake) is at the log's frame-3 rear axle, equal to the metric cache's
   ego_state (x, y), with radius 213 and the layers [LANE, LANE_CONNECTOR];
2. each bad input is one failures.jsonl entry (stage "map", file, field), and the manifest
   lists the groups, the map version / radius and the failed tokens;
3. resume: a rerun skips every shard (bytes identical); a staging folder written without
   --maps is redone with --maps (then byte-identical to the first export), and redone again
   with another --map-radius (100 m: the edge lane is gone);
4. a maps folder without the versions json, one without the map.gpkg, and one whose four
   map.gpkg files are no GeoPackages (read by nuPlan's own GPKGMapsDB, not the fake: pyogrio's
   DataSourceError) fail every token at stage "map", naming the file; a --maps path that is no
   folder stops the run (exit 2).
Not checked (no nuPlan map here): nuPlan's NuPlanMap on a real GeoPackage; the attributes the
exporter reads (`id`, `baseline_path.discrete_path`, `speed_limit_mps`) are those of
nuplan-devkit's NuPlanLane / NuPlanLaneConnector sources.
Prints one line per check; exits non-zero on the first failure.
"""

from __future__ import annotations

import json
import pickle
import shutil
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import staging_inputs as SI  # noqa: E402
import test_make_submission as TMS  # noqa: E402  (its metric-cache rebuild)
from test_export_inputs import digest, load_staging  # noqa: E402  (one staging reader)

NT = 8
LOCATION = "us-nv-las-vegas-strip"  # the fixture's logs say "las_vegas" (NavSimScenario's name)
MAP_SUBVERSION = "fake.1"
LANE, CONNECTOR = SI.MAP_LAYERS["LANE"], SI.MAP_LAYERS["LANE_CONNECTOR"]
SPEEDS = (13.9, None, 11.1)
EDGE, FAR = 200.0, 243.0  # m east of the ego: inside / outside the 213 m query square


# --------------------------------------------------------------------------- the fake map


class FakePolyline:
    def __init__(self, xyh):
        from nuplan.common.actor_state.state_representation import StateSE2

        self.discrete_path = [StateSE2(float(x), float(y), float(h)) for x, y, h in xyh]


class FakeLane:
    """The attributes of nuPlan's NuPlanLane / NuPlanLaneConnector the exporter reads."""

    def __init__(self, obj: dict):
        self.id = obj["id"]
        self._obj = obj

    @property
    def baseline_path(self):
        if self._obj.get("broken") == "raise":  # nuPlan: get_row_with_value finds no row
            raise KeyError(f"no baseline_paths row with lane_connector_fid {self.id}")
        return FakePolyline(self._obj["baseline"])

    @property
    def speed_limit_mps(self):
        return self._obj["speed"]


class FakeMap:
    """`get_proximal_map_objects` of one map location, answered per fixture scene."""

    def __init__(self, scenes: list[dict], queries: Path):
        import shapely

        self.scenes = scenes
        self.queries = queries
        for sc in scenes:
            for o in sc["objects"]:
                o["geometry"] = shapely.MultiPolygon([shapely.Polygon(r) for r in o["rings"]])

    def get_proximal_map_objects(self, point, radius, layers):
        import shapely

        with open(self.queries, "a") as fh:
            fh.write(
                json.dumps(
                    {
                        "x": float(point.x).hex(),
                        "y": float(point.y).hex(),
                        "radius": float(radius),
                        "layers": [ly.name for ly in layers],
                    }
                )
                + "\n"
            )
        near = [
            s
            for s in self.scenes
            if np.abs(np.subtract(s["ego_xy"], (point.x, point.y))).max() < 1e-6
        ]
        assert len(near) == 1, f"no fixture scene at ({point.x}, {point.y})"
        patch = shapely.box(point.x - radius, point.y - radius, point.x + radius, point.y + radius)
        out = defaultdict(list)
        for layer in layers:
            out[layer] = [
                FakeLane(o)
                for o in near[0]["objects"]
                if o["layer"] == layer.value and o["geometry"].intersects(patch)
            ]
        return out


def install_fake_map(spec: Path, queries: Path) -> None:
    """Patch the map factory navsim's NavSimScenario calls (as the fixture was built)."""
    from navsim.planning.scenario_builder import navsim_scenario

    scenes = pickle.loads(spec.read_bytes())
    fake = FakeMap(scenes, queries)

    def get_maps_api(map_root: str, map_version: str, map_name: str):
        assert map_name == LOCATION, map_name
        return fake

    navsim_scenario.get_maps_api = get_maps_api


# --------------------------------------------------------------------------- inputs


def _heading(xy: np.ndarray) -> np.ndarray:
    d = np.diff(xy, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([h, h[-1:]])


def _square_lane(oid: str, centre: np.ndarray, speed) -> dict:
    """A 10 m lane along +x centred at `centre`, its polygon 3 m wide."""
    x, y = centre
    ring = [(x - 5, y - 1.5), (x + 5, y - 1.5), (x + 5, y + 1.5), (x - 5, y + 1.5)]
    base = [(x - 5 + k, y, 0.0) for k in range(11)]
    return {"id": oid, "layer": LANE, "rings": [ring], "baseline": base, "speed": speed}


def scene_objects(npz: Path, k: int) -> tuple[np.ndarray, list[dict]]:
    """(ego (x, y), the fake map objects) of one fixture scene."""
    import shapely

    with np.load(npz, allow_pickle=False) as z:
        ego = z["ego_state"][:2].astype(np.float64)
        counts = z["drivable_area_map_ring_num_vertices"]
        starts = np.concatenate([[0], np.cumsum(counts)])
        verts = z["drivable_area_map_ring_vertices"]
        ring_obj, ext = z["drivable_area_map_ring_object"], z["drivable_area_map_ring_is_exterior"]
        tokens, types = (
            [str(t) for t in z["drivable_area_map_tokens"]],
            z["drivable_area_map_map_types"],
        )
        route = {str(t) for t in z["route_lane_ids"]}
        cl = z["centerline_states_se2"].astype(np.float64)
    objects = []
    for o, (tok, layer) in enumerate(zip(tokens, types)):
        if int(layer) not in (LANE, CONNECTOR):
            continue
        rings = [
            verts[starts[r] : starts[r + 1]].tolist()
            for r in np.flatnonzero(ring_obj == o)
            if ext[r]
        ]
        poly = shapely.MultiPolygon([shapely.Polygon(r) for r in rings])
        inside = cl[shapely.contains_xy(poly, cl[:, 0], cl[:, 1])]
        if tok in route and len(inside) >= 2:
            base = inside
        else:
            xy = np.asarray(rings[0], np.float64)
            base = np.concatenate([xy, _heading(xy)[:, None]], 1)
        objects.append(
            {
                "id": tok,
                "layer": int(layer),
                "rings": rings,
                "baseline": base.tolist(),
                "speed": SPEEDS[len(objects) % 3],
            }
        )
    objects.append(_square_lane(f"9{k:02d}01", ego + [EDGE, 0.0], 0.0))
    objects.append(_square_lane(f"9{k:02d}02", ego + [FAR, 0.0], 5.0))
    return ego, objects


def build_inputs(fixture: Path, work: Path) -> tuple[list[str], dict, dict]:
    """Logs, caches, maps folder and fake map spec in work; (tokens, scenes by token, bad)."""
    logs = {}
    for p in sorted((fixture / "logs").glob("*.pkl")):
        frames = pickle.loads(p.read_bytes())
        logs[frames[3]["token"]] = (p.name, frames)
    tokens = sorted(logs)[:NT]
    TMS.build_caches(fixture, tokens, work / "metric_cache")
    bad = {tokens[2]: "unknown map", tokens[4]: "NaN baseline", tokens[6]: "raising baseline"}
    (work / "logs").mkdir(parents=True)
    scenes = {}
    for k, t in enumerate(tokens):
        name, frames = logs[t]
        if bad.get(t) == "unknown map":
            frames[3]["map_location"] = "us-ca-nowhere"
        (work / "logs" / name).write_bytes(pickle.dumps(frames))
        ego, objects = scene_objects(fixture / "metric_cache" / f"{t}.npz", k)
        if bad.get(t) == "NaN baseline":
            lane = _square_lane(f"9{k:02d}03", ego + [20.0, 0.0], 13.9)
            lane["baseline"][3] = (lane["baseline"][3][0], float("nan"), 0.0)
            objects.append(lane)
        if bad.get(t) == "raising baseline":
            lane = _square_lane(f"9{k:02d}04", ego + [-20.0, 0.0], None)
            lane.update(layer=CONNECTOR, broken="raise")
            objects.append(lane)
        scenes[t] = {
            "token": t,
            "ego_xy": ego.tolist(),
            "objects": objects,
            "log_file": str(work / "logs" / name),
        }
    (work / "fake_map.pkl").write_bytes(pickle.dumps(list(scenes.values())))
    maps = work / "maps"
    (maps / LOCATION / MAP_SUBVERSION).mkdir(parents=True)
    (maps / f"{SI.DEFAULT_MAP_VERSION}.json").write_text(
        json.dumps({LOCATION: {"version": MAP_SUBVERSION}})
    )
    (maps / LOCATION / MAP_SUBVERSION / "map.gpkg").write_bytes(b"not read: the fake map answers")
    return tokens, scenes, bad


# --------------------------------------------------------------------------- checks


def export(*argv, fake: Path | None = None) -> tuple[int, str, str, float]:
    """Run export.py in a subprocess, with the fake map installed if `fake` (WORK) is given."""
    t0 = time.time()
    if fake is None:
        cmd = [sys.executable, str(HERE / "export.py"), *map(str, argv)]
    else:
        code = (
            "import runpy, sys; from pathlib import Path; sys.path.insert(0, sys.argv[1]); "
            "import test_export_maps as T; w = Path(sys.argv[2]); "
            "T.install_fake_map(w / 'fake_map.pkl', w / 'queries.jsonl'); "
            "sys.argv = sys.argv[3:]; runpy.run_path(sys.argv[0], run_name='__main__')"
        )
        cmd = [
            sys.executable,
            "-c",
            code,
            str(HERE),
            str(fake),
            str(HERE / "export.py"),
            *map(str, argv),
        ]
    r = subprocess.run(cmd, capture_output=True, text=True)
    return r.returncode, r.stdout, r.stderr, time.time() - t0


def expected_map(scene: dict, radius: float) -> dict[str, np.ndarray]:
    """What the fake map holds for one scene's query (NuPlanMap's rule: the polygon meets
    the square), in the documented layout, written out here without staging_inputs."""
    import shapely

    x, y = scene["ego_xy"]
    patch = shapely.box(x - radius, y - radius, x + radius, y + radius)
    objs = [
        o
        for o in scene["objects"]
        if shapely.MultiPolygon([shapely.Polygon(r) for r in o["rings"]]).intersects(patch)
    ]
    objs.sort(key=lambda o: (o["id"], o["layer"]))
    return {
        "map_lane_ids": np.array([o["id"] for o in objs]),
        "map_lane_layer": np.array([o["layer"] for o in objs], np.int32),
        "map_lane_num_points": np.array([len(o["baseline"]) for o in objs], np.int32),
        "map_lane_baseline": np.array([p for o in objs for p in o["baseline"]], np.float64),
        "map_lane_speed_limit_mps": np.array(
            [np.nan if o["speed"] is None else o["speed"] for o in objs], np.float64
        ),
        "map_query_xy": np.array(scene["ego_xy"], np.float64),
        "map_query_radius": np.array(radius, np.float64),
    }


def check_map_record(t: str, rec: dict, want: dict) -> None:
    for name, w in want.items():
        a = rec[name]
        assert a.dtype == w.dtype and a.shape == w.shape, (t, name, a.dtype, a.shape, w.shape)
        assert a.tobytes() == w.tobytes(), (t, name)
    assert str(rec["token"]) == t and "ego_state" in rec, t  # the core arrays still there


def check_builder() -> str:
    ok = [
        ("b", LANE, [(0, 0, 0), (1, 0, 0)], 3.0),
        ("a", CONNECTOR, [(0, 0, 0), (0, 1, 1)], None),
        ("a", LANE, [(0, 0, 0), (2, 0, 0), (4, 0, 0)], 0),
    ]
    got = SI.map_arrays("t", ok, (1.0, 2.0), 213.0, "f.gpkg")
    assert got["map_lane_ids"].tolist() == ["a", "a", "b"], got["map_lane_ids"]
    assert got["map_lane_layer"].tolist() == [LANE, CONNECTOR, LANE]
    assert got["map_lane_num_points"].tolist() == [3, 2, 2]
    assert np.isnan(got["map_lane_speed_limit_mps"][1]) and got["map_lane_baseline"].shape == (7, 3)
    assert set(got) == set(SI.MAP_ARRAYS)
    cases = {
        "one vertex": ([("x", LANE, [(0, 0, 0)], 1.0)], "LANE[x].baseline_path.discrete_path"),
        "negative limit": ([("x", LANE, [(0, 0, 0), (1, 0, 0)], -1.0)], "LANE[x].speed_limit_mps"),
        "inf limit": ([("x", LANE, [(0, 0, 0), (1, 0, 0)], np.inf)], "LANE[x].speed_limit_mps"),
        "NaN limit": ([("x", LANE, [(0, 0, 0), (1, 0, 0)], np.nan)], "LANE[x].speed_limit_mps"),
        "layer 5": ([("x", 5, [(0, 0, 0), (1, 0, 0)], 1.0)], "5[x]"),
        "twice": ([("x", LANE, [(0, 0, 0), (1, 0, 0)], 1.0)] * 2, "LANE[x]"),
        "2 columns": (
            [("x", CONNECTOR, [(0, 0), (1, 0)], 1.0)],
            "LANE_CONNECTOR[x].baseline_path.discrete_path",
        ),
    }
    for what, (lanes, field) in cases.items():
        try:
            SI.map_arrays("t", lanes, (0.0, 0.0), 213.0, "f.gpkg")
        except SI.InputError as e:
            assert e.field == field and e.stage == "map" and "f.gpkg" in str(e), (what, e)
        else:
            raise AssertionError(f"{what}: accepted")
    empty = SI.map_arrays("t", [], (0.0, 0.0), 1.0)
    assert empty["map_lane_baseline"].shape == (0, 3) and empty["map_lane_ids"].shape == (0,)
    return f"map_arrays sorts by (id, layer), NaN for None; refuses {', '.join(cases)}"


def read_failures(out: Path) -> list[dict]:
    return [json.loads(ln) for ln in (out / "failures.jsonl").read_text().splitlines()]


def main() -> int:
    fixture, work = Path(sys.argv[1]), Path(sys.argv[2])
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    start = time.time()
    print("0. " + check_builder() + ": ok")

    tokens, scenes, bad = build_inputs(fixture, work)
    out = work / "staging"
    base = [
        "--logs",
        work / "logs",
        "--metric-cache",
        work / "metric_cache",
        "--split",
        "fixture",
        "--shard-size",
        3,
    ]
    full = [*base, "--maps", work / "maps"]
    rc, so, se, dt = export(*full, "--out", out, fake=work)
    n_ok = NT - len(bad)
    line = f"N = {NT} tokens, {n_ok} exported, {len(bad)} failed"
    assert rc == 1 and line in so, (rc, so, se[-3000:])
    recs = load_staging(out)
    assert sorted(recs) == sorted(t for t in tokens if t not in bad), sorted(recs)
    lanes = []
    for t, rec in recs.items():
        want = expected_map(scenes[t], SI.DEFAULT_MAP_RADIUS)
        check_map_record(t, rec, want)
        ids = rec["map_lane_ids"].tolist()
        k = tokens.index(t)
        assert f"9{k:02d}01" in ids and f"9{k:02d}02" not in ids, ids  # edge in, far out
        np.testing.assert_array_equal(rec["map_query_xy"], rec["ego_state"][:2])  # exactly
        lanes.append(len(ids))
    queries = [json.loads(ln) for ln in (work / "queries.jsonl").read_text().splitlines()]
    scene_at = {(s["ego_xy"][0], s["ego_xy"][1]): t for t, s in scenes.items()}
    asked = sorted(scene_at[(float.fromhex(q["x"]), float.fromhex(q["y"]))] for q in queries)
    assert asked == sorted(t for t in tokens if bad.get(t) != "unknown map"), asked
    assert all(q["radius"] == SI.DEFAULT_MAP_RADIUS for q in queries)
    assert all(q["layers"] == ["LANE", "LANE_CONNECTOR"] for q in queries)
    print(
        f"1. export of {NT} scenes with --metric-cache --maps ({dt:.1f} s): '{line}'; the "
        f"{n_ok} exported scenes' 7 map arrays equal the fake map's objects byte for byte "
        f"({min(lanes)}..{max(lanes)} objects a scene), queried at the cache's ego (x, y) "
        f"exactly, radius {SI.DEFAULT_MAP_RADIUS:g}, layers LANE + LANE_CONNECTOR: ok"
    )
    print("   stdout: " + so.strip().splitlines()[0])

    # 2. failures and manifest
    gpkg = str(work / "maps" / LOCATION / MAP_SUBVERSION / "map.gpkg")
    k_nan, k_raise = 4, 6  # build_inputs' bad tokens
    want_fail = {
        "unknown map": (scenes[tokens[2]]["log_file"], "map_location"),
        "NaN baseline": (gpkg, f"LANE[9{k_nan:02d}03].baseline_path.discrete_path"),
        "raising baseline": (gpkg, f"LANE_CONNECTOR[9{k_raise:02d}04].baseline_path.discrete_path"),
    }
    fails = read_failures(out)
    assert sorted(f["token"] for f in fails) == sorted(bad), fails
    for f in fails:
        file, field = want_fail[bad[f["token"]]]
        assert f["stage"] == "map" and f["file"] == file and f["field"] == field, f
        assert f["token"] in f["error"] and file in f["error"] and field in f["error"], f["error"]
        print(
            f"   {bad[f['token']]}: stage map, field {f['field']}, "
            f"{f['error'][len(str(work)) :][:100]}"
        )
    man = json.loads((out / "manifest.json").read_text())
    assert man["exporter_version"] == 3 and man["groups"] == ["map"], man
    assert man["maps"]["version"] == SI.DEFAULT_MAP_VERSION, man["maps"]
    assert man["maps"]["query_radius_m"] == SI.DEFAULT_MAP_RADIUS
    assert sorted(man["failed_tokens"]) == sorted(bad) and len(man["shards"]) == 3
    print(
        f"2. {len(bad)} bad inputs -> failures.jsonl entries with stage map, file and field, "
        f"in the manifest's failed_tokens; manifest groups {man['groups']}, maps "
        f"{man['maps']['version']} r = {man['maps']['query_radius_m']:g} m: ok"
    )

    # 3. resume
    before = digest(out)
    rc, so, se, _ = export(*full, "--out", out, fake=work)
    man = json.loads((out / "manifest.json").read_text())
    assert rc == 1 and all(s["resumed"] for s in man["shards"]) and digest(out) == before, so
    out_b = work / "staging_no_map"
    rc, so, se, _ = export(*base, "--out", out_b)
    assert rc == 0 and f"{NT} exported, 0 failed" in so, (so, se[-2000:])
    with np.load(out_b / "shard_00000.npz", allow_pickle=False) as z:
        assert not any(k.endswith("map_lane_ids") for k in z.files)
    (work / "queries.jsonl").unlink()
    rc, so, se, _ = export(*full, "--out", out_b, fake=work)
    man = json.loads((out_b / "manifest.json").read_text())
    assert rc == 1 and not any(s["resumed"] for s in man["shards"]), man["shards"]
    assert digest(out_b) == before, "redone shards differ from a fresh export"
    rc, so, se, _ = export(*full, "--map-radius", 100, "--out", out_b, fake=work)
    man = json.loads((out_b / "manifest.json").read_text())
    assert rc == 1 and not any(s["resumed"] for s in man["shards"]), man["shards"]
    assert man["maps"]["query_radius_m"] == 100.0
    for t, rec in load_staging(out_b).items():
        check_map_record(t, rec, expected_map(scenes[t], 100.0))
        assert f"9{tokens.index(t):02d}01" not in rec["map_lane_ids"].tolist()
    print(
        "3. rerun: all 3 shards skipped, files byte-identical; a staging folder without the "
        "map group is redone with --maps (then equal to the first export), and again with "
        "--map-radius 100 (the 200 m lane gone, arrays as the fake map's): ok"
    )

    # 4. broken maps folders, read by nuPlan's own code where it gets that far
    two = work / "two_tokens.txt"
    two.write_text(f"{tokens[0]}\n{tokens[1]}\n")
    small = ["--logs", work / "logs", "--tokens", two, "--split", "x"]
    no_json = work / "maps_no_json"
    no_json.mkdir()
    no_gpkg = work / "maps_no_gpkg"
    no_gpkg.mkdir()
    shutil.copy(work / "maps" / f"{SI.DEFAULT_MAP_VERSION}.json", no_gpkg)
    # all four maps listed (nuPlan's GPKGMapsDB opens every location), each file not a GeoPackage
    junk = work / "maps_junk_gpkg"
    junk.mkdir()
    from nuplan.database.maps_db.gpkg_mapsdb import MAP_LOCATIONS

    listed = {loc: {"version": MAP_SUBVERSION} for loc in sorted(MAP_LOCATIONS)}
    (junk / f"{SI.DEFAULT_MAP_VERSION}.json").write_text(json.dumps(listed))
    for loc in MAP_LOCATIONS:
        (junk / loc / MAP_SUBVERSION).mkdir(parents=True)
        (junk / loc / MAP_SUBVERSION / "map.gpkg").write_bytes(b"not a GeoPackage\n" * 64)
    cases = {
        "no versions json": (
            no_json,
            str(no_json / f"{SI.DEFAULT_MAP_VERSION}.json"),
            "map_version",
            "no map versions file",
        ),
        "no map.gpkg": (
            no_gpkg,
            str(no_gpkg / LOCATION / MAP_SUBVERSION / "map.gpkg"),
            "map_location",
            "missing map file",
        ),
        "junk map.gpkg (nuPlan's GPKGMapsDB)": (
            junk,
            str(junk / LOCATION / MAP_SUBVERSION / "map.gpkg"),
            "map_location",
            "nuPlan cannot open map 'us-nv-las-vegas-strip' (DataSourceError",
        ),
    }
    for what, (maps, file, field, why) in cases.items():
        o = work / f"out_{maps.name}"
        rc, so, se, dt = export(*small, "--maps", maps, "--out", o)
        assert rc == 1 and "N = 2 tokens, 0 exported, 2 failed" in so, (what, so, se[-2000:])
        fails = read_failures(o)
        assert sorted(f["token"] for f in fails) == tokens[:2], (what, fails)
        for f in fails:
            assert (f["stage"], f["file"], f["field"]) == ("map", file, field), (what, f)
            assert why in f["error"], (what, f["error"])
        print(f"   {what} ({dt:.1f} s): {fails[0]['error'][len(str(work)) :][:150]}")
    rc, so, se, _ = export(*small, "--maps", work / "absent", "--out", work / "out_absent")
    assert rc == 2 and "--maps" in se and "not a folder" in se, (rc, se)
    assert not (work / "out_absent" / "manifest.json").exists()
    print(
        f"4. broken maps folders fail every token at stage map naming the file ({len(cases)} "
        f"cases); a --maps path that is no folder: exit 2, '{se.strip().splitlines()[-1][:90]}"
        "': ok"
    )
    print(f"all checks passed ({time.time() - start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
