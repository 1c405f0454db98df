"""The pack's optional "map" staging group (navsim_bridge/export.py --maps): lane centrelines
in the frame-3 ego frame, resampled at <= 2 m, kept when they enter the reach box, and the
speed limit ahead on the route; against an independent computation (shapely) and hand cases,
and the errors a malformed group raises."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import FIXTURES
from navsim_staging import map_group, read_staging, staging_inputs_module, write_staging

from cfjax.data import navsim as NP
from cfjax.data.loader import SceneSource
from cfjax.data.schema import decode_token

ROOT = FIXTURES / "navsim_bridge"
LANE, CONNECTOR = 0, 11
pytestmark = pytest.mark.skipif(not (ROOT / "logs").is_dir(), reason=f"fixture {ROOT} absent")

# Hand cases in the ego frame: (id, layer, vertices (x, y) [m], speed limit, on route); the
# expected speed_limit and the ids that must survive the reach box (lengths are not whole
# multiples of 2 m, so the resampling's point count is not a rounding tie).
CASES = {
    "route ahead beats none, off-route, behind and outside": (
        [("71001", LANE, [(-10, 0), (20, 0.3), (61.3, 0.7)], 13.9, True),
         ("71002", CONNECTOR, [(61.3, 0.7), (90.1, 5), (120.7, 5.2)], None, True),
         ("71003", LANE, [(0.4, 3.5), (50.9, 3.5)], 5.0, False),  # lower, but off route
         ("71004", LANE, [(-80.3, 0), (-0.5, 0)], 3.0, True),  # lower, but behind
         ("71005", LANE, [(160.2, 0), (200.9, 0)], 2.0, True)],  # outside the box: dropped
        13.9, ["71001", "71002", "71003", "71004"]),
    "a segment through the box with no vertex in it counts": (
        [("72001", LANE, [(-10, 0), (60.3, 0)], 13.9, True),
         ("72002", LANE, [(-20, 200), (100.5, -200)], 9.0, True),
         ("72003", LANE, [(200, -200), (200, 200.3), (-200.1, 200)], 1.0, True)],  # bbox only
        9.0, ["72001", "72002"]),
    "none known": (
        [("73001", LANE, [(-5, 0), (80.1, 0)], None, True),
         ("73002", LANE, [(0.2, -3.5), (80.5, -3.5)], 4.0, False),
         ("73003", LANE, [(-60.2, 0), (-1, 0)], 2.5, True),
         ("73004", CONNECTOR, [(-40, 151), (40.3, 151)], 1.5, True)],  # |y| > 150: dropped
        0.0, ["73001", "73002", "73003"]),
    "ids are per layer; the route matches by id": (
        [("74001", LANE, [(10, -300), (10.2, 300)], 7.0, True),
         ("74001", CONNECTOR, [(-30.3, 0), (-10, 0)], 1.0, True)],  # same id, behind
        7.0, ["74001", "74001"]),
}  # fmt: skip


def _tokens(n: int) -> list[str]:
    return sorted(t.stem for t in (ROOT / "metric_cache").glob("*.npz"))[:n]


def _to_global(xy, ego) -> np.ndarray:
    """Ego-frame (n, 2) vertices -> global (n, 3) x, y, heading (of the next segment)."""
    xy = np.asarray(xy, np.float64)
    c, s = np.cos(ego[2]), np.sin(ego[2])
    g = np.stack([ego[0] + c * xy[:, 0] - s * xy[:, 1], ego[1] + s * xy[:, 0] + c * xy[:, 1]], -1)
    d = np.diff(g, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([g, np.concatenate([h, h[-1:]])[:, None]], 1)


def _to_local(xy, ego) -> np.ndarray:
    c, s = np.cos(ego[2]), np.sin(ego[2])
    d = np.asarray(xy, np.float64) - ego[:2]
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)


def _hand_edit(cases: dict[str, str]):
    """edit hook: the hand lanes of CASES[cases[token]] replace the stand-in ones; their
    on-route ids join the scene's route_lane_ids."""

    def edit(token, rec):
        if token in cases:
            lanes, _, _ = CASES[cases[token]]
            ego = rec["ego_state"].astype(np.float64)
            glob = [(i, ly, _to_global(v, ego), lim) for i, ly, v, lim, _ in lanes]
            route = [str(t) for t in rec["route_lane_ids"]]
            route += sorted({i for i, _, _, _, on in lanes if on})
            rec["route_lane_ids"] = np.array(route)
            rec.update(map_group(token, rec, glob))
        return rec

    return edit


@pytest.fixture(scope="module")
def mapped(tmp_path_factory):
    """8 fixture scenes with the map group (4 of them the hand cases), packed."""
    base = tmp_path_factory.mktemp("navsim_maps")
    tokens = _tokens(8)
    cases = dict(zip(tokens[1::2], CASES))
    write_staging(ROOT, base / "st", tokens=tokens, shard_size=3, edit=_hand_edit(cases),
                  groups=("map",))  # fmt: skip
    manifest = NP.pack(base / "st", base / "out", split="train", log=lambda *_: None)
    return base, tokens, cases, manifest


def _records(split: Path) -> dict[str, dict]:
    src = SceneSource(str(split))
    return {decode_token(src[i]["token"]): src[i] for i in range(len(src))}


def _expected_lanes(st: dict, reach: float) -> tuple[list[np.ndarray], list[str], float]:
    """(ego-frame baselines of the lanes that enter the reach box, their ids, speed limit),
    with shapely's own intersection test (independent of the pack's clipping)."""
    import shapely

    ego = st["ego_state"].astype(np.float64)
    counts = st["map_lane_num_points"]
    starts = np.concatenate([[0], np.cumsum(counts)])
    box = shapely.box(-reach, -reach, reach, reach)
    ahead = shapely.box(0, -reach, reach, reach)
    route = {str(t) for t in st["route_lane_ids"]}
    kept, ids, limits = [], [], []
    for m, oid in enumerate(str(i) for i in st["map_lane_ids"]):
        local = _to_local(st["map_lane_baseline"][starts[m] : starts[m + 1], :2], ego)
        line = shapely.LineString(local)
        if line.intersects(box):
            kept.append(local)
            ids.append(oid)
        lim = st["map_lane_speed_limit_mps"][m]
        if oid in route and np.isfinite(lim) and line.intersects(ahead):
            limits.append(lim)
    return kept, ids, float(min(limits)) if limits else 0.0


def _check_lane_points(rec: dict, kept: list[np.ndarray], token: str) -> int:
    """rec's lanes are the kept baselines resampled at <= 2 m along their arc length (shapely's
    interpolation), both end points kept; returns the number of lane points."""
    import shapely

    n = rec["lane_num_points"]
    assert rec["lane_points"].dtype == np.float32 and n.dtype == np.int32
    assert len(n) == len(kept) and int(n.sum()) == len(rec["lane_points"]), token
    starts = np.concatenate([[0], np.cumsum(n)])
    for m, local in enumerate(kept):
        got = rec["lane_points"][starts[m] : starts[m + 1]].astype(np.float64)
        line = shapely.LineString(local)
        k = math.ceil(line.length / 2.0) + 1
        assert len(got) == max(k, 2), (token, m, len(got), line.length)
        want = shapely.get_coordinates(
            shapely.line_interpolate_point(line, np.linspace(0, line.length, len(got)))
        )
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-4, err_msg=token)
        np.testing.assert_allclose(got[[0, -1]], local[[0, -1]], rtol=0, atol=1e-5)
        # arc-length steps are uniform (the interpolation above); chords across a corner
        # are shorter still
        assert np.hypot(*np.diff(got, axis=0).T).max() <= 2.0 + 1e-4, (token, m)
    return len(rec["lane_points"])


def test_lane_points_and_speed_limits_match_an_independent_computation(mapped):
    base, tokens, cases, manifest = mapped
    staged = read_staging(base / "st")
    recs = _records(base / "out" / "train")
    assert sorted(recs) == tokens
    total = dropped = 0
    for t in tokens:
        kept, ids, speed = _expected_lanes(staged[t], NP.DEFAULT_REACH)
        _check_lane_points(recs[t], kept, t)
        assert recs[t]["speed_limit"].dtype == np.float32
        assert recs[t]["speed_limit"] == np.float32(speed), (t, recs[t]["speed_limit"], speed)
        total += len(staged[t]["map_lane_ids"])
        dropped += len(staged[t]["map_lane_ids"]) - len(kept)
        if t in cases:  # the hand cases' own expectations
            _, want_speed, want_ids = CASES[cases[t]]
            assert ids == sorted(want_ids) and speed == want_speed, (cases[t], ids, speed)
    stats = NP.split_info(manifest, "train")["maps"]
    assert (stats["lanes"], stats["lanes_dropped"]) == (total, dropped) and dropped >= 3
    assert manifest["navsim"]["maps"]["lane_spacing_m"] == 2.0
    assert manifest["shard_groups"] == [] and not (base / "out" / "train" / "map").exists()
    # A smaller reach drops more lanes and changes the limits by the same rule.
    small = NP.pack(base / "st", base / "out30", split="train", reach=30.0, log=lambda *_: None)
    recs30 = _records(base / "out30" / "train")
    for t in tokens:
        kept, _, speed = _expected_lanes(staged[t], 30.0)
        _check_lane_points(recs30[t], kept, t)
        assert recs30[t]["speed_limit"] == np.float32(speed), t
    assert NP.split_info(small, "train")["maps"]["lanes_dropped"] > dropped


def test_polyline_clipping_equals_shapely_on_random_polylines():
    import shapely

    rng = np.random.default_rng(3)
    counts = rng.integers(2, 6, 400)
    pts = rng.uniform(-3, 3, (int(counts.sum()), 2))
    pts[rng.random(len(pts)) < 0.1, 1] = 0.5  # axis-parallel segments
    got = NP._polylines_meet_box(pts, counts, (-1.0, -0.5), (1.0, 1.5))
    starts = np.concatenate([[0], np.cumsum(counts)])
    box = shapely.box(-1.0, -0.5, 1.0, 1.5)
    want = [shapely.LineString(pts[a:b]).intersects(box) for a, b in zip(starts, starts[1:])]
    assert got.tolist() == want and 50 < sum(want) < 350
    # degenerate segments (a repeated vertex) and resampling keep both end points
    line = np.array([[0.0, 0.0], [0.0, 0.0], [3.0, 4.0]])
    out = NP.resample_polyline(line)
    assert len(out) == 4 and (out[[0, -1]] == line[[0, -1]]).all()
    assert NP._polylines_meet_box(line[:2], np.array([2]), (-1, -1), (1, 1)).tolist() == [True]


def test_malformed_map_group_names_file_token_field(tmp_path):
    tokens = _tokens(7)
    broken = {
        tokens[1]: ("map_lane_baseline", lambda r: r.pop("map_lane_baseline")),
        tokens[2]: ("map_lane_num_points",
                    lambda r: r.update(map_lane_num_points=r["map_lane_num_points"] + 1)),
        tokens[3]: ("map_lane_speed_limit_mps", lambda r: r["map_lane_speed_limit_mps"]
                    .__setitem__(0, -1.0)),
        tokens[4]: ("map_query_radius", lambda r: r.update(map_query_radius=np.array(100.0))),
        tokens[5]: ("map_lane_layer", lambda r: r["map_lane_layer"].__setitem__(0, 5)),
        tokens[6]: ("map_lane_baseline", lambda r: r["map_lane_baseline"]
                    .__setitem__((1, 0), np.nan)),
    }  # fmt: skip

    def edit(token, rec):
        if token in broken:
            broken[token][1](rec)
        return rec

    write_staging(ROOT, tmp_path / "st", tokens=tokens, shard_size=4, edit=edit, groups=("map",))
    NP.pack(tmp_path / "st", tmp_path / "out", log=lambda *_: None)
    fails = {f["token"]: f for f in map(json.loads, (tmp_path / "out" / "failures.jsonl")
                                        .read_text().splitlines())}  # fmt: skip
    assert sorted(fails) == sorted(broken)
    for t, (field, _) in broken.items():
        f = fails[t]
        assert f["field"] == field, (field, f)
        assert f["file"].endswith(".npz") and f["file"] in f["error"] and t in f["error"]
        assert field in f["error"]
    assert "reach box" in fails[tokens[4]]["error"] and "--map-radius" in fails[tokens[4]]["error"]
    assert len(_records(tmp_path / "out" / "navtest")) == 1


def test_sets_with_and_without_maps_do_not_mix(mapped, tmp_path):
    base, tokens, _, _ = mapped
    import shutil

    out = tmp_path / "set"
    shutil.copytree(base / "out", out)
    rest = [t for t in _tokens(11) if t not in tokens]
    write_staging(ROOT, tmp_path / "plain", tokens=rest)
    with pytest.raises(NP.PackError, match="map") as err:
        NP.pack(tmp_path / "plain", out, split="test", add=True, log=lambda *_: None)
    assert err.value.field == "navsim.maps"
    write_staging(ROOT, tmp_path / "with", tokens=rest, groups=("map",))
    both = NP.pack(tmp_path / "with", out, split="test", add=True, log=lambda *_: None)
    assert "maps" in NP.split_info(both, "test") and "maps" in both["navsim"]
    # Without the group: no lanes, speed_limit 0, and no "maps" entry in the manifest.
    plain = NP.pack(tmp_path / "plain", tmp_path / "plain_out", log=lambda *_: None)
    assert "maps" not in plain["navsim"] and "maps" not in NP.split_info(plain, "navtest")
    for rec in _records(tmp_path / "plain_out" / "navtest").values():
        assert rec["lane_points"].shape == (0, 2) and rec["speed_limit"] == 0
    # staging_inputs' own constants, as the pack reads them
    si = staging_inputs_module()
    assert si.MAP_LAYERS == {"LANE": LANE, "LANE_CONNECTOR": CONNECTOR}
    assert set(si.MAP_ARRAYS) == set(NP.MAP_REQUIRED) | {"map_lane_speed_limit_mps"}
    assert si.DEFAULT_MAP_RADIUS >= NP.DEFAULT_REACH * math.sqrt(2)
