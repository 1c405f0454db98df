"""Pack NAVSIM staging files into a cfjax data set (no navsim needed).

    python -m cfjax.data.navsim pack STAGING OUT [--split navtest] [--stats]
    python -m cfjax.data.navsim pack STAGING2 OUT --split test --add     # one more split

STAGING is what `navsim_bridge/export.py` writes (its module docstring): `shard_*.npz`
files, each with `tokens` (n,) and, for scene i, arrays `{i:05d}/<name>`: the log-side
arrays (`LOG_REQUIRED`) and a metric cache in cfjax's metric-cache layout
(`cfjax.navsim.metric_cache.REQUIRED`, global frame, float64), plus `manifest.json` and
`failures.jsonl` of the export. OUT becomes a data set `cfjax.data.loader` reads:

    OUT/manifest.json            schema version, splits, world (BEV raster, VLM width),
                                 bev_channels and `navsim`: reach box, the padding sizes
                                 (the maxima over every split) and per split
                                 (`navsim.splits[name]`) the staging manifest, token-list
                                 SHA-256s, failed tokens, statistics and its own maxima
    OUT/<split>/shard_*.cfs      one record per scene: `cfjax.data.schema.FIELDS` plus the
                                 `navsim` field group (token, timestamp_us, polygon_object,
                                 reference_states)
    OUT/<split>/vlm/shard_*.cfs  shard group `vlm` (if the staging has it): per scene token,
                                 vlm_hidden bf16 (L, D), vlm_pad_rows and the VLM cache's
                                 command / status check values
    OUT/<split>/cam/shard_*.cfs  shard group `cam`: token, the 4 original JPEG files
                                 [CAM_F0, CAM_B0, CAM_L0, CAM_R0] concatenated, their sizes,
                                 intrinsics and sensor2lidar
    OUT/tokens/<split>.txt       the split's tokens (packed and failed), one a line
    OUT/failures.jsonl           one line per scene that was not packed (split, file, token,
                                 field)

A set for `experiments.train` needs a `train` and a `test` split: pack one staging folder,
then add the other with --add (same --reach and --vlm-dim). --add refuses a token that is
in a split of OUT already, and a split name OUT has; it writes the new split folder
complete before it replaces the manifest, so OUT always reads as a whole set.

Every record is in the frame-3 rear-axle frame (x forward, y left): transforms are done in
float64 from the global metric cache, then cast to float32. The model inputs: the BEV raster
(`render_bev`: the world's channels, drawn from the cache's map rings, route and the log's
history boxes), ego status, driving command, the expert's 8 poses and `expert_long` (the
release's cubic spline over the 10 future poses, `cfjax.world.planner.long_target`). The PDM
scene: every ring of every kept map object (holes and MultiPolygon parts are rings of their
object, `polygon_object`), the route centreline with its original vertices, the tracks of
the 51 occupancy maps, and PDM-Closed's 41 reference states (what navsim simulates as
proposal 0; `reference` holds 8 of them for viewing and the model).

Reductions are exact only: a map object or agent is dropped when it lies entirely outside
the reach box |x|, |y| <= reach (default 150 m >= 30 m/s x 4 s + a car) in the ego frame, where
no candidate inside the box can meet it; the reach is recorded in the manifest. Nothing is
simplified or truncated: padding sizes are the maxima over the packed scenes (written with
p99.9 to the manifest, `padding`), and a scene over a budget given with --max-* is a failure
naming file, token and field. Synthetic-world semantics without a NAVSIM counterpart hold
their "none" values (closed_exit -1, hazard False, twin_* -1, ...); there is no VLM state
(L = 0, unless the staging has the vlm group) and no caption.

Lane centrelines and the speed limit (staging group "map", `export.py --maps`; `map_lanes`).
Without it, `lane_points` is (0, 2), `lane_num_points` (0,) and `speed_limit` 0, and the
output is byte for byte what it was before the group existed. With it (the staging
manifest's "groups" lists "map", and every scene carries `MAP_REQUIRED` and
`map_lane_speed_limit_mps`: the nuPlan map's LANE / LANE_CONNECTOR baselines around the
frame-3 ego, global, float64):
- `lane_points` / `lane_num_points`: every baseline whose polyline (its segments, not only
  its vertices) has a point in the reach box, kept whole, in the staging's order (sorted by
  id, layer), transformed to the ego frame in float64, resampled along its arc length at
  uniform steps of at most 2 m (k = ceil(length / 2 m) + 1 points, both end points the
  baseline's own), then cast to float32; the other baselines are dropped (counted in the
  manifest's `navsim.splits[name].maps.lanes_dropped`);
- `speed_limit` [m/s]: `SPEED_LIMIT_RULE`: the lowest `speed_limit_mps` among the lanes whose
  id is in the cache's `route_lane_ids` (route-corrected; matched by id, as navsim marks
  on-route map objects), whose limit is known (not NaN) and whose baseline polyline has a
  point with 0 <= x <= reach, |y| <= reach (ahead of the rear axle, in the box); 0 when there
  is none (the synthetic world's "none"; a mapped limit of 0 m/s reads the same);
- a scene whose map query square (`map_query_xy` +- `map_query_radius`, global axes) does not
  hold the whole reach box fails (field map_query_radius): lanes inside the box could be
  missing. A malformed group fails the scene naming file, token and field.
The manifest then records `navsim.maps` (spacing, the speed-limit rule) and, per split,
`navsim.splits[name].maps` (lanes staged / dropped, per-scene counts, speed limits found);
both are absent for a set packed without maps. `--add` refuses to mix the two (field
`navsim.maps`). The pack version stays 3: no field changes, and a v3 set without
`navsim.maps` is exactly a set packed without maps.

Shard groups. The staging manifest's "groups" (a subset of ["vlm", "cam"]) says which extra
arrays every scene carries (`GROUP_REQUIRED`: `vlm_hidden_bf16` uint16 (L, D) bf16 bit
patterns, `vlm_pad_rows`, `vlm_command_one_hot` (4,), `vlm_status_feature` (8,); or
`camera_jpeg` uint8 (NJ,), `camera_jpeg_size` (4,), `camera_intrinsics` (4, 3, 3),
`camera_sensor2lidar` (4, 4, 4)). Each group is written to its own shards, one record per
core record, same shard names, same order, each record carrying the token: a loader reads a
group only when its model needs it and joins by index, checking the token. A scene lacking a
listed group's arrays, or whose check values disagree with its log, is a failure (file,
token, field); `--add` refuses a split whose groups are not the set's. The manifest records
`shard_groups`, `navsim.vlm` {length, dim} and `navsim.vlm_length` (the longest L over the
splits); the VLM width D is the set's `world.vlm_dim`.
"""

from __future__ import annotations

import argparse
import glob
import hashlib
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path

import ml_dtypes
import numpy as np

from cfjax.data.schema import (
    CAMERA_VIEWS,
    SCHEMA_VERSION,
    DataError,
    encode_token,
    validate_record,
)
from cfjax.data.shards import write_shard
from cfjax.metrics.scene import AGENT_TYPES, NUM_OBSERVATION_STEPS, MapLayer, ObjectType

# 2: several splits per set (navsim.splits); 3: ego_history. The "map" group (lane_points,
# speed_limit filled, navsim.maps) needs no bump: same fields and dtypes; a v3 set without
# navsim.maps is exactly a set packed without maps (no reader needs to tell them apart: the
# loader does not read lane_points and passes speed_limit through).
PACK_VERSION = 3
SCENE_TYPE_NAVSIM = 5  # world scene types are 0 .. 4
GROUPS = ("navsim",)
DEFAULT_REACH = 150.0  # m
DEFAULT_VLM_DIM = 64  # the synthetic world's default width, so world-trained planners fit

# Log-side arrays of a staging scene (navsim_bridge/export.py::export_log): dtype kind and
# shape, with symbols for per-scene sizes.
LOG_REQUIRED: dict[str, tuple[str, tuple]] = {
    "token": ("U", ()),
    "log_name": ("U", ()),
    "timestamp_us": ("i", ()),
    "expert_poses": ("f", (8, 3)),
    "future_poses": ("f", (10, 3)),
    "history_poses": ("f", (4, 3)),
    "ego_velocity": ("f", (4, 2)),
    "ego_acceleration": ("f", (4, 2)),
    "driving_command": ("i", (4, 4)),
    "traffic_lights": ("i", ("T", 2)),
    "history_box": ("f", (4, "H", 7)),
    "history_present": ("b", (4, "H")),
    "history_names": ("U", ("H",)),
    "history_tokens": ("U", ("H",)),
}
# Metric-cache arrays the pack reads beyond `cfjax.navsim.metric_cache.REQUIRED`.
EXTRA_REQUIRED: dict[str, tuple[str, tuple]] = {
    "route_lane_ids": ("U", ("N",)),
    "observation_tokens": ("U", ("A",)),
}
# OpenScene gt_names -> TrackedObjectType (history-only tracks have no metric-cache type).
NAME_TYPES = {
    "vehicle": ObjectType.VEHICLE, "pedestrian": ObjectType.PEDESTRIAN,
    "bicycle": ObjectType.BICYCLE, "traffic_cone": ObjectType.TRAFFIC_CONE,
    "barrier": ObjectType.BARRIER, "czone_sign": ObjectType.CZONE_SIGN,
    "generic_object": ObjectType.GENERIC_OBJECT,
}  # fmt: skip
# Padding sizes and the per-scene count each is the maximum of.
SIZE_FIELDS = {
    "polygons": "polygon_num_vertices",  # rings
    "vertices": "polygon_vertices",  # vertices of the longest ring
    "centerline": "centerline",
    "agents": "agent_type",
}


class PackError(DataError):
    """A staging scene cannot be packed; names the staging file, the token and the field."""


# --------------------------------------------------------------------------- staging input


def _check_arrays(rec: dict, spec: dict, path: str, token: str, what: str) -> None:
    from cfjax.navsim.metric_cache import check_arrays

    check_arrays(rec, spec, PackError, path, token, f"{what}; a partial export? re-export the "
                 "scene", empty_any_dtype=True)  # fmt: skip


def check_scene(rec: dict, path: str, token: str) -> dict:
    """The arrays of one staging scene, checked (log side, metric cache, their agreement)."""
    from cfjax.navsim.metric_cache import MetricCacheError, check_metric_cache

    _check_arrays(rec, LOG_REQUIRED, path, token, "log stage")
    if str(rec["token"]) != token:
        why = f"the scene's arrays hold token {str(rec['token'])!r}, the shard lists {token!r}"
        raise PackError(path, token, "token", why)
    try:
        check_metric_cache(rec, path, token)
    except MetricCacheError as e:
        raise PackError(e.file, e.scene, e.field, e.why + " (metric-cache stage; export with "
                        "--metric-cache)") from None  # fmt: skip
    _check_arrays(rec, EXTRA_REQUIRED, path, token, "metric-cache stage")
    cmd = rec["driving_command"][3]
    if sorted(cmd.tolist()) != [0, 0, 0, 1]:
        why = f"frame 3's command {cmd.tolist()} is not one-hot (left, straight, right, unknown)"
        raise PackError(path, token, "driving_command", why)
    if "cache_time_us" in rec and int(rec["cache_time_us"]) != int(rec["timestamp_us"]):
        raise PackError(path, token, "cache_time_us", f"metric cache at "
                        f"{int(rec['cache_time_us'])} us, log frame 3 at "
                        f"{int(rec['timestamp_us'])} us")  # fmt: skip
    return rec


# Shard groups a staging scene may carry (navsim_bridge/staging_inputs.py; the staging
# manifest's "groups" lists those every scene has): exact dtype and shape per array.
GROUP_REQUIRED: dict[str, dict[str, tuple[str, tuple]]] = {
    "vlm": {
        "vlm_hidden_bf16": ("uint16", ("L", "D")),  # bf16 bit patterns of hidden_states[-1]
        "vlm_pad_rows": ("int", ()),
        "vlm_command_one_hot": ("float", (4,)),
        "vlm_status_feature": ("float", (8,)),
    },
    "cam": {
        "camera_jpeg": ("uint8", ("NJ",)),
        "camera_jpeg_size": ("int", (4,)),
        "camera_intrinsics": ("float", (4, 3, 3)),
        "camera_sensor2lidar": ("float", (4, 4, 4)),
    },
}
STATUS_ATOL = 1e-4  # vlm_status_feature's v / a against the log's (float32 both)

# The optional "map" staging group (navsim_bridge/staging_inputs.py::map_arrays, export.py
# --maps): the nuPlan map's LANE / LANE_CONNECTOR objects around the frame-3 ego, global
# frame, float64. It is no shard group: it fills the core record's lane_points /
# lane_num_points / speed_limit. map_lane_speed_limit_mps (NaN: none) is checked by hand.
MAP_GROUP = "map"
MAP_REQUIRED: dict[str, tuple[str, tuple]] = {
    "map_lane_ids": ("U", ("M",)),
    "map_lane_layer": ("i", ("M",)),
    "map_lane_num_points": ("i", ("M",)),
    "map_lane_baseline": ("f", ("V", 3)),
    "map_query_xy": ("f", (2,)),
    "map_query_radius": ("f", ()),
}
LANE_LAYERS = (int(MapLayer.LANE), int(MapLayer.LANE_CONNECTOR))
LANE_SPACING = 2.0  # m: lane_points are resampled at most this far apart (the schema's 2 m)
SPEED_LIMIT_RULE = (
    "lowest known speed_limit_mps of the on-route lanes (id in route_lane_ids) whose baseline "
    "polyline has a point with 0 <= x <= reach, |y| <= reach in the frame-3 ego frame; 0 if none"
)


def _listed_groups(manifest: dict | None, path: str) -> list[str]:
    listed = (manifest or {}).get("groups", [])
    if not isinstance(listed, list) or not all(isinstance(g, str) for g in listed):
        raise PackError(path, "-", "groups", f"{listed!r}, wanted a list of group names")
    known = [*GROUP_REQUIRED, MAP_GROUP]
    unknown = sorted(set(listed) - set(known))
    if unknown:
        raise PackError(path, "-", "groups", f"{unknown} are unknown (this cfjax packs "
                        f"{known})")  # fmt: skip
    return listed


def staging_groups(manifest: dict | None, path: str) -> tuple[str, ...]:
    """The shard groups a staging folder's manifest lists ("groups"), in cfjax's order
    (vlm, cam); () without a manifest or the entry. An unknown name raises PackError; "map"
    is known but no shard group (`staging_maps`)."""
    listed = _listed_groups(manifest, path)
    return tuple(g for g in GROUP_REQUIRED if g in listed)


def staging_maps(manifest: dict | None, path: str) -> bool:
    """Whether the staging manifest lists the "map" group (export.py --maps): then every
    scene must carry `MAP_REQUIRED` and the records get lane centrelines and speed limits."""
    return MAP_GROUP in _listed_groups(manifest, path)


def _check_group_arrays(rec: dict, group: str, path: str, token: str) -> dict[str, int]:
    sizes: dict[str, int] = {}
    for name, (kind, shape) in GROUP_REQUIRED[group].items():
        if name not in rec:
            raise PackError(
                path,
                token,
                name,
                f"absent, but the staging manifest lists group "
                f"{group!r} (a partial export of that group? re-export the scene)",
            )
        arr = np.asarray(rec[name])
        ok = {"int": arr.dtype.kind in "iu", "float": arr.dtype.kind == "f"}.get(
            kind, arr.dtype == np.dtype(kind))  # fmt: skip
        if not ok or arr.ndim != len(shape):
            raise PackError(path, token, name, f"dtype {arr.dtype} shape {arr.shape}, wanted "
                            f"{kind} {shape}")  # fmt: skip
        for n, want in zip(arr.shape, shape):
            if (n != want) if isinstance(want, int) else (sizes.setdefault(want, n) != n):
                raise PackError(path, token, name, f"shape {arr.shape}, wanted {shape} with "
                                f"{sizes}")  # fmt: skip
        if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
            raise PackError(path, token, name, "non-finite values")
    return sizes


def build_group_records(rec: dict, path: str, token: str, scene_id: int,
                        groups: tuple[str, ...], vlm_dim: int) -> dict[str, dict]:  # fmt: skip
    """{group: record} of one checked staging scene's shard groups (`SHARD_GROUPS`).

    vlm: `vlm_hidden` bfloat16 (L, D) (the uint16 bit patterns viewed, not converted, so the
    bits are the VLM's), `vlm_pad_rows` int32 in 0 .. L, and the cache's command one-hot (4,)
    and status feature (8,) float32, which must agree with the log's frame 3 (command exactly,
    v / a within STATUS_ATOL). cam: the 4 JPEG files as stored, each starting with the JPEG
    start-of-image and ending with the end-of-image marker. Raises PackError naming the
    staging field."""
    out: dict[str, dict] = {}
    base = {"scene_id": np.int64(scene_id), "token": encode_token(token)}
    if "vlm" in groups:
        sizes = _check_group_arrays(rec, "vlm", path, token)
        if sizes["L"] < 1 or sizes["D"] != vlm_dim:
            raise PackError(path, token, "vlm_hidden_bf16", f"shape {rec['vlm_hidden_bf16'].shape}"
                            f", wanted (L >= 1, {vlm_dim}): the set's VLM width (--vlm-dim, or "
                            "the first scene's)")  # fmt: skip
        hidden = np.ascontiguousarray(rec["vlm_hidden_bf16"]).view(ml_dtypes.bfloat16)
        pad_rows = int(rec["vlm_pad_rows"])
        if not 0 <= pad_rows <= sizes["L"]:
            raise PackError(path, token, "vlm_pad_rows", f"{pad_rows}, wanted 0 .. {sizes['L']}")
        cmd = np.asarray(rec["vlm_command_one_hot"], np.float32)
        want_cmd = rec["driving_command"][3].astype(np.float32)
        if not np.array_equal(cmd, want_cmd):
            raise PackError(path, token, "vlm_command_one_hot", f"{cmd.tolist()}, the log's "
                            f"frame-3 command is {want_cmd.tolist()}: a VLM state of another "
                            "scene?")  # fmt: skip
        status = np.asarray(rec["vlm_status_feature"], np.float32)
        want = np.concatenate([want_cmd, rec["ego_velocity"][3], rec["ego_acceleration"][3]])
        if not np.allclose(status, want.astype(np.float32), rtol=0, atol=STATUS_ATOL):
            raise PackError(
                path,
                token,
                "vlm_status_feature",
                f"{status.tolist()}, the log's "
                f"frame 3 gives (command, v, a) {want.astype(np.float32).tolist()}",
            )
        out["vlm"] = {**base, "vlm_hidden": hidden, "vlm_pad_rows": np.int32(pad_rows),
                      "vlm_command_one_hot": cmd, "vlm_status_feature": status}  # fmt: skip
    if "cam" in groups:
        _check_group_arrays(rec, "cam", path, token)
        blob = np.ascontiguousarray(rec["camera_jpeg"])
        size = np.asarray(rec["camera_jpeg_size"], np.int64)
        if size.min() < 4 or int(size.sum()) != blob.size:
            raise PackError(
                path,
                token,
                "camera_jpeg_size",
                f"{size.tolist()} bytes, wanted "
                f"4 views of >= 4 bytes summing to the {blob.size} of camera_jpeg",
            )
        starts = np.concatenate([[0], np.cumsum(size)])
        for v, view in enumerate(CAMERA_VIEWS):
            one = blob[starts[v] : starts[v + 1]]
            if bytes(one[:2]) != b"\xff\xd8" or bytes(one[-2:]) != b"\xff\xd9":
                raise PackError(path, token, "camera_jpeg", f"view {v} ({view}, bytes "
                                f"{starts[v]} .. {starts[v + 1]}) is no whole JPEG file (no "
                                "start / end-of-image marker)")  # fmt: skip
        out["cam"] = {
            **base,
            "camera_jpeg": blob,
            "camera_jpeg_size": size.astype(np.int32),
            "camera_intrinsics": rec["camera_intrinsics"].astype(np.float32),
            "camera_sensor2lidar": rec["camera_sensor2lidar"].astype(np.float32),
        }
    return out


def staging_vlm_width(files: list[str]) -> int | None:
    """D of the first `vlm_hidden_bf16` in the staging files (only that member is read), or
    None if there is none."""
    for f in files:
        try:
            with np.load(f, allow_pickle=False) as z:
                for k in z.files:
                    if k.endswith("/vlm_hidden_bf16") and z[k].ndim == 2:
                        return int(z[k].shape[1])
        except Exception:  # noqa: BLE001 - an unreadable shard is reported by the pack
            continue
    return None


def staging_files(staging: str | os.PathLike) -> list[str]:
    files = sorted(glob.glob(os.path.join(str(staging), "shard_*.npz")))
    if not files:
        raise FileNotFoundError(f"{staging}: no staging shards (shard_*.npz); run "
                                "navsim_bridge/export.py --out there first")  # fmt: skip
    return files


def staging_tokens(path: str) -> list[str]:
    """The `tokens` of one staging shard (only that member is read)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if "tokens" not in z.files:
                raise PackError(path, "*", "tokens", "absent: not an export.py staging shard")
            return [str(t) for t in z["tokens"]]
    except PackError:
        raise
    except Exception as e:  # noqa: BLE001 - zipfile, OSError, ValueError: all mean unreadable
        why = (f"not a readable npz ({type(e).__name__}: {e}); a partial copy or an "
               "interrupted export? Re-export the shard")  # fmt: skip
        raise PackError(path, "*", "-", why) from None


def read_staging_shard(path: str) -> tuple[list[str], dict[str, dict], list[dict]]:
    """(tokens, token -> raw arrays, failures) of one staging shard.

    A shard that does not load raises PackError (field "-"); a scene whose arrays are
    missing or extra gives a failure entry; arrays are not checked here (`check_scene`)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 - zipfile, OSError, ValueError: all mean unreadable
        raise PackError(
            path,
            "*",
            "-",
            f"not a readable npz ({type(e).__name__}: {e}); a "
            "partial copy or an interrupted export? Re-export the shard",
        ) from None
    if "tokens" not in arrays:
        raise PackError(path, "*", "tokens", "absent: not an export.py staging shard")
    tokens = [str(t) for t in arrays.pop("tokens")]
    scenes: dict[str, dict] = {t: {} for t in tokens}
    failures = []
    for key, value in arrays.items():
        if "/" not in key:
            continue
        idx, name = key.split("/", 1)
        i = int(idx) if idx.isdigit() else -1
        if not 0 <= i < len(tokens):
            failures.append({"file": path, "token": "*", "field": key, "error": f"scene index "
                             f"{idx} but the shard lists {len(tokens)} tokens"})  # fmt: skip
            continue
        scenes[tokens[i]][name] = value
    return tokens, scenes, failures


# --------------------------------------------------------------------------- frames


def _wrap(a):
    """(-pi, pi] as atan2(sin, cos), as `cfjax.kinematics.wrap_angle` and nuPlan do."""
    return np.arctan2(np.sin(a), np.cos(a))


def _to_local_xy(xy: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Global (..., 2) points -> the frame of `origin` (x, y, heading), float64."""
    c, s = np.cos(origin[2]), np.sin(origin[2])
    d = xy - origin[:2]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def _to_local_pose(pose: np.ndarray, origin: np.ndarray) -> np.ndarray:
    return np.concatenate([_to_local_xy(pose[..., :2], origin),
                           _wrap(pose[..., 2:3] - origin[2])], -1)  # fmt: skip


def _rotate_in(v: np.ndarray, heading: float) -> np.ndarray:
    """Global vectors (..., 2) into a frame of heading `heading` (velocities)."""
    c, s = np.cos(heading), np.sin(heading)
    return np.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], -1)


def _box_outside(box: np.ndarray, reach: float) -> np.ndarray:
    """(...) True where boxes (..., 5) lie entirely outside |x|, |y| <= reach (a box's
    circumscribed square is tested: conservative, keeps every box that could reach in)."""
    r = 0.5 * np.hypot(box[..., 3], box[..., 4])
    return (np.abs(box[..., 0]) - r > reach) | (np.abs(box[..., 1]) - r > reach)


# --------------------------------------------------------------------------- map lanes


def _segments_meet_box(p0: np.ndarray, p1: np.ndarray, lo, hi) -> np.ndarray:
    """(S,) True where the segment p0 -> p1 ((S, 2) each) has a point in the closed box
    lo <= (x, y) <= hi (Liang-Barsky clipping of the segment's parameter t in [0, 1])."""
    t_lo = np.zeros(len(p0))
    t_hi = np.ones(len(p0))
    ok = np.ones(len(p0), bool)
    d = p1 - p0
    with np.errstate(divide="ignore", invalid="ignore"):
        for k in range(2):
            flat = d[:, k] == 0  # parallel to this axis: inside its slab or never
            ok &= ~flat | ((p0[:, k] >= lo[k]) & (p0[:, k] <= hi[k]))
            a = (lo[k] - p0[:, k]) / d[:, k]
            b = (hi[k] - p0[:, k]) / d[:, k]
            t_lo = np.where(flat, t_lo, np.maximum(t_lo, np.minimum(a, b)))
            t_hi = np.where(flat, t_hi, np.minimum(t_hi, np.maximum(a, b)))
    return ok & (t_lo <= t_hi)


def _polylines_meet_box(points: np.ndarray, counts: np.ndarray, lo, hi) -> np.ndarray:
    """(M,) True where polyline m (points (V, 2) concatenated, counts (M,) >= 2 each) has a
    point in the closed box lo <= (x, y) <= hi: one of its segments does."""
    opens = np.ones(len(points), bool)  # vertex i opens segment i -> i + 1 of its polyline
    opens[np.cumsum(counts) - 1] = False  # a polyline's last vertex opens none
    owner = np.repeat(np.arange(len(counts)), counts - 1)
    hit = _segments_meet_box(points[:-1][opens[:-1]], points[1:][opens[:-1]], lo, hi)
    out = np.zeros(len(counts), bool)
    np.logical_or.at(out, owner, hit)
    return out


def resample_polyline(points: np.ndarray, spacing: float = LANE_SPACING) -> np.ndarray:
    """(n, 2) points (n >= 2) -> (k, 2) points along its arc length, uniformly spaced
    L / (k - 1) <= spacing apart, k = max(ceil(L / spacing), 1) + 1 (L its length [m]); the
    first and last points are the polyline's own end points, every point lies on it."""
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))])
    k = max(math.ceil(s[-1] / spacing), 1) + 1
    q = np.linspace(0.0, s[-1], k)
    out = np.stack([np.interp(q, s, points[:, 0]), np.interp(q, s, points[:, 1])], -1)
    out[0], out[-1] = points[0], points[-1]  # exactly, whatever interp rounds
    return out


def map_lanes(rec: dict, path: str, token: str, origin: np.ndarray,
              reach: float) -> tuple[np.ndarray, np.ndarray, float, dict]:  # fmt: skip
    """(lane_points (NLP, 2) float64, lane_num_points (NL,) int32, speed_limit [m/s], counts)
    of a staging scene's "map" group, in the frame of `origin` (x, y, heading: the frame-3
    rear axle, global).

    Lanes: every LANE / LANE_CONNECTOR baseline whose polyline has a point in the reach box
    |x|, |y| <= reach (an exact reduction: a lane that never enters the box is dropped
    whole, a kept one is kept whole), in the staging's order (sorted by id, layer), each
    resampled along its arc length (`resample_polyline`: at most LANE_SPACING = 2 m apart,
    both end points kept). Transformed in float64; the caller casts to float32.
    Speed limit: `SPEED_LIMIT_RULE`. Raises PackError (field of the map group) on a malformed
    group, and when the map query square (map_query_xy +- map_query_radius, global axes)
    does not hold the whole reach box, since lanes in the box could then be missing.
    """
    _check_arrays(rec, MAP_REQUIRED, path, token, "map stage: the staging manifest lists "
                  "group 'map'")  # fmt: skip
    ids = [str(i) for i in rec["map_lane_ids"]]
    m = len(ids)
    if "map_lane_speed_limit_mps" not in rec:
        raise PackError(path, token, "map_lane_speed_limit_mps", "absent (map stage: the "
                        "staging manifest lists group 'map')")  # fmt: skip
    limit = np.asarray(rec["map_lane_speed_limit_mps"])
    if limit.shape != (m,) or (m and limit.dtype.kind != "f"):
        raise PackError(path, token, "map_lane_speed_limit_mps", f"dtype {limit.dtype} shape "
                        f"{limit.shape}, wanted float ({m},) like map_lane_ids")  # fmt: skip
    limit = limit.astype(np.float64)
    if np.isinf(limit).any() or (limit < 0).any():
        raise PackError(path, token, "map_lane_speed_limit_mps", "infinite or negative values "
                        "(NaN is the only 'no limit')")  # fmt: skip
    counts = rec["map_lane_num_points"].astype(np.int64)
    base = rec["map_lane_baseline"].astype(np.float64)
    if m and (counts.min() < 2 or counts.sum() != len(base)):
        raise PackError(path, token, "map_lane_num_points", f"each lane needs >= 2 points and "
                        f"they must sum to the {len(base)} rows of map_lane_baseline")  # fmt: skip
    layers = rec["map_lane_layer"].astype(np.int64)
    bad = sorted({int(v) for v in layers} - set(LANE_LAYERS))
    if bad:
        raise PackError(path, token, "map_lane_layer", f"layers {bad}, wanted LANE "
                        f"{LANE_LAYERS[0]} / LANE_CONNECTOR {LANE_LAYERS[1]}")  # fmt: skip
    if len(set(zip(ids, layers.tolist()))) != m:
        raise PackError(path, token, "map_lane_ids", "an (id, layer) repeats")
    q = rec["map_query_xy"].astype(np.float64)
    radius = float(rec["map_query_radius"])
    # The ego-frame reach box's corners lie within reach (|cos h| + |sin h|) of the origin
    # in each global axis; the query square must hold them all.
    need = np.abs(origin[:2] - q).max() + reach * (abs(np.cos(origin[2])) + abs(np.sin(origin[2])))
    if not radius >= need:
        raise PackError(path, token, "map_query_radius", f"{radius} m around {q.tolist()} does "
                        f"not hold the +-{reach} m reach box (needs >= {need:.3f} m at this "
                        "heading): re-export with a larger --map-radius or pack with a smaller "
                        "--reach")  # fmt: skip
    if m == 0:
        return np.zeros((0, 2)), np.zeros(0, np.int32), 0.0, {"lanes": 0, "lanes_dropped": 0}
    local = _to_local_xy(base[:, :2], origin)
    keep = _polylines_meet_box(local, counts, (-reach, -reach), (reach, reach))
    ahead = _polylines_meet_box(local, counts, (0.0, -reach), (reach, reach))
    route = {str(t) for t in rec["route_lane_ids"]}
    known = ahead & np.array([i in route for i in ids]) & ~np.isnan(limit)
    speed = float(limit[known].min()) if known.any() else 0.0
    starts = np.concatenate([[0], np.cumsum(counts)])
    lanes = [resample_polyline(local[starts[i] : starts[i + 1]]) for i in np.flatnonzero(keep)]
    points = np.concatenate(lanes) if lanes else np.zeros((0, 2))
    num = np.array([len(p) for p in lanes], np.int32)
    return points, num, speed, {"lanes": m, "lanes_dropped": int((~keep).sum())}


# --------------------------------------------------------------------------- BEV


def render_bev(cfg, rings, layers, objects, on_route, history_box, history_present,
               agent_type) -> np.ndarray:  # fmt: skip
    """Binary raster (C, H, W) uint8 with the world's channels (`cfjax.world.bev.CHANNELS`).

    rings: (V_r, 2) ego-frame rings; layers / objects / on_route per ring. An object's
    area is the even-odd union of its rings (holes stay empty, as shapely's `contains`).
    Drivable: ROADBLOCK, INTERSECTION, CARPARK_AREA (NAVSIM's drivable layers); lane lines:
    every edge of the LANE rings (nuPlan rings carry no boundary order, so the world's
    end-cap rule does not apply); route: on-route LANE / LANE_CONNECTOR objects.
    history_box (A, 4, 5), history_present (A, 4): boxes at -1.5, -1, -0.5, 0 s.
    """
    from cfjax.world import bev as B

    pts = cfg.pixel_centres().reshape(-1, 2)
    out = np.zeros((B.NUM_CHANNELS, cfg.size, cfg.size), bool)

    def area(select) -> np.ndarray:
        mask = np.zeros((cfg.size, cfg.size), bool)
        for ob in sorted({int(o) for o, s in zip(objects, select) if s}):
            inside = np.zeros_like(mask)
            for ring, o in zip(rings, objects):
                if o == ob:
                    one = np.zeros_like(mask)
                    B._fill(one, cfg, [ring])
                    inside ^= one
            mask |= inside
        return mask

    drivable = {int(MapLayer.ROADBLOCK), int(MapLayer.INTERSECTION), int(MapLayer.CARPARK_AREA)}
    lanes = {int(MapLayer.LANE), int(MapLayer.LANE_CONNECTOR)}
    out[0] = area([int(ly) in drivable for ly in layers])
    _edges(out[1], cfg, [r for r, ly in zip(rings, layers) if int(ly) == int(MapLayer.LANE)])
    out[2] = area([bool(r) and int(ly) in lanes for ly, r in zip(layers, on_route)])
    moving = np.isin(agent_type, [int(t) for t in AGENT_TYPES])
    flat = out.reshape(B.NUM_CHANNELS, -1)
    pad = cfg.resolution / 2
    for c, k in ((3, 3), (4, 2), (5, 1), (6, 0)):
        flat[c] = B._boxes(pts, history_box[moving & history_present[:, k], k], pad)
    flat[7] = B._boxes(pts, history_box[~moving & history_present[:, 3], 3], pad)
    return out.astype(np.uint8)


def _edges(mask: np.ndarray, cfg, rings: list[np.ndarray]) -> None:
    """Set the pixels every edge of `rings` passes through (sampled at half a pixel)."""
    if not rings:
        return
    from cfjax.world.bev import draw_segments

    a = np.concatenate(rings)
    draw_segments(mask, cfg, a, np.concatenate([np.roll(r, -1, axis=0) for r in rings]))


# --------------------------------------------------------------------------- one record


def build_record(rec: dict, path: str, token: str, scene_id: int, reach: float = DEFAULT_REACH,
                 bev_cfg=None, vlm_dim: int = DEFAULT_VLM_DIM, render: bool = True,
                 maps: bool = False) -> tuple[dict, dict]:  # fmt: skip
    """(schema record with the navsim group, reduction counts) of one checked staging scene.

    All geometry goes to the frame-3 rear-axle frame in float64 before the float32 cast.
    render False leaves the BEV all zero (the statistics pass does not need it). maps True:
    the scene's "map" group fills lane_points / lane_num_points / speed_limit (`map_lanes`)
    and the counts get lanes, lanes_dropped, lane_points and speed_limit; maps False: no
    lanes and speed_limit 0, the "none" values.
    """
    from cfjax.navsim.metric_cache import reference_poses_local
    from cfjax.world.bev import NUM_CHANNELS, BevConfig
    from cfjax.world.planner import long_target

    bev_cfg = bev_cfg or BevConfig()
    f32 = np.float32
    ego = rec["ego_state"].astype(np.float64)
    origin = ego[:3]

    # Map: every ring, grouped per object; objects wholly outside the reach box dropped.
    counts = rec["drivable_area_map_ring_num_vertices"].astype(np.int64)
    ring_obj = rec["drivable_area_map_ring_object"].astype(np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)])
    verts = _to_local_xy(rec["drivable_area_map_ring_vertices"].astype(np.float64), origin)
    rings = [verts[starts[i] : starts[i + 1]] for i in range(len(counts))]
    n_obj = len(rec["drivable_area_map_map_types"])
    lo = np.full((n_obj, 2), np.inf)
    hi = np.full((n_obj, 2), -np.inf)
    for r, o in zip(rings, ring_obj):
        lo[o] = np.minimum(lo[o], r.min(0))
        hi[o] = np.maximum(hi[o], r.max(0))
    keep_obj = np.all(lo <= reach, -1) & np.all(hi >= -reach, -1)
    if np.any(np.diff(ring_obj) < 0):
        raise PackError(path, token, "drivable_area_map_ring_object", "rings of one object are "
                        "not adjacent (export.py writes them object by object)")  # fmt: skip
    new_id = np.cumsum(keep_obj) - 1
    kept_rings = [i for i, o in enumerate(ring_obj) if keep_obj[o]]
    ring_list = [rings[i] for i in kept_rings]
    obj = new_id[ring_obj[kept_rings]].astype(np.int32)
    layer_obj = rec["drivable_area_map_map_types"].astype(np.int64)
    route_obj = rec["drivable_area_map_on_route"].astype(bool)
    layers = layer_obj[ring_obj[kept_rings]]
    on_route = route_obj[ring_obj[kept_rings]]
    bad = sorted({int(v) for v in layers} - {int(m) for m in MapLayer})
    if bad:
        raise PackError(path, token, "drivable_area_map_map_types", f"layers {bad} are no "
                        "SemanticMapLayer cfjax knows")  # fmt: skip

    # Agents: the occupancy-map tracks, then tracks seen only in the history frames.
    box_g = rec["observation_box"].astype(np.float64)
    present = rec["observation_present"].astype(bool)
    box = np.zeros_like(box_g)
    box[..., :3] = _to_local_pose(box_g[..., :3], origin)
    box[..., 3:] = box_g[..., 3:]
    box[~present] = 0.0  # absent steps hold zeros, as the synthetic world writes
    obs_tokens = [str(t) for t in rec["observation_tokens"]]
    hist_tokens = [str(t) for t in rec["history_tokens"]]
    hist = _history_boxes(rec)  # (H, 4, 5) in the frame-3 frame
    hist_present = rec["history_present"].astype(bool).T  # (H, 4)
    col = {t: i for i, t in enumerate(hist_tokens)}
    known = set(obs_tokens)
    extra = [t for t in hist_tokens if t not in known]
    tokens_all = obs_tokens + extra
    a = len(tokens_all)
    agent_box = np.zeros((a, NUM_OBSERVATION_STEPS, 5))
    agent_box[: len(obs_tokens)] = box
    agent_present = np.zeros((a, NUM_OBSERVATION_STEPS), bool)
    agent_present[: len(obs_tokens)] = present
    agent_vel = np.zeros((a, NUM_OBSERVATION_STEPS, 2))
    vel = _rotate_in(rec["unique_objects_velocity"].astype(np.float64), origin[2])
    agent_vel[: len(obs_tokens)] = vel[:, None, :]
    h_box = np.zeros((a, 4, 5))
    h_present = np.zeros((a, 4), bool)
    for k, t in enumerate(tokens_all):
        if t in col:
            h_box[k] = hist[col[t]]
            h_present[k] = hist_present[col[t]]
    h_box[~h_present] = 0.0
    a_type = np.zeros(a, np.int64)
    a_type[: len(obs_tokens)] = rec["unique_objects_type"]
    dynamic = np.zeros(a, bool)
    dynamic[: len(obs_tokens)] = rec["unique_objects_is_agent"]
    names = [str(n) for n in rec["history_names"]]
    for k, t in enumerate(extra):
        name = names[col[t]]
        if name not in NAME_TYPES:
            raise PackError(path, token, "history_names", f"track {t}: class {name!r} is "
                            f"none of {sorted(NAME_TYPES)}")  # fmt: skip
        a_type[len(obs_tokens) + k] = int(NAME_TYPES[name])
        dynamic[len(obs_tokens) + k] = NAME_TYPES[name] in AGENT_TYPES
    far = np.where(agent_present, _box_outside(agent_box, reach), True).all(-1)
    far &= np.where(h_present, _box_outside(h_box, reach), True).all(-1)
    keep_a = ~far
    order = np.argsort(tokens_all, kind="stable")  # agent_id: index among sorted track tokens
    agent_id = np.empty(a, np.int64)
    agent_id[order] = np.arange(a)

    # Ego, targets, reference.
    vel0, acc0 = rec["ego_velocity"][3].astype(np.float64), rec["ego_acceleration"][3]
    cmd = rec["driving_command"][3].astype(np.float64)
    ego_status = np.concatenate([np.zeros(3), vel0, acc0.astype(np.float64), cmd])
    initial = ego.copy()
    initial[:3] = 0.0  # columns 3.. are body-frame quantities: unchanged by the frame
    ref_states = rec["trajectory_states"].astype(np.float64).copy()
    ref_states[:, :3] = _to_local_pose(ref_states[:, :3], origin)
    reference = reference_poses_local(ego, rec["trajectory_states"].astype(np.float64))
    cl = rec["centerline_states_se2"].astype(np.float64)
    centerline = _to_local_pose(cl, origin)
    route = {str(t) for t in rec["route_lane_ids"]}
    lights = [(str(int(i)), bool(r)) for i, r in rec["traffic_lights"]]
    on_route_lights = [r for i, r in lights if i in route]
    light = 2 if any(on_route_lights) else (1 if on_route_lights else 0)
    lane_points, lane_num_points, speed_limit = np.zeros((0, 2)), np.zeros(0, np.int32), 0.0
    if maps:
        lanes = map_lanes(rec, path, token, origin, reach)
        lane_points, lane_num_points, speed_limit, lane_counts = lanes

    kept_box = agent_box[keep_a]
    kept_hbox = h_box[keep_a]
    kept_hpresent = h_present[keep_a]
    kept_type = a_type[keep_a]
    if render:
        bev = render_bev(bev_cfg, ring_list, layers, obj, on_route, kept_hbox, kept_hpresent,
                         kept_type)  # fmt: skip
    else:
        bev = np.zeros((NUM_CHANNELS, bev_cfg.size, bev_cfg.size), np.uint8)
    nb = math.ceil(bev_cfg.size**2 / 8)
    packed = np.packbits(bev.reshape(bev.shape[0], -1), axis=-1)[:, :nb]
    record = {
        "scene_id": np.int64(scene_id),
        "scene_type": np.int8(SCENE_TYPE_NAVSIM),
        "command": np.int8(int(np.argmax(rec["driving_command"][3]))),
        "attempts": np.int16(0),
        "ego_status": ego_status.astype(f32),
        "initial_state": initial.astype(f32),
        "expert": rec["expert_poses"].astype(f32),
        "expert_long": long_target(rec["future_poses"].astype(np.float64)).astype(f32),
        "expert_blind": rec["expert_poses"].astype(f32),  # no semantic facts to switch off
        "reference": reference.astype(f32),
        "reference_candidates": reference[None].astype(f32),  # the 15 proposals are not cached
        "bev": packed,
        "polygon_vertices": (np.concatenate(ring_list) if ring_list else np.zeros((0, 2))).astype(
            f32
        ),  # fmt: skip
        "polygon_num_vertices": np.array([len(r) for r in ring_list], np.int32),
        "polygon_layer": layers.astype(np.int8),
        "polygon_on_route": on_route.astype(bool),
        "lane_points": lane_points.astype(f32),  # empty without the "map" group
        "lane_num_points": lane_num_points,
        "centerline": centerline.astype(f32),
        "agent_box": kept_box.astype(f32),
        "agent_velocity": agent_vel[keep_a].astype(f32),
        "agent_present": agent_present[keep_a],
        "agent_history_box": kept_hbox.astype(f32),
        "agent_history_present": kept_hpresent,
        "agent_type": kept_type.astype(np.int8),
        "agent_is_dynamic": dynamic[keep_a],
        "agent_id": agent_id[keep_a].astype(np.int32),
        "traffic_light": np.int8(light),
        "closed_exit": np.int8(-1),
        "route_exit": np.int8(-1),
        "stop_distance": np.float32(-1),
        "hazard": np.bool_(False),
        "hazard_distance": np.float32(-1),
        "construction": np.bool_(False),
        "lead_braking": np.bool_(False),
        "lane_change": np.int8(0),
        "speed_limit": np.float32(speed_limit),  # 0: none known (or no "map" group)
        "decision_distance": np.float32(-1),
        "twin_id": np.int32(-1),
        "twin_fact": np.int8(-1),
        "twin_side": np.int8(-1),
        "caption": np.zeros((0,), np.uint8),
        "vlm_hidden": np.zeros((0, vlm_dim), ml_dtypes.bfloat16),
        "token": encode_token(token),
        "timestamp_us": np.int64(rec["timestamp_us"]),
        "polygon_object": obj,
        "reference_states": ref_states.astype(f32),
        "ego_history": ego_history(rec).astype(f32),
    }
    for name, value in record.items():
        if np.asarray(value).dtype.kind == "f" and not np.all(np.isfinite(np.asarray(value))):
            raise PackError(path, token, name, "non-finite after the ego-frame transform")
    reduced = {
        "objects": n_obj, "objects_dropped": int((~keep_obj).sum()),
        "rings_dropped": len(rings) - len(kept_rings),
        "agents": a, "agents_dropped": int(far.sum()),
    }  # fmt: skip
    if maps:
        reduced.update(lane_counts, lane_points=int(len(lane_points)), speed_limit=speed_limit)
    return record, reduced


def ego_history(rec: dict) -> np.ndarray:
    """(4, 11) float64: frames 0..3 of a staging scene in the `ego_status` layout, [x, y,
    heading (the frame's pose in the frame-3 rear-axle frame), vx, vy, ax, ay, command
    one-hot (4)], as the release's ego feature per history frame (its `full_history_status`
    option). Row 3 is `ego_status` itself: frame 3's own pose is (0, 0, 0)."""
    return np.concatenate([
        rec["history_poses"].astype(np.float64), rec["ego_velocity"].astype(np.float64),
        rec["ego_acceleration"].astype(np.float64), rec["driving_command"].astype(np.float64),
    ], axis=-1)  # fmt: skip


def _history_boxes(rec: dict) -> np.ndarray:
    """(H, 4, 5) history boxes (x, y, heading, length, width) in the frame-3 frame.

    gt_boxes (x, y, z, length, width, height, yaw) are each in its own frame's ego frame;
    history_poses (4, 3) are those frames' poses in the frame-3 frame."""
    raw = rec["history_box"].astype(np.float64)  # (4, H, 7)
    poses = rec["history_poses"].astype(np.float64)  # (4, 3)
    out = np.zeros(raw.shape[:2] + (5,))
    for k in range(4):
        x0, y0, h0 = poses[k]
        c, s = np.cos(h0), np.sin(h0)
        x, y = raw[k, :, 0], raw[k, :, 1]
        out[k, :, 0] = x0 + c * x - s * y
        out[k, :, 1] = y0 + s * x + c * y
        out[k, :, 2] = _wrap(raw[k, :, 6] + h0)
        out[k, :, 3:] = raw[k, :, 3:5]
    return out.transpose(1, 0, 2)


def record_sizes(record: dict) -> dict[str, int]:
    """The per-scene counts the padding sizes cover (`SIZE_FIELDS`)."""
    n = record["polygon_num_vertices"]
    return {
        "polygons": int(n.size),
        "vertices": int(n.max()) if n.size else 0,
        "centerline": int(record["centerline"].shape[0]),
        "agents": int(record["agent_type"].shape[0]),
    }


# --------------------------------------------------------------------------- the pack


def _summary(values: list[int]) -> dict[str, float]:
    """max, mean and min of per-scene counts (0 for none)."""
    if not values:
        return {"max": 0, "mean": 0.0, "min": 0}
    return {"max": int(max(values)), "mean": float(np.mean(values)), "min": int(min(values))}


def _percentile(values: list[int], q: float) -> float:
    return float(np.percentile(np.asarray(values, np.float64), q)) if values else 0.0


def statistics(sizes: list[dict[str, int]]) -> dict[str, dict[str, float]]:
    """Per size: max, p99.9, p99, mean over scenes (the padding is chosen from these)."""
    out = {}
    for key in SIZE_FIELDS:
        v = [s[key] for s in sizes]
        out[key] = {"max": int(max(v)) if v else 0, "p99.9": _percentile(v, 99.9),
                    "p99": _percentile(v, 99), "mean": float(np.mean(v)) if v else 0.0}  # fmt: skip
    return out


def _map_statistics(reduced: list[dict]) -> dict:
    """The per-split record of the "map" group: lanes staged / dropped (outside the reach
    box), kept lanes and lane points per scene, and the speed limits found."""
    known = [r["speed_limit"] for r in reduced if r["speed_limit"] > 0]
    return {
        "lanes": int(sum(r["lanes"] for r in reduced)),
        "lanes_dropped": int(sum(r["lanes_dropped"] for r in reduced)),
        "lanes_per_scene": _summary([r["lanes"] - r["lanes_dropped"] for r in reduced]),
        "lane_points_per_scene": _summary([r["lane_points"] for r in reduced]),
        "speed_limit": {"scenes_known": len(known), "scenes_none": len(reduced) - len(known),
                        "min_mps": min(known, default=0.0), "max_mps": max(known, default=0.0)},
    }  # fmt: skip


def token_list_sha256(tokens: list[str]) -> str:
    """SHA-256 of the sorted tokens joined by newlines (export.py's manifest value)."""
    return hashlib.sha256("\n".join(sorted(tokens)).encode()).hexdigest()


def _budgets(args) -> dict[str, int | None]:
    return {"polygons": args.max_rings, "vertices": args.max_ring_vertices,
            "centerline": args.max_centerline, "agents": args.max_agents}  # fmt: skip


def _read_tokens_file(path: str) -> list[str]:
    with open(path) as fh:
        return [line.strip() for line in fh if line.strip()]


def _existing_set(out: str, split: str, reach: float, vlm_dim: int, world: dict, channels: list,
                  groups: tuple[str, ...] = (),
                  maps: bool = False) -> tuple[dict, dict[str, str]]:  # fmt: skip
    """(manifest, token -> its split) of the packed set `out` that --add extends; refuses a
    set packed with another reach / VLM width / raster / shard groups / use of the maps, or
    one that has `split` already."""
    manifest = read_packed_manifest(out)
    path = os.path.join(out, "manifest.json")
    nav = manifest["navsim"]
    if split in manifest["splits"]:
        raise PackError(path, "-", f"splits.{split}", f"{out} has split {split!r} already "
                        f"(splits {sorted(manifest['splits'])}); pick another --split name or "
                        "repack the whole set")  # fmt: skip
    for field, have, want in (("navsim.reach_m", nav["reach_m"], float(reach)),
                              ("world", manifest.get("world"), world),
                              ("bev_channels", manifest.get("bev_channels"),
                               channels)):  # fmt: skip
        if have != want:
            raise PackError(path, "-", field, f"the set has {have!r}, this pack would write "
                            f"{want!r} (--reach / --vlm-dim must be the set's)")  # fmt: skip
    have_groups = list(manifest.get("shard_groups", []))
    if have_groups != list(groups):
        raise PackError(path, "-", "shard_groups", f"the set has shard groups {have_groups}, "
                        f"the staging of split {split!r} {list(groups)} (its manifest.json "
                        "'groups'): every split of a set carries the same groups; re-export "
                        "the split with them (or without)")  # fmt: skip
    if ("maps" in nav) != maps:
        have = "with" if "maps" in nav else "without"
        why = (f"the set was packed {have} map lanes, the staging of split {split!r} has "
               f"{'a' if maps else 'no'} 'map' group: in a set every split has lane "
               "centrelines and speed limits, or none has; re-export the split with (or "
               "without) --maps")  # fmt: skip
        raise PackError(path, "-", "navsim.maps", why)
    owner: dict[str, str] = {}
    for name in manifest["splits"]:
        listed = os.path.join(out, "tokens", f"{name}.txt")
        if not os.path.exists(listed):
            why = (f"absent: the token list of split {name!r} (needed to refuse a token in "
                   "two splits); repack the set")  # fmt: skip
            raise PackError(listed, "-", "tokens", why)
        for t in _read_tokens_file(listed):
            owner[t] = name
    return manifest, owner


def pack(staging: str | os.PathLike, out: str | os.PathLike, split: str = "navtest",
         stats_only: bool = False, reach: float = DEFAULT_REACH, shard_size: int = 256,
         vlm_dim: int | None = None, budgets: dict | None = None, overwrite: bool = False,
         log=print, add: bool = False) -> dict:  # fmt: skip
    """Pack (module docstring); returns the manifest (stats_only: the statistics only).

    add False: a new set with one split, written into a temporary sibling folder and renamed
    to `out` at the end, so `out` exists only complete; FileExistsError if `out` exists and
    not overwrite. add True: `split` is added to the packed set `out` (same reach, raster and
    VLM width; a token of the staging that is in one of its splits already is refused before
    anything is written); the split folder is renamed in complete, then the manifest is
    replaced, with the padding the maximum over all splits (the loader pads every split to
    it). Scene ids continue after the set's tokens, so they stay unique over the splits.

    Shard groups: the staging manifest's "groups" (vlm, cam) are written as
    `out/<split>/<group>/shard_*.cfs`, one group record per core record, same file names and
    record order (`build_group_records`); a scene lacking a listed group's arrays fails.
    vlm_dim None: the set's (add), else the staging's VLM width (vlm group), else
    DEFAULT_VLM_DIM."""
    from cfjax.world.bev import CHANNELS, BevConfig

    staging, out = str(staging), str(out)
    if not split or "/" in split or split.startswith(".") or split == "tokens":
        raise ValueError(f"--split: {split!r}, wanted a folder name (not 'tokens')")
    budgets = {k: v for k, v in (budgets or {}).items() if v is not None}
    if add and overwrite:
        raise ValueError("--add and --overwrite exclude each other")
    if not stats_only and not add and os.path.exists(out) and not overwrite:
        raise FileExistsError(f"{out} exists; pass --overwrite to replace it, or --add to add "
                              f"split {split!r} to it")  # fmt: skip
    files = staging_files(staging)
    source_manifest = None
    src_path = os.path.join(staging, "manifest.json")
    if os.path.exists(src_path):
        with open(src_path) as fh:
            source_manifest = json.load(fh)
    groups = staging_groups(source_manifest, src_path)
    maps = staging_maps(source_manifest, src_path)
    has_set = os.path.exists(os.path.join(out, "manifest.json"))
    if vlm_dim is None and add and not stats_only and has_set:
        vlm_dim = int(read_packed_manifest(out)["world"]["vlm_dim"])
    if vlm_dim is None:
        vlm_dim = (staging_vlm_width(files) if "vlm" in groups else None) or DEFAULT_VLM_DIM
    start = time.time()
    bev_cfg = BevConfig()
    world = {"bev": {"size": bev_cfg.size, "resolution": bev_cfg.resolution,
                     "behind": bev_cfg.behind}, "vlm_dim": int(vlm_dim)}  # fmt: skip
    old, owner = None, {}
    if add and not stats_only and not os.path.exists(os.path.join(out, "manifest.json")):
        raise FileNotFoundError(f"{out}: no packed set to add split {split!r} to; pack its "
                                "first split without --add")  # fmt: skip
    if add and not stats_only:
        old, owner = _existing_set(out, split, reach, vlm_dim, world, list(CHANNELS), groups,
                                   maps)  # fmt: skip
    failures: list[dict] = []
    # Pass 1: the tokens of every shard (an npz member read alone), for the scene ids.
    shard_tokens: dict[str, list[str]] = {}
    unreadable = []
    for f in files:
        try:
            shard_tokens[f] = staging_tokens(f)
        except PackError as e:
            failures.append({"file": e.file, "token": e.scene, "field": e.field, "error": str(e)})
            unreadable.append(f)
    for t in (source_manifest or {}).get("failed_tokens", []):
        failures.append({"file": os.path.join(staging, "failures.jsonl"), "token": t,
                         "field": "-", "error": "failed in the export (see the staging "
                         "failures.jsonl)"})  # fmt: skip
    seen: dict[str, str] = {}
    for f, tokens in shard_tokens.items():
        for t in tokens:
            if t in seen:
                raise PackError(f, t, "tokens", f"token repeats one of {seen[t]}")
            seen[t] = f
    all_tokens = sorted(set(seen) | {x["token"] for x in failures if x["token"] != "*"})
    both = [t for t in all_tokens if t in owner]
    if both:
        where = seen.get(both[0], os.path.join(staging, "failures.jsonl"))
        raise PackError(where, both[0], "tokens", f"token is in split {owner[both[0]]!r} of "
                        f"{out} already ({len(both)} such tokens: {both[:5]}); a token may be "
                        f"in one split only")  # fmt: skip
    offset = len(owner)
    scene_id = {t: offset + i for i, t in enumerate(all_tokens)}
    if add:
        tmp = os.path.join(out, f".{split}.tmp{os.getpid()}")
    else:
        parent = os.path.dirname(os.path.abspath(out))
        tmp = os.path.join(parent, f".{os.path.basename(out)}.tmp{os.getpid()}")
    if not stats_only:
        os.makedirs(os.path.dirname(os.path.abspath(tmp)), exist_ok=True)
        if os.path.exists(tmp):
            shutil.rmtree(tmp)
        os.makedirs(os.path.join(tmp, split))
    meta = {"world": world, "split": split, "bev_channels": list(CHANNELS),
            "navsim": {"pack_version": PACK_VERSION, "reach_m": float(reach)}}  # fmt: skip
    files_out: dict[str, int] = {}
    buffer: list[dict] = []
    group_buffer: dict[str, list[dict]] = {g: [] for g in groups}

    def flush() -> None:
        # Shards are written as they fill, so memory holds one shard of records at a time;
        # each group's shard takes the core shard's name and records, in the same order.
        if buffer:
            name = f"shard_{len(files_out):05d}.cfs"
            write_shard(os.path.join(tmp, split, name), buffer, meta, groups=GROUPS)
            for g, recs in group_buffer.items():
                os.makedirs(os.path.join(tmp, split, g), exist_ok=True)
                write_shard(os.path.join(tmp, split, g, name), recs, {**meta, "shard_group": g},
                            groups=(g,), core=False)  # fmt: skip
                recs.clear()
            files_out[name] = len(buffer)
            buffer.clear()

    # Pass 2: shard by shard (in the order of their first token), scenes in token order.
    sizes, reduced, packed_tokens = [], [], []
    vlm_rows, pad_rows, camera_bytes = [], [], []
    for f in sorted(shard_tokens, key=lambda f: min(shard_tokens[f], default="")):
        try:
            tokens, raw, bad = read_staging_shard(f)
        except PackError as e:
            for t in shard_tokens[f]:
                failures.append({"file": e.file, "token": t, "field": e.field, "error": str(e)})
            continue
        failures.extend(bad)
        for token in sorted(tokens):
            try:
                rec = check_scene(raw[token], f, token)
                rec, red = build_record(rec, f, token, scene_id[token], reach, bev_cfg, vlm_dim,
                                        render=not stats_only, maps=maps)  # fmt: skip
                size = record_sizes(rec)
                for key, cap in budgets.items():
                    if size[key] > cap:
                        why = (f"{size[key]} {key} exceed the budget {cap} (--max-*: raise "
                               "it; nothing is truncated)")  # fmt: skip
                        raise PackError(f, token, SIZE_FIELDS[key], why)
                validate_record(rec, f, token, GROUPS)
                extra = build_group_records(raw[token], f, token, scene_id[token], groups,
                                            vlm_dim)  # fmt: skip
                for g, r in extra.items():
                    validate_record(r, f, token, (g,), core=False)
            except DataError as e:
                failures.append({"file": e.file, "token": str(e.scene), "field": e.field,
                                 "error": str(e)})  # fmt: skip
                continue
            sizes.append(size)
            reduced.append(red)
            packed_tokens.append(token)
            if "vlm" in extra:
                vlm_rows.append(int(extra["vlm"]["vlm_hidden"].shape[0]))
                pad_rows.append(int(extra["vlm"]["vlm_pad_rows"]))
            if "cam" in extra:
                camera_bytes.append(int(extra["cam"]["camera_jpeg"].size))
            if not stats_only:
                buffer.append(rec)
                for g, r in extra.items():
                    group_buffer[g].append(r)
                if len(buffer) == shard_size:
                    flush()
    if not stats_only:
        flush()
    stats = statistics(sizes)
    group_stats: dict = {}
    if "vlm" in groups:
        group_stats["vlm"] = {"dim": int(vlm_dim), "length": _summary(vlm_rows),
                              "pad_rows": _summary(pad_rows)}  # fmt: skip
    if "cam" in groups:
        group_stats["cam"] = {"jpeg_bytes": _summary(camera_bytes)}
    map_stats = _map_statistics(reduced) if maps else None
    # Tokens of unreadable staging files are unknown; the export manifest still counts them.
    listed = {x.get("shard"): x.get("tokens", 0) for x in (source_manifest or {}).get("shards", [])}
    lost = sum(int(listed.get(os.path.basename(f), 0)) for f in unreadable)
    n = len(all_tokens) + lost
    failed = sorted({x["token"] for x in failures} - {"*"})
    if stats_only:
        log(json.dumps({**stats, **group_stats, **({"maps": map_stats} if maps else {})},
                       indent=1))  # fmt: skip
        log(f"statistics of {split}: N = {n}, {len(sizes)} scenes readable, {len(failed)} "
            f"failed ({time.time() - start:.1f} s)")  # fmt: skip
        out_stats = {"statistics": stats, "shard_groups": group_stats, "failures": failures}
        if maps:
            out_stats["maps"] = map_stats
        return out_stats
    own_pad = {k: max(stats[k]["max"], 2 if k == "centerline" else 1) for k in SIZE_FIELDS}
    entry = {
        "source": source_manifest, "staging": os.path.abspath(staging),
        "staging_files": [os.path.basename(f) for f in files],
        "reductions": {k: int(sum(r[k] for r in reduced)) for k in
                       ("objects", "objects_dropped", "rings_dropped", "agents",
                        "agents_dropped")},
        "statistics": stats, "padding": own_pad, "budgets": budgets,
        "tokens_sha256": token_list_sha256(all_tokens),
        "packed_tokens_sha256": token_list_sha256(packed_tokens),
        "num_tokens": n, "num_packed": len(packed_tokens), "failed_tokens": failed,
        "tokens_in_unreadable_files": lost,
        "unreadable_staging_files": [os.path.basename(f) for f in unreadable],
        "scene_id_offset": offset, "shard_groups": group_stats,
    }  # fmt: skip
    if maps:  # absent: packed without maps, as every set before the "map" group
        entry["maps"] = map_stats
    splits_nav = dict(old["navsim"]["splits"]) if old else {}
    splits_nav[split] = entry
    # One padding for every split: the loader pads each batch to the manifest's sizes.
    pad = {k: max(s["padding"][k] for s in splits_nav.values()) for k in SIZE_FIELDS}
    # vlm_length 0: no VLM states (the trainer refuses a Flow that reads them); else the
    # longest scene's L over every split (the loader pads each split to it).
    vlm_length = max((s.get("shard_groups", {}).get("vlm", {}).get("length", {}).get("max", 0)
                      for s in splits_nav.values()), default=0)  # fmt: skip
    navsim = {"pack_version": PACK_VERSION, "reach_m": float(reach), "groups": list(GROUPS),
              "padding": pad, "vlm_length": int(vlm_length), "splits": splits_nav}  # fmt: skip
    if "vlm" in groups:
        navsim["vlm"] = {"length": int(vlm_length), "dim": int(vlm_dim), "dtype": "bfloat16"}
    if maps:  # absent: no lane centrelines, speed_limit 0 (a set packed without maps)
        navsim["maps"] = {"lane_spacing_m": LANE_SPACING, "speed_limit": SPEED_LIMIT_RULE,
                          "source": "staging group 'map' (export.py --maps)"}  # fmt: skip
    splits = dict(old["splits"]) if old else {}
    splits[split] = {"scenes": len(packed_tokens), "shards": len(files_out), "files": files_out}
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "generator": "cfjax.data.navsim",
        "world": world,
        "bev_channels": list(CHANNELS),
        "splits": splits,
        "shard_groups": list(groups),
        "navsim": navsim,
    }
    new_failures = [{**x, "split": split} for x in failures]
    root = out if add else tmp
    os.makedirs(os.path.join(root, "tokens"), exist_ok=True)
    if add:
        old_failures = []
        if os.path.exists(os.path.join(out, "failures.jsonl")):
            with open(os.path.join(out, "failures.jsonl")) as fh:
                old_failures = [json.loads(line) for line in fh if line.strip()]
        _write_atomic(os.path.join(out, "tokens", f"{split}.txt"),
                      "".join(t + "\n" for t in all_tokens))  # fmt: skip
        os.replace(os.path.join(tmp, split), os.path.join(out, split))
        shutil.rmtree(tmp)
        _write_atomic(os.path.join(out, "failures.jsonl"), "".join(
            json.dumps(x, sort_keys=True) + "\n" for x in old_failures + new_failures))  # fmt: skip
        # The manifest last: until it lists the split, the set reads as before.
        _write_atomic(os.path.join(out, "manifest.json"),
                      json.dumps(manifest, indent=1, sort_keys=True))  # fmt: skip
    else:
        with open(os.path.join(root, "tokens", f"{split}.txt"), "w") as fh:
            fh.write("".join(t + "\n" for t in all_tokens))
        with open(os.path.join(root, "failures.jsonl"), "w") as fh:
            for x in new_failures:
                fh.write(json.dumps(x, sort_keys=True) + "\n")
        with open(os.path.join(root, "manifest.json"), "w") as fh:
            json.dump(manifest, fh, indent=1, sort_keys=True)
        if os.path.exists(out):
            shutil.rmtree(out)
        os.replace(tmp, out)
    whole = (f", {len(unreadable)} unreadable staging files ({lost} tokens by the export "
             "manifest)") if unreadable else ""  # fmt: skip
    log(f"pack {split}: N = {n} tokens, {len(packed_tokens)} packed, {len(failed)} failed{whole} "
        f"({time.time() - start:.1f} s) -> {out} (splits {sorted(splits)})")  # fmt: skip
    for x in failures[:20]:
        log(f"  failed: {x['error']}")
    if len(failures) > 20:
        log(f"  ... and {len(failures) - 20} more in {os.path.join(out, 'failures.jsonl')}")
    return manifest


def _write_atomic(path: str, text: str) -> None:
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)


def split_info(manifest: dict, split: str) -> dict:
    """The packed manifest's entry of one split (`navsim.splits[split]`: failed tokens,
    token-list hashes, statistics, its own padding maxima, staging source)."""
    return manifest["navsim"]["splits"][split]


def read_packed_manifest(root: str | os.PathLike) -> dict:
    """The manifest of a packed NAVSIM set, checked: a cfjax data set of this schema
    (`cfjax.data.loader.read_manifest`) written by this pack version."""
    from cfjax.data.loader import read_manifest
    from cfjax.data.schema import SchemaVersionError

    root = str(root)
    manifest = read_manifest(root)
    nav = manifest.get("navsim")
    path = os.path.join(root, "manifest.json")
    if not isinstance(nav, dict):
        raise DataError(path, "-", "navsim", "absent: not a packed NAVSIM set (python -m "
                        "cfjax.data.navsim pack STAGING OUT)")  # fmt: skip
    if nav.get("pack_version") != PACK_VERSION:
        raise SchemaVersionError(
            path,
            "-",
            "navsim.pack_version",
            f"packed by version "
            f"{nav.get('pack_version')}, this cfjax reads {PACK_VERSION}; "
            "repack it (python -m cfjax.data.navsim pack STAGING OUT)",
        )
    return manifest


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m cfjax.data.navsim",
                                description=__doc__.split("\n")[0])  # fmt: skip
    sub = p.add_subparsers(dest="command", required=True)
    q = sub.add_parser("pack", help="staging npz -> cfjax data set")
    q.add_argument("staging", type=Path, help="export.py's --out folder")
    q.add_argument("out", type=Path, help="data set folder to write")
    q.add_argument("--split", default="navtest", help="split name (the folder under OUT)")
    q.add_argument("--stats", action="store_true", help="statistics pass only: print the "
                   "per-scene size statistics, write nothing")  # fmt: skip
    q.add_argument(
        "--reach",
        type=float,
        default=DEFAULT_REACH,
        help="half side [m] of the "
        "ego-frame box outside which whole map objects / agents are dropped",
    )
    q.add_argument("--shard-size", type=int, default=256)
    q.add_argument("--vlm-dim", type=int, default=None, help="VLM width D of the set (a "
                   "planner's must match); default: the staging's VLM states' width (group "
                   f"vlm), the set's (--add), else {DEFAULT_VLM_DIM}")  # fmt: skip
    for name, what in (
        ("rings", "rings"),
        ("ring-vertices", "vertices of one ring"),
        ("centerline", "centreline points"),
        ("agents", "agents"),
    ):
        q.add_argument(
            f"--max-{name}",
            type=int,
            default=None,
            help=f"budget of {what} per "
            "scene: a scene over it fails (default: none, the padding grows)",
        )
    q.add_argument("--overwrite", action="store_true", help="replace an existing OUT")
    q.add_argument("--add", action="store_true", help="add --split to the packed set OUT "
                   "(same --reach, --vlm-dim and shard groups; a token in two splits is "
                   "refused)")  # fmt: skip
    args = p.parse_args(argv)
    try:
        result = pack(args.staging, args.out, args.split, args.stats, args.reach,
                      args.shard_size, args.vlm_dim, _budgets(args), args.overwrite,
                      add=args.add)  # fmt: skip
    except (FileNotFoundError, FileExistsError, ValueError, DataError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if "navsim" in result:
        nav = split_info(result, args.split)
        return 1 if nav["failed_tokens"] or nav["unreadable_staging_files"] else 0
    return 1 if result["failures"] else 0


if __name__ == "__main__":
    sys.exit(main())
