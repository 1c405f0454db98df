"""`python -m cfjax.data.navsim pack`: staging npz (from the NAVSIM bridge fixture) -> a cfjax
data set, read back through cfjax's loader; statistics, reductions, bad input, determinism."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from conftest import FIXTURES
from navsim_staging import write_staging

from cfjax.data import navsim as NP
from cfjax.data import shards as S
from cfjax.data.loader import PadConfig, SceneSource, make_iterator, read_manifest, to_pdm_scene
from cfjax.data.schema import (
    FIELDS,
    NAVSIM_FIELDS,
    DataError,
    SchemaVersionError,
    decode_token,
    encode_token,
)
from cfjax.navsim.metric_cache import reference_poses_local
from cfjax.world.planner import long_target

ROOT = FIXTURES / "navsim_bridge"
RED, GREEN, NONE = "bed62b09053a7a40", "2a5c4fdc0160001e", "a23993c77a806038"
HOLE = "3d681aeeab99f225"  # shared_038_junction_hole
MULTI = "101c8efa367382aa"  # shared_036_merge_multipolygon
SINGLE = "8e58ae95483fa564"  # shared_035: a barrier seen in one frame, a late oncoming car
# Exporter staging written by the real navsim exporter (navsim_bridge/export.py, log stage)
# over these fixture logs, when a developer has one (not in CI).
REAL_STAGING = Path(os.environ.get("CFJAX_NAVSIM_STAGING",
                                   "/tmp/navsim_scratch/export_check/staging"))  # fmt: skip

pytestmark = pytest.mark.skipif(not (ROOT / "logs").is_dir(), reason=f"fixture {ROOT} absent")


def _pack(staging, out, **kw) -> dict:
    lines: list[str] = []
    manifest = NP.pack(staging, out, split=kw.pop("split", "navtest"), log=lines.append, **kw)
    manifest["_log"] = lines
    return manifest


@pytest.fixture(scope="module")
def packed(tmp_path_factory):
    base = tmp_path_factory.mktemp("navsim_pack")
    tokens = write_staging(ROOT, base / "staging")
    manifest = _pack(base / "staging", base / "packed")
    return base, tokens, manifest


def _staging_scene(base: Path, token: str) -> dict:
    for f in sorted((base / "staging").glob("shard_*.npz")):
        with np.load(f) as z:
            names = [str(t) for t in z["tokens"]]
            if token in names:
                i = names.index(token)
                return {k.split("/", 1)[1]: z[k] for k in z.files if k.startswith(f"{i:05d}/")}
    raise KeyError(token)


def _records(base: Path) -> dict[str, dict]:
    src = SceneSource(str(base / "packed" / "navtest"))
    out = {}
    for i in range(len(src)):
        rec = src[i]
        out[decode_token(rec["token"])] = rec
    return out


def _to_global(xy: np.ndarray, ego: np.ndarray) -> np.ndarray:
    c, s = np.cos(ego[2]), np.sin(ego[2])
    xy = xy.astype(np.float64)
    return np.stack([ego[0] + c * xy[..., 0] - s * xy[..., 1],
                     ego[1] + s * xy[..., 0] + c * xy[..., 1]], -1)  # fmt: skip


def _wrap(a):
    return np.arctan2(np.sin(a), np.cos(a))


def test_staging_helper_matches_the_real_exporter():
    """The navsim-free staging helper gives the arrays navsim's `Scene` gave the exporter."""
    from filecmp import cmp

    from navsim_staging import fixture_scenes, log_arrays

    files = sorted(REAL_STAGING.glob("shard_*.npz"))
    if not files:
        pytest.skip(f"no exporter staging at {REAL_STAGING} (set CFJAX_NAVSIM_STAGING)")
    scenes = fixture_scenes(ROOT)
    logs = REAL_STAGING.parent / "logs"
    checked = 0
    for f in files:
        with np.load(f) as z:
            for i, t in enumerate(str(x) for x in z["tokens"]):
                name = str(z[f"{i:05d}/log_name"])
                if not (logs / f"{name}.pkl").exists() or not cmp(
                    logs / f"{name}.pkl", ROOT / "logs" / f"{name}.pkl", shallow=False
                ):
                    continue  # a log the exporter check edited on purpose
                mine = log_arrays(scenes[t])
                for k, v in mine.items():
                    want = z[f"{i:05d}/{k}"]
                    if v.dtype.kind == "f":
                        # navsim's and numpy's float64 rotations round differently (measured
                        # 1.4e-14 m at most over the 42 unedited scenes).
                        np.testing.assert_allclose(v, want, rtol=0, atol=1e-12, err_msg=k)
                    else:
                        np.testing.assert_array_equal(v, want, err_msg=k)
                checked += 1
    assert checked >= 40


def test_round_trip_every_field(packed):
    base, tokens, manifest = packed
    recs = _records(base)
    assert sorted(recs) == tokens
    assert NP.split_info(manifest, "navtest")["num_packed"] == len(tokens) == 43
    assert manifest["splits"]["navtest"]["scenes"] == 43
    names = {f.name for f in FIELDS} | {f.name for f in NAVSIM_FIELDS}
    for token in tokens:
        rec, st = recs[token], _staging_scene(base, token)
        assert set(rec) == names, token
        ego = st["ego_state"]
        assert rec["scene_id"] == tokens.index(token)
        assert rec["scene_type"] == NP.SCENE_TYPE_NAVSIM and rec["attempts"] == 0
        assert rec["timestamp_us"] == int(st["timestamp_us"]) == int(st["cache_time_us"])
        assert rec["command"] == np.argmax(st["driving_command"][3])
        want_status = np.concatenate([[0, 0, 0], st["ego_velocity"][3], st["ego_acceleration"][3],
                                      st["driving_command"][3]])  # fmt: skip
        np.testing.assert_array_equal(rec["ego_status"], want_status.astype(np.float32))
        # Ego history: frames 0..3 in the same layout, poses in the frame-3 frame; row 3 is
        # ego_status (frame 3's pose in its own frame is exactly 0).
        np.testing.assert_array_equal(rec["ego_history"][3], rec["ego_status"])
        np.testing.assert_array_equal(rec["ego_history"][:, :3],
                                      st["history_poses"].astype(np.float32))  # fmt: skip
        np.testing.assert_array_equal(rec["ego_history"][:, 5:7],
                                      st["ego_acceleration"].astype(np.float32))  # fmt: skip
        np.testing.assert_array_equal(rec["ego_history"][:, 7:], st["driving_command"])
        np.testing.assert_array_equal(rec["initial_state"][:3], 0)
        np.testing.assert_array_equal(rec["initial_state"][3:], ego[3:].astype(np.float32))
        # Expert: the log's, equal to navsim's Scene.get_future_trajectory (fixture copy).
        with np.load(ROOT / "metric_cache" / f"{token}.npz") as z:
            navsim_expert = z["expert_poses"]
        np.testing.assert_allclose(rec["expert"], navsim_expert, atol=1e-5)
        np.testing.assert_array_equal(rec["expert"], st["expert_poses"].astype(np.float32))
        np.testing.assert_array_equal(rec["expert_blind"], rec["expert"])
        np.testing.assert_array_equal(
            rec["expert_long"], long_target(st["future_poses"]).astype(np.float32)
        )
        # Reference: 41 states to the ego frame (float32 of float64 transforms), 8 poses.
        ref = rec["reference_states"].astype(np.float64)
        np.testing.assert_allclose(_to_global(ref[:, :2], ego), st["trajectory_states"][:, :2],
                                   rtol=0, atol=1e-4)  # fmt: skip
        np.testing.assert_allclose(_wrap(ref[:, 2] + ego[2] - st["trajectory_states"][:, 2]), 0,
                                   atol=1e-6)  # fmt: skip
        np.testing.assert_array_equal(
            rec["reference_states"][:, 3:], st["trajectory_states"][:, 3:].astype(np.float32)
        )
        np.testing.assert_array_equal(
            rec["reference"], reference_poses_local(ego, st["trajectory_states"]).astype(np.float32)
        )
        np.testing.assert_array_equal(rec["reference_candidates"], rec["reference"][None])
        # Map: every ring of every object (no reach drop on the fixture), in order.
        np.testing.assert_array_equal(
            rec["polygon_num_vertices"], st["drivable_area_map_ring_num_vertices"]
        )
        np.testing.assert_array_equal(rec["polygon_object"], st["drivable_area_map_ring_object"])
        obj = st["drivable_area_map_ring_object"]
        np.testing.assert_array_equal(rec["polygon_layer"], st["drivable_area_map_map_types"][obj])
        np.testing.assert_array_equal(
            rec["polygon_on_route"], st["drivable_area_map_on_route"][obj]
        )
        np.testing.assert_allclose(
            _to_global(rec["polygon_vertices"], ego),
            st["drivable_area_map_ring_vertices"],
            rtol=0,
            atol=1e-4,
        )
        cl = rec["centerline"].astype(np.float64)
        np.testing.assert_allclose(_to_global(cl[:, :2], ego), st["centerline_states_se2"][:, :2],
                                   rtol=0, atol=1e-4)  # fmt: skip
        np.testing.assert_allclose(_wrap(cl[:, 2] + ego[2] - st["centerline_states_se2"][:, 2]),
                                   0, atol=1e-6)  # fmt: skip
        # Agents: the cache's tracks first (in its order), then history-only tracks.
        a = len(st["observation_tokens"])
        present = st["observation_present"]
        np.testing.assert_array_equal(rec["agent_present"][:a], present)
        assert not rec["agent_present"][a:].any()
        box = rec["agent_box"][:a].astype(np.float64)
        np.testing.assert_allclose(
            _to_global(box[..., :2], ego)[present],
            st["observation_box"][..., :2][present],
            rtol=0,
            atol=1e-4,
        )
        np.testing.assert_allclose(
            _wrap(box[..., 2] + ego[2] - st["observation_box"][..., 2])[present], 0, atol=1e-6
        )
        np.testing.assert_array_equal(
            rec["agent_box"][:a][present][:, 3:],
            st["observation_box"][present][:, 3:].astype(np.float32),
        )
        np.testing.assert_array_equal(rec["agent_box"][:a][~present], 0)
        np.testing.assert_array_equal(rec["agent_type"][:a], st["unique_objects_type"])
        np.testing.assert_array_equal(rec["agent_is_dynamic"][:a], st["unique_objects_is_agent"])
        speed = np.linalg.norm(rec["agent_velocity"][:a], axis=-1)
        want_speed = np.linalg.norm(st["unique_objects_velocity"], axis=-1)[:, None]
        np.testing.assert_allclose(speed, np.broadcast_to(want_speed, speed.shape), atol=1e-5)
        all_tracks = list(st["observation_tokens"]) + [
            t for t in st["history_tokens"] if t not in set(st["observation_tokens"])
        ]
        assert len(rec["agent_type"]) == len(all_tracks)
        np.testing.assert_array_equal(rec["agent_id"], np.argsort(np.argsort(all_tracks)))
        # History at t = 0 (the log's frame 3) is the cache's first occupancy map (t = 0).
        h3 = rec["agent_history_present"][:a, 3] & present[:, 0]
        np.testing.assert_allclose(rec["agent_history_box"][:a, 3][h3][:, :2],
                                   rec["agent_box"][:a, 0][h3][:, :2], atol=1e-3)  # fmt: skip
        # No NAVSIM counterpart: the "none" values; no VLM states, lanes, caption.
        assert rec["vlm_hidden"].shape == (0, NP.DEFAULT_VLM_DIM) and rec["caption"].size == 0
        assert rec["lane_points"].shape == (0, 2) and rec["lane_num_points"].size == 0
        assert (rec["closed_exit"], rec["route_exit"], rec["twin_id"]) == (-1, -1, -1)
        assert not rec["hazard"] and not rec["construction"] and not rec["lead_braking"]
    assert [recs[t]["traffic_light"] for t in (RED, GREEN, NONE)] == [2, 1, 0]
    # The single-frame barrier and the late car are in the cache's tracks (present where
    # navsim put them), the barrier at all 51 steps (the fixture README's surprise).
    single = _staging_scene(base, SINGLE)
    assert single["observation_present"].all(-1).any()


def test_bev_drivable_is_the_even_odd_area_of_the_rings(packed):
    """Channel 0 of the hole / MultiPolygon scenes is shapely's `contains` of the cache's
    drivable objects (ROADBLOCK, INTERSECTION, CARPARK_AREA) at the pixel centres."""
    import shapely

    from cfjax.world.bev import BevConfig

    base, _, _ = packed
    recs = _records(base)
    cfg = BevConfig()
    for token in (HOLE, MULTI):
        st = _staging_scene(base, token)
        counts = st["drivable_area_map_ring_num_vertices"]
        starts = np.concatenate([[0], np.cumsum(counts)])
        polys: dict[int, list] = {}
        for r, o in enumerate(st["drivable_area_map_ring_object"]):
            ring = st["drivable_area_map_ring_vertices"][starts[r] : starts[r + 1]]
            if st["drivable_area_map_ring_is_exterior"][r]:
                polys.setdefault(int(o), []).append([ring, []])
            else:
                polys[int(o)][-1][1].append(ring)
        layers = st["drivable_area_map_map_types"]
        geoms = [shapely.MultiPolygon([shapely.Polygon(e, h) for e, h in parts])
                 for o, parts in polys.items() if layers[o] in (1, 15, 17)]  # fmt: skip
        area = shapely.union_all(geoms)
        centres = cfg.pixel_centres().reshape(-1, 2) + np.array([3.7e-4, 6.1e-4])
        pts = _to_global(centres, st["ego_state"])
        want = shapely.contains_xy(area, pts[:, 0], pts[:, 1]).reshape(cfg.size, cfg.size)
        nb = cfg.size * cfg.size
        got = np.unpackbits(recs[token]["bev"], axis=-1, count=nb).reshape(-1, cfg.size, cfg.size)
        assert (got[0] != want).sum() == 0, token
        n_holes = int((~st["drivable_area_map_ring_is_exterior"]).sum())
        assert n_holes or token == MULTI


def test_statistics_and_padding(packed, tmp_path):
    base, tokens, manifest = packed
    nav = manifest["navsim"]
    one = NP.split_info(manifest, "navtest")
    sizes = {k: [] for k in NP.SIZE_FIELDS}
    for t in tokens:
        st = _staging_scene(base, t)
        sizes["polygons"].append(len(st["drivable_area_map_ring_num_vertices"]))
        sizes["vertices"].append(int(st["drivable_area_map_ring_num_vertices"].max()))
        sizes["centerline"].append(len(st["centerline_states_se2"]))
        extra = set(st["history_tokens"]) - set(st["observation_tokens"])
        sizes["agents"].append(len(st["observation_tokens"]) + len(extra))
    for k, v in sizes.items():
        assert one["statistics"][k]["max"] == max(v) == nav["padding"][k] == one["padding"][k]
        assert one["statistics"][k]["p99.9"] == pytest.approx(np.percentile(v, 99.9))
    assert nav["reach_m"] == NP.DEFAULT_REACH and one["reductions"]["objects_dropped"] == 0
    assert one["tokens_sha256"] == NP.token_list_sha256(tokens) and nav["vlm_length"] == 0
    assert (base / "packed" / "tokens" / "navtest.txt").read_text().split() == tokens
    # The padding fits every scene: one batch of all of them pads without error.
    pad = PadConfig(**nav["padding"], vlm_length=1)
    batch = next(make_iterator(str(base / "packed" / "navtest"), 43, pad=pad, shuffle=False,
                               num_epochs=1))  # fmt: skip
    scene = to_pdm_scene(batch)
    assert scene.polygon_object.shape == (43, nav["padding"]["polygons"])
    assert [decode_token(t) for t in batch["token"]] == tokens
    # --stats: the statistics only, nothing written.
    lines: list[str] = []
    out = NP.pack(base / "staging", tmp_path / "stats_only", stats_only=True, log=lines.append)
    assert out["statistics"] == one["statistics"] and not (tmp_path / "stats_only").exists()
    assert "N = 43" in lines[-1]


def test_reach_box_drops_only_what_lies_outside(packed, tmp_path):
    base, tokens, _ = packed
    manifest = _pack(base / "staging", tmp_path / "r20", reach=20.0)
    red = NP.split_info(manifest, "navtest")["reductions"]
    assert red["objects_dropped"] > 0 and manifest["navsim"]["reach_m"] == 20.0
    recs = _records_at(tmp_path / "r20")
    for t in tokens[:10]:
        st, rec = _staging_scene(base, t), recs[t]
        ego = st["ego_state"]
        counts = st["drivable_area_map_ring_num_vertices"]
        starts = np.concatenate([[0], np.cumsum(counts)])
        obj = st["drivable_area_map_ring_object"]
        local = NP._to_local_xy(st["drivable_area_map_ring_vertices"], ego[:3])
        keep = []
        for o in range(len(st["drivable_area_map_map_types"])):
            pts = np.concatenate(
                [local[starts[r] : starts[r + 1]] for r in np.flatnonzero(obj == o)]
            )
            inside = (pts.min(0) <= 20).all() and (pts.max(0) >= -20).all()
            keep.append(inside)
        kept_rings = [r for r in range(len(counts)) if keep[obj[r]]]
        np.testing.assert_array_equal(rec["polygon_num_vertices"], counts[kept_rings])
        assert rec["polygon_object"].tolist() == sorted(rec["polygon_object"].tolist())
        assert len(np.unique(rec["polygon_object"])) == sum(keep)


def _records_at(root: Path) -> dict[str, dict]:
    src = SceneSource(str(root / "navtest"))
    return {decode_token(src[i]["token"]): src[i] for i in range(len(src))}


def test_same_input_gives_identical_bytes(packed, tmp_path):
    base, _, _ = packed
    _pack(base / "staging", tmp_path / "again")
    for rel in ("manifest.json", "failures.jsonl", "navtest/shard_00000.cfs"):
        assert (tmp_path / "again" / rel).read_bytes() == (base / "packed" / rel).read_bytes()


def _failures(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "failures.jsonl").read_text().splitlines()]


def test_bad_scenes_name_file_token_field(tmp_path):
    tokens = sorted(t.stem for t in (ROOT / "metric_cache").glob("*.npz"))[:5]
    gone, wrong, short = tokens[1], tokens[2], tokens[3]

    def edit(token, rec):
        if token == gone:
            del rec["observation_box"]  # a metric-cache array missing
        if token == wrong:
            rec["token"] = np.array(tokens[0])  # the arrays of another scene
        if token == short:
            rec = {k: v for k, v in rec.items() if k in NP.LOG_REQUIRED}  # log stage only
        return rec

    write_staging(ROOT, tmp_path / "staging", tokens=tokens, shard_size=3, edit=edit)
    manifest = _pack(tmp_path / "staging", tmp_path / "out")
    fails = {f["token"]: f for f in _failures(tmp_path / "out")}
    assert sorted(fails) == sorted([gone, wrong, short])
    assert fails[gone]["field"] == "observation_box" and "shard_00000.npz" in fails[gone]["file"]
    assert fails[wrong]["field"] == "token" and tokens[0] in fails[wrong]["error"]
    assert "shard_00001.npz" in fails[short]["file"] and "metric-cache" in fails[short]["error"]
    for f in fails.values():
        assert f["token"] in f["error"] and f["field"] in f["error"] and f["file"] in f["error"]
    assert NP.split_info(manifest, "navtest")["failed_tokens"] == sorted(fails)
    assert all(f["split"] == "navtest" for f in fails.values())
    assert manifest["splits"]["navtest"]["scenes"] == 2
    assert "N = 5 tokens, 2 packed, 3 failed" in manifest["_log"][0]
    # The CLI: the same counts printed, exit status 1 when a scene failed.
    assert NP.main(["pack", str(tmp_path / "staging"), str(tmp_path / "cli")]) == 1
    # Scene ids are indices into the sorted list of every token (failed ones included).
    recs = _records_at(tmp_path / "out")
    assert {t: int(r["scene_id"]) for t, r in recs.items()} == {tokens[0]: 0, tokens[4]: 4}


def test_partial_shard_and_budget(tmp_path):
    tokens = sorted(t.stem for t in (ROOT / "metric_cache").glob("*.npz"))[:4]
    write_staging(ROOT, tmp_path / "staging", tokens=tokens, shard_size=2)
    path = tmp_path / "staging" / "shard_00001.npz"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # an interrupted copy
    manifest = _pack(tmp_path / "staging", tmp_path / "out")
    fails = _failures(tmp_path / "out")
    assert len(fails) == 1 and fails[0]["file"] == str(path) and fails[0]["token"] == "*"
    assert "not a readable npz" in fails[0]["error"]
    assert NP.split_info(manifest, "navtest")["unreadable_staging_files"] == ["shard_00001.npz"]
    assert (
        "N = 4 tokens, 2 packed, 0 failed, 1 unreadable staging files (2 tokens"
        in (manifest["_log"][0])
    )
    assert NP.main(["pack", str(tmp_path / "staging"), str(tmp_path / "cli")]) == 1
    # A budget below a scene's size fails that scene, naming the field; nothing truncated.
    budget = _pack(tmp_path / "staging", tmp_path / "budget", budgets={"polygons": 4})
    over = [f for f in _failures(tmp_path / "budget") if f["token"] != "*"]
    assert over and all(f["field"] == "polygon_num_vertices" for f in over)
    assert all("budget 4" in f["error"] for f in over)
    assert budget["navsim"]["padding"]["polygons"] <= 4


def test_old_schema_or_pack_version_says_repack(packed, tmp_path, monkeypatch):
    base, _, _ = packed
    import shutil

    old = tmp_path / "old"
    shutil.copytree(base / "packed", old)
    man = json.loads((old / "manifest.json").read_text())
    man["schema_version"] = 1
    (old / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(SchemaVersionError, match="repack") as err:
        read_manifest(str(old))
    assert err.value.field == "schema_version" and "manifest.json" in err.value.file
    man["schema_version"] = read_manifest(str(base / "packed"))["schema_version"]
    man["navsim"]["pack_version"] = 0
    (old / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(SchemaVersionError, match="repack") as err:
        NP.read_packed_manifest(old)
    assert err.value.field == "navsim.pack_version"
    # A shard written by an older schema: the reader names it and says repack.
    rec = next(iter(_records(base).values()))
    monkeypatch.setattr(S, "SCHEMA_VERSION", 1)
    shard = tmp_path / "v1.cfs"
    S.write_shard(str(shard), [dict(rec)], {"navsim": {"pack_version": 1}}, groups=NP.GROUPS)
    monkeypatch.undo()
    with pytest.raises(SchemaVersionError, match="repack") as err:
        S.ShardReader(str(shard))
    assert err.value.file == str(shard)


def test_group_fields_are_required_and_synthetic_shards_unchanged(packed, tmp_path):
    base, _, _ = packed
    rec = dict(next(iter(_records(base).values())))
    # Without the group a record writes as before: no "groups" entry in the header.
    plain = {k: v for k, v in rec.items() if k not in {f.name for f in NAVSIM_FIELDS}}
    S.write_shard(str(tmp_path / "plain.cfs"), [plain])
    reader = S.ShardReader(str(tmp_path / "plain.cfs"))
    assert "groups" not in reader.header and reader.groups == ()
    assert set(reader.read(0)) == {f.name for f in FIELDS}
    # With the group, a record lacking one of its fields is refused, naming the field.
    del rec["reference_states"]
    with pytest.raises(DataError, match="reference_states"):
        S.write_shard(str(tmp_path / "bad.cfs"), [rec], groups=NP.GROUPS)
    assert decode_token(encode_token("0123456789abcdef")) == "0123456789abcdef"
    with pytest.raises(ValueError, match="16"):
        encode_token("abc")


def test_several_output_shards_in_token_order(packed, tmp_path):
    base, tokens, _ = packed
    manifest = _pack(base / "staging", tmp_path / "small", shard_size=10)
    files = manifest["splits"]["navtest"]["files"]
    assert list(files.values()) == [10, 10, 10, 10, 3]
    src = SceneSource(str(tmp_path / "small" / "navtest"))
    assert [decode_token(src[i]["token"]) for i in range(len(src))] == tokens
    assert [int(src[i]["scene_id"]) for i in range(len(src))] == list(range(43))


def test_train_and_test_splits_in_one_set(packed, tmp_path):
    """pack + pack --add: one set with both splits, one padding (the maxima over both), the
    per-split token hashes, scene ids unique over the splits, and the refusals."""
    base, tokens, _ = packed
    small = tokens[:5]  # the test split; the rest train
    write_staging(ROOT, tmp_path / "st_train", tokens=tokens[5:])
    write_staging(ROOT, tmp_path / "st_test", tokens=small)
    out = tmp_path / "set"
    first = _pack(tmp_path / "st_train", out, split="train")
    before = (out / "train" / "shard_00000.cfs").read_bytes()
    both = _pack(tmp_path / "st_test", out, split="test", add=True)
    assert sorted(both["splits"]) == ["test", "train"]
    assert both["splits"]["train"] == first["splits"]["train"]
    assert (out / "train" / "shard_00000.cfs").read_bytes() == before  # untouched
    assert read_manifest(str(out))["splits"] == both["splits"]  # what the loader reads
    nav = both["navsim"]
    for split, toks in (("train", tokens[5:]), ("test", small)):
        assert nav["splits"][split]["tokens_sha256"] == NP.token_list_sha256(toks)
        assert (out / "tokens" / f"{split}.txt").read_text().split() == toks
    for k in NP.SIZE_FIELDS:
        own = [nav["splits"][s]["padding"][k] for s in ("train", "test")]
        assert nav["padding"][k] == max(own)
    # The smaller split's scenes pad to the set's sizes (one batch shape for both splits).
    pad = PadConfig(**nav["padding"], vlm_length=1)
    for split, n in (("train", len(tokens) - 5), ("test", 5)):
        batch = next(make_iterator(str(out / split), n, pad=pad, shuffle=False, num_epochs=1))
        assert batch["centerline"].shape == (n, nav["padding"]["centerline"], 3)
        assert batch["polygon_vertices"].shape[1:3] == (nav["padding"]["polygons"],
                                                        nav["padding"]["vertices"])  # fmt: skip
    ids = [int(r["scene_id"]) for r in _records_at_split(out, "train")]
    ids += [int(r["scene_id"]) for r in _records_at_split(out, "test")]
    assert sorted(ids) == list(range(len(tokens)))
    # A token in two splits, a split that exists, another reach: refused, nothing written.
    write_staging(ROOT, tmp_path / "st_dup", tokens=[tokens[7], tokens[8]])
    with pytest.raises(NP.PackError, match="in split 'train'") as err:
        _pack(tmp_path / "st_dup", out, split="val", add=True)
    assert err.value.scene == tokens[7] and err.value.field == "tokens"
    with pytest.raises(NP.PackError, match="has split 'test' already"):
        _pack(tmp_path / "st_test", out, split="test", add=True)
    with pytest.raises(NP.PackError, match="navsim.reach_m|--reach"):
        _pack(tmp_path / "st_dup", out, split="val2", add=True, reach=20.0)
    assert sorted(read_manifest(str(out))["splits"]) == ["test", "train"]
    assert sorted(p.name for p in out.iterdir()) == ["failures.jsonl", "manifest.json", "test",
                                                      "tokens", "train"]  # fmt: skip
    with pytest.raises(FileNotFoundError, match="without --add"):
        _pack(tmp_path / "st_test", tmp_path / "absent", split="test", add=True)
    # Without --add an existing OUT is refused; the CLI says --add.
    assert NP.main(["pack", str(tmp_path / "st_test"), str(out), "--split", "x"]) == 2
    assert NP.main(["pack", str(tmp_path / "st_dup"), str(out), "--split", "val",
                    "--add"]) == 2  # fmt: skip


def _records_at_split(root: Path, split: str) -> list[dict]:
    src = SceneSource(str(root / split))
    return [src[i] for i in range(len(src))]
