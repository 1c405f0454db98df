"""Export NAVSIM v1.1 scenes to version-neutral staging npz files (runs in the navsim env).

    python navsim_bridge/export.py --logs $OPENSCENE_DATA_ROOT/navsim_logs/test \
        --metric-cache $NAVSIM_EXP_ROOT/metric_cache --split navtest --out STAGING \
        [--vlm-cache VLM_CACHE] [--sensor-blobs $OPENSCENE_DATA_ROOT/sensor_blobs/test]
        [--maps $NUPLAN_MAPS_ROOT [--map-version nuplan-maps-v1.0] [--map-radius 213]]

Environment: the one `setup_env.sh` builds (Python 3.11, numpy 1.23.5, navsim v1.1 and
nuplan-devkit on the path). cfjax reads the output with numpy >= 2 (`allow_pickle=False`).

Tokens: every scene of the logs that navsim's own `filter_scenes` yields for
`SceneFilter(num_history_frames=4, num_future_frames=10, frame_interval=1, has_route=True)`,
intersected with `--tokens` (a file, one token a line: the split's token list) if given, and
sorted. Shard k holds tokens[k S : (k + 1) S].

Per shard, `OUT/shard_{k:05d}.npz` holds `tokens` (n,) and, for scene i of the shard, arrays
named `{i:05d}/<name>`:
- from the log (navsim `Scene`, no map): `token`, `log_name`, `timestamp_us`,
  `expert_poses` (8, 3) and `future_poses` (10, 3) f64 (`Scene.get_future_trajectory`),
  `history_poses` (4, 3) f64, `ego_velocity` / `ego_acceleration` (4, 2), `driving_command`
  (4, 4), `traffic_lights` (T, 2) int64 (lane connector id, is red) of frame 3, and the
  history agents `history_box` (4, H, 7) / `history_present` (4, H) / `history_names` (H,) /
  `history_tokens` (H,) of frames 0..3, each box in its own frame's ego frame;
- with `--metric-cache`, the metric cache in cfjax's metric-cache layout (global frame,
  float64, every ring of every map object): `ego_state`, `trajectory_states`, `drivable_*`,
  `route_lane_ids`, `centerline_*`, `observation_*`, `unique_objects_*`;
- with `--vlm-cache DIR` (group "vlm"; needs torch, the release's files are pickles of torch
  tensors), from `DIR/<log_name>/<token>/internvl_feature.gz`: `vlm_hidden_bf16` uint16
  (L, D) (bf16 bits of `last_hidden_state`), `vlm_pad_rows` int32 (), `vlm_command_one_hot`
  float32 (4,), `vlm_status_feature` float32 (8,);
- with `--sensor-blobs DIR` (group "cam"), frame 3's cameras [CAM_F0, CAM_B0, CAM_L0, CAM_R0]
  from `DIR/<cams[ch]["data_path"]>`: `camera_jpeg` uint8 (NJ,) (the original files,
  concatenated), `camera_jpeg_size` int32 (4,), `camera_intrinsics` float32 (4, 3, 3),
  `camera_sensor2lidar` float32 (4, 4, 4);
- with `--maps DIR` (group "map"; DIR is NUPLAN_MAPS_ROOT), the LANE and LANE_CONNECTOR
  objects near the frame-3 ego in the global frame, float64, sorted by (id, layer):
  `map_lane_ids` (M,), `map_lane_layer` int32 (M,), `map_lane_num_points` int32 (M,),
  `map_lane_baseline` (V, 3) (`baseline_path.discrete_path` x, y, heading, every vertex),
  `map_lane_speed_limit_mps` (M,) (NaN where nuPlan has none), `map_query_xy` (2,),
  `map_query_radius` ().
`staging_inputs.py` (numpy only) defines and builds the optional groups' arrays.

The map is opened the way navsim v1.1 opens it for the metric cache (`NavSimScenario.map_api`):
frame 3's `map_location` ("las_vegas" read as "us-nv-las-vegas-strip", as NavSimScenario
does; then one of nuPlan's MAP_LOCATIONS), `get_maps_api(DIR, --map-version, location)`
(nuPlan's map_factory, looked up in navsim's navsim_scenario module, lru-cached), then
`get_proximal_map_objects(Point2D(x, y), --map-radius, [LANE, LANE_CONNECTOR])` at the frame-3
ego rear axle (navsim's `EgoStatus.ego_pose`). nuPlan selects every object whose polygon
meets the axis-aligned square [x +- r] x [y +- r]; the default r = 213 m >= 150 m x sqrt(2)
holds the pack's default reach box (+-150 m in the ego frame) at any heading, and the pack
checks that per scene. Before nuPlan is called, the exporter checks the files nuPlan will
read, so that a failure names them: DIR/<version>.json (the map versions) and
DIR/<location>/<map version>/map.gpkg. nuPlan's GPKGMapsDB opens all four locations' files
and creates DIR/.maplocks, so DIR must be writable and hold all four maps.

Sizes per scene of the optional groups: "vlm" 2 L D bytes = 8.6 MB for the official
(2800, 1536); "cam" the 4 original JPEGs, ~1 MB for 1920 x 1080 (an estimate); "map" 24 bytes
a baseline vertex plus ~30 a lane (15 KB on the fixture's fake map; not measured on a real
nuPlan map, where it grows with the lanes in the 2r x 2r square). A 256-scene
shard with both is ~2.5 GB on disk. A shard is streamed into its zip one scene at a time, so
the exporter holds one scene's arrays, not a shard's (a smaller --shard-size gives smaller
files, not less memory).

A shard is written to a temporary name and renamed, so a file that exists is complete; a rerun
skips shards whose file loads, has this exporter version, lists the expected tokens and holds
every group now requested (a shard written without `--vlm-cache` or `--maps` is redone when it
is given; one with other `--map-version` / `--map-radius` values too).
A scene that fails at a stage (log, metric_cache, vlm, camera, map) is left out of its shard and
appended to `OUT/failures.jsonl` (token, stage, file, field, error, traceback); the run prints
N, the exported and the failed count, and `OUT/manifest.json` records the commits, the split,
the SHA-256 of the token list, the optional groups, the VLM (L, D), the shards and every
failed token. A map failure (stage "map") names the file (the versions json, the map.gpkg,
or the log for an unknown `map_location`) and the field (`map_location`, `map_version`, or
the object, e.g. `LANE[20003].baseline_path.discrete_path`).
"""

from __future__ import annotations

import argparse
import gzip
import hashlib
import json
import lzma
import os
import pickle
import sys
import time
import traceback
import zipfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # staging_inputs.py sits beside this
import staging_inputs as SI  # noqa: E402

# 2: optional groups "vlm" / "cam", per-shard `groups`, shards streamed scene by scene.
# 3: optional group "map" (lane baselines, speed limits), per-shard `map_params`.
EXPORTER_VERSION = 3
STAGES = ("log", "metric_cache", "map", "vlm", "camera")
OPTIONAL_GROUPS = ("vlm", "cam", "map")
VLM_KEYS = {"history_trajectory": (4, 3), "high_command_one_hot": (4,),
            "last_hidden_state": None, "status_feature": (8,)}  # fmt: skip


class ExportError(SI.InputError):
    """A per-token failure: file, token, stage (and field) it concerns."""


# --------------------------------------------------------------------------- log stage


def scene_filter():
    from navsim.common.dataclasses import SceneFilter

    return SceneFilter(num_history_frames=4, num_future_frames=10, frame_interval=1,
                       has_route=True, max_scenes=None, log_names=None, tokens=None)  # fmt: skip


def find_scenes(logs: Path, tokens: list[str] | None) -> dict[str, list[dict]]:
    """token -> its 14 frame dicts, by navsim's `filter_scenes` (the navtrain / navtest rule)."""
    from navsim.common.dataloader import filter_scenes

    f = scene_filter()
    if tokens is not None:
        f.tokens = list(tokens)
    return filter_scenes(logs, f)


def _no_map(*args, **kwargs):
    return None


def export_log(token: str, frames: list[dict], log_file: str) -> dict[str, np.ndarray]:
    """The log-derived arrays of one scene (no map is opened)."""
    from navsim.common.dataclasses import Scene, SensorConfig

    for k, fr in enumerate(frames):
        if "anns" not in fr:
            why = f"frame {k} ({fr.get('token')}) has no 'anns' (a log without annotations)"
            raise ExportError(token, "log", log_file, why)
    # The only map access of navsim's data classes; the scene's poses need no map.
    Scene._build_map_api = staticmethod(_no_map)
    scene = Scene.from_scene_dict_list(frames, None, num_history_frames=4, num_future_frames=10,
                                       sensor_config=SensorConfig.build_no_sensors())  # fmt: skip
    if scene.scene_metadata.initial_token != token:
        raise ExportError(
            token, "log", log_file, f"frame 3 token {scene.scene_metadata.initial_token}"
        )
    hist = scene.frames[:4]
    names = sorted({t for fr in frames[:4] for t in fr["anns"]["track_tokens"]})
    col = {t: i for i, t in enumerate(names)}
    box = np.zeros((4, len(names), 7))
    present = np.zeros((4, len(names)), bool)
    kind = np.array([""] * len(names), dtype=object)
    for k, fr in enumerate(frames[:4]):
        for j, t in enumerate(fr["anns"]["track_tokens"]):
            box[k, col[t]] = fr["anns"]["gt_boxes"][j]
            present[k, col[t]] = True
            kind[col[t]] = fr["anns"]["gt_names"][j]
    lights = frames[3].get("traffic_lights") or []
    return {
        "token": np.array(token),
        "log_name": np.array(scene.scene_metadata.log_name),
        "timestamp_us": np.array(int(frames[3]["timestamp"]), np.int64),
        "expert_poses": np.asarray(scene.get_future_trajectory(8).poses, np.float64),
        "future_poses": np.asarray(scene.get_future_trajectory(10).poses, np.float64),
        "history_poses": np.asarray(scene.get_history_trajectory().poses, np.float64),
        "ego_velocity": np.stack([np.asarray(f.ego_status.ego_velocity, np.float64) for f in hist]),
        "ego_acceleration": np.stack(
            [np.asarray(f.ego_status.ego_acceleration, np.float64) for f in hist]
        ),
        "driving_command": np.stack(
            [np.asarray(f.ego_status.driving_command, np.int64) for f in hist]
        ),  # fmt: skip
        "traffic_lights": np.array([[int(a), int(b)] for a, b in lights], np.int64).reshape(-1, 2),
        "history_box": box,
        "history_present": present,
        "history_names": np.array([str(x) for x in kind], dtype=str),
        "history_tokens": np.array(names, dtype=str),
    }


# --------------------------------------------------------------------------- metric-cache stage

V11_MEMBERS = ("trajectory", "ego_state", "observation", "centerline", "route_lane_ids",
               "drivable_area_map")  # fmt: skip


def metric_cache_path(root: Path, log_name: str, token: str) -> Path:
    return root / log_name / "unknown" / token / "metric_cache.pkl"


def _rings(geom) -> list[tuple[np.ndarray, int, bool]]:
    """(vertices not closed, part, is_exterior) for a Polygon / MultiPolygon."""
    parts = list(geom.geoms) if geom.geom_type == "MultiPolygon" else [geom]
    out = []
    for p, poly in enumerate(parts):
        for ring, ext in [(poly.exterior, True)] + [(r, False) for r in poly.interiors]:
            xy = np.asarray(ring.coords, np.float64)[:-1, :2]
            out.append((xy, p, ext))
    return out


def export_metric_cache(token: str, path: Path) -> dict[str, np.ndarray]:
    """A v1.1 metric cache as cfjax's metric-cache arrays (global frame, float64)."""
    from navsim.evaluate.pdm_score import get_trajectory_as_array
    from navsim.planning.simulation.planner.pdm_planner.utils.pdm_array_representation import (
        ego_state_to_state_array,
        ego_states_to_state_array,
    )
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

    if not path.exists():
        raise ExportError(token, "metric_cache", str(path), "no metric cache (run navsim's "
                          "run_metric_caching.py for this split)")  # fmt: skip
    try:
        with lzma.open(path, "rb") as fh:
            mc = pickle.load(fh)
    except (EOFError, lzma.LZMAError, pickle.UnpicklingError) as e:
        raise ExportError(token, "metric_cache", str(path), f"unreadable ({e!r})") from e
    members = set(vars(mc))
    missing = [m for m in V11_MEMBERS if m not in members]
    if missing:
        why = (f"not a navsim v1.1 metric cache: missing {missing}, has {sorted(members)} "
               "(a v2 or training cache?)")  # fmt: skip
        raise ExportError(token, "metric_cache", str(path), why)
    t0 = mc.ego_state.time_point
    out = {
        "ego_state": ego_state_to_state_array(mc.ego_state).astype(np.float64),
        "trajectory_states": get_trajectory_as_array(
            mc.trajectory, TrajectorySampling(num_poses=40, interval_length=0.1), t0
        ),
        "trajectory_sampled_states": ego_states_to_state_array(
            mc.trajectory.get_sampled_trajectory()
        ),
        "cache_time_us": np.array(int(t0.time_us), np.int64),
    }
    dm = mc.drivable_area_map
    route = set(mc.route_lane_ids)
    verts, counts, obj, part, ext = [], [], [], [], []
    for i, geom in enumerate(dm._geometries):
        for xy, p, e in _rings(geom):
            verts.append(xy)
            counts.append(len(xy))
            obj.append(i)
            part.append(p)
            ext.append(e)
    out.update({
        "drivable_area_map_tokens": np.array(list(dm.tokens), dtype=str),
        "drivable_area_map_map_types": np.array([t.value for t in dm.map_types], np.int32),
        "drivable_area_map_geom_type": np.array([g.geom_type for g in dm._geometries], dtype=str),
        "drivable_area_map_on_route": np.array([t in route for t in dm.tokens], bool),
        "drivable_area_map_ring_vertices": np.concatenate(verts) if verts else np.zeros((0, 2)),
        "drivable_area_map_ring_num_vertices": np.array(counts, np.int32),
        "drivable_area_map_ring_object": np.array(obj, np.int32),
        "drivable_area_map_ring_part": np.array(part, np.int32),
        "drivable_area_map_ring_is_exterior": np.array(ext, bool),
        "route_lane_ids": np.array(list(mc.route_lane_ids), dtype=str),
        "centerline_states_se2": np.asarray(mc.centerline._states_se2_array, np.float64),
        "centerline_length": np.array(float(mc.centerline.length)),
    })  # fmt: skip
    obs = mc.observation
    tracks = list(obs.unique_objects)
    n_t = len(obs._occupancy_maps)
    box = np.zeros((len(tracks), n_t, 5))
    corners = np.zeros((len(tracks), n_t, 4, 2))
    present = np.zeros((len(tracks), n_t), bool)
    for t, occ in enumerate(obs._occupancy_maps):
        for a, tok in enumerate(tracks):
            if tok not in occ.token_to_idx:
                continue
            c = np.asarray(occ[tok].exterior.coords, np.float64)[:4, :2]  # FL, RL, RR, FR
            fl, rl, fr = c[0], c[1], c[3]
            d = fl - rl
            box[a, t] = [*c.mean(0), np.arctan2(d[1], d[0]), np.hypot(*d), np.hypot(*(fl - fr))]
            corners[a, t] = c
            present[a, t] = True
    from nuplan.common.actor_state.agent import Agent

    objs = [obs.unique_objects[t] for t in tracks]
    vel = [[o.velocity.x, o.velocity.y] if isinstance(o, Agent) else [0.0, 0.0] for o in objs]
    out.update({
        "observation_tokens": np.array(tracks, dtype=str),
        "observation_box": box,
        "observation_corners": corners,
        "observation_present": present,
        "unique_objects_type": np.array([o.tracked_object_type.value for o in objs], np.int32),
        "unique_objects_is_agent": np.array([isinstance(o, Agent) for o in objs], bool),
        "unique_objects_velocity": np.array(vel, np.float64).reshape(-1, 2),
    })  # fmt: skip
    return out


# --------------------------------------------------------------------------- map stage

# nuPlan's map objects a scene's lanes come from, in this order (SemanticMapLayer names).
MAP_OBJECT_LAYERS = ("LANE", "LANE_CONNECTOR")
_MAPS: dict[tuple, object] = {}  # (root, version, location) -> map API, or the error it raised


def map_location(token: str, frame3: dict, log_file: str) -> str:
    """Frame 3's `map_location` as navsim's NavSimScenario names it: "las_vegas" is
    "us-nv-las-vegas-strip"; anything else must be one of nuPlan's MAP_LOCATIONS."""
    from nuplan.database.maps_db.gpkg_mapsdb import MAP_LOCATIONS

    name = frame3.get("map_location")
    if not isinstance(name, str):
        raise ExportError(token, "map", log_file, f"frame 3 has map_location {name!r}",
                          "map_location")  # fmt: skip
    name = "us-nv-las-vegas-strip" if name == "las_vegas" else name
    if name not in MAP_LOCATIONS:
        raise ExportError(token, "map", log_file, f"unknown map {name!r} (nuPlan has "
                          f"{sorted(MAP_LOCATIONS)})", "map_location")  # fmt: skip
    return name


def map_file(token: str, root: Path, version: str, location: str) -> Path:
    """DIR/<location>/<version of that map>/map.gpkg, the file nuPlan's GPKGMapsDB reads
    (its versions come from DIR/<version>.json); raises ExportError if either is missing."""
    meta_path = root / f"{version}.json"
    if not meta_path.is_file():
        raise ExportError(token, "map", str(meta_path), f"no map versions file: --maps must be "
                          f"NUPLAN_MAPS_ROOT, holding {version}.json (--map-version)",
                          "map_version")  # fmt: skip
    try:
        meta = json.loads(meta_path.read_text())
        sub = str(meta[location]["version"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ExportError(token, "map", str(meta_path), f"lists no version of map {location!r} "
                          f"({e!r})", "map_location") from e  # fmt: skip
    path = root / location / sub / "map.gpkg"
    if not path.is_file():
        raise ExportError(token, "map", str(path), f"missing map file of {location!r}",
                          "map_location")  # fmt: skip
    return path


def open_map(token: str, root: Path, version: str, location: str, path: Path):
    """The map API navsim's NavSimScenario uses. A failure is kept, so a broken maps folder
    fails each scene at once instead of re-reading the four maps for every scene."""
    from navsim.planning.scenario_builder import navsim_scenario

    key = (str(root), version, location)
    if key not in _MAPS:
        try:
            _MAPS[key] = navsim_scenario.get_maps_api(str(root), version, location)
        except Exception as e:  # noqa: BLE001 - any nuPlan / GDAL error: the map is unusable
            _MAPS[key] = e
    if isinstance(_MAPS[key], Exception):
        e = _MAPS[key]
        raise ExportError(token, "map", str(path), f"nuPlan cannot open map {location!r} "
                          f"({type(e).__name__}: {e})", "map_location") from e  # fmt: skip
    return _MAPS[key]


def export_map(token: str, frames: list[dict], args, log_file: str) -> dict[str, np.ndarray]:
    """The "map" group of one scene (staging_inputs.map_arrays), read from the nuPlan map."""
    from navsim.common.dataclasses import Scene
    from nuplan.common.actor_state.state_representation import Point2D
    from nuplan.common.maps.maps_datatypes import SemanticMapLayer

    location = map_location(token, frames[3], log_file)
    path = map_file(token, args.maps, args.map_version, location)
    map_api = open_map(token, args.maps, args.map_version, location, path)
    pose = np.asarray(Scene._build_ego_status(frames[3]).ego_pose, np.float64)  # rear axle
    layers = [SemanticMapLayer[name] for name in MAP_OBJECT_LAYERS]
    try:
        found = map_api.get_proximal_map_objects(Point2D(pose[0], pose[1]), args.map_radius,
                                                 layers)  # fmt: skip
    except Exception as e:  # noqa: BLE001 - a broken layer of the gpkg file
        why = f"get_proximal_map_objects failed ({type(e).__name__}: {e})"
        raise ExportError(token, "map", str(path), why, "get_proximal_map_objects") from e
    lanes = []
    for layer in layers:
        for obj in found.get(layer, []):
            oid = str(getattr(obj, "id", "?"))
            field = f"{layer.name}[{oid}].baseline_path.discrete_path"
            try:
                # the StateSE2 values as they are (Python floats: exact in float64)
                xyh = [(s.x, s.y, s.heading) for s in obj.baseline_path.discrete_path]
                field = f"{layer.name}[{oid}].speed_limit_mps"
                limit = obj.speed_limit_mps
            except Exception as e:  # noqa: BLE001 - a broken map object
                why = f"unreadable ({type(e).__name__}: {e})"
                raise ExportError(token, "map", str(path), why, field) from e
            lanes.append((oid, int(layer.value), xyh, limit))
    return SI.map_arrays(token, lanes, pose[:2], args.map_radius, str(path))


# --------------------------------------------------------------------------- vlm stage


def vlm_path(root: Path, log_name: str, token: str) -> Path:
    return root / log_name / token / "internvl_feature.gz"


def require_torch() -> None:
    """torch is needed only to unpickle the release's VLM files (torch tensors)."""
    try:
        import torch  # noqa: F401
    except ImportError as e:
        raise SystemExit(
            f"--vlm-cache needs the package 'torch' (the release's internvl_feature.gz files "
            f"are pickles of torch tensors), and it is not importable here ({e}): install the "
            f"CPU wheel (pip install torch==2.13.0+cpu, or BRIDGE_VLM=1 bash "
            f"navsim_bridge/setup_env.sh)"
        ) from e


def read_vlm(token: str, path: Path) -> dict[str, np.ndarray]:
    """The release's feature dict of one scene as numpy arrays (bf16 / f16 widened to f32)."""
    import torch

    if not path.exists():
        raise ExportError(token, "vlm", str(path), "no internvl_feature.gz for this token",
                          "internvl_feature.gz")  # fmt: skip
    try:
        # gzip (level 1) pickle of {name: torch.Tensor}, as the release's caching writes it
        with gzip.open(path, "rb") as fh:
            d = pickle.load(fh)
    except Exception as e:  # noqa: BLE001 - truncated gzip, bad pickle, CUDA tensors, ...
        raise ExportError(token, "vlm", str(path), f"unreadable ({e!r})") from e
    if not isinstance(d, dict):
        raise ExportError(token, "vlm", str(path), f"holds a {type(d).__name__}, not a dict")
    out = {}
    for key, shape in VLM_KEYS.items():
        if key not in d:
            raise ExportError(token, "vlm", str(path), f"no key {key!r} (has {sorted(d)})", key)
        v = d[key]
        if isinstance(v, torch.Tensor):
            v = v.detach().cpu()
            if v.dtype in (torch.bfloat16, torch.float16):
                v = v.float()  # exact; the bf16 bits then equal the stored ones
            v = v.numpy()
        v = np.asarray(v)
        if shape is not None and v.shape != shape:
            raise ExportError(token, "vlm", str(path), f"shape {v.shape}, expected {shape}", key)
        out[key] = v
    return out


# --------------------------------------------------------------------------- shards


def requested_groups(args) -> list[str]:
    """The data groups a run writes: "log" always, then those its options ask for."""
    return (["log"] + ["metric_cache"] * (args.metric_cache is not None)
            + ["vlm"] * (args.vlm_cache is not None)
            + ["cam"] * (args.sensor_blobs is not None)
            + ["map"] * (args.maps is not None))  # fmt: skip


def map_params(args) -> list[str]:
    """What the "map" group's content depends on beyond the map files: [version, radius]."""
    return [args.map_version, repr(float(args.map_radius))] if args.maps is not None else []


def shard_ok(path: Path, tokens: list[str], groups: list[str], params: list[str] = ()) -> bool:
    """A staging shard that exists, loads, has this exporter version, lists exactly the
    expected tokens (+ failed) and holds every group in `groups` (it may hold more), the
    "map" group with the requested `map_params`."""
    try:
        with np.load(path, allow_pickle=False) as z:
            got = [str(t) for t in z["tokens"]] + [str(t) for t in z["failed_tokens"]]
            version = int(z["exporter_version"])
            have = {str(g) for g in z["groups"]}
            have_params = [str(v) for v in z["map_params"]] if "map_params" in z.files else []
    except (OSError, ValueError, KeyError, zipfile.BadZipFile):
        return False
    if "map" in groups and have_params != list(params):
        return False  # another map version or query radius
    return version == EXPORTER_VERSION and sorted(got) == sorted(tokens) and set(groups) <= have


class ShardWriter:
    """An npz file (the layout `np.savez` writes: uncompressed zip of .npy members), written
    one array at a time so that only the current scene is in memory; atomic (tmp + rename)."""

    def __init__(self, path: Path):
        self.path = path
        self.tmp = path.with_name(path.name + f".tmp{os.getpid()}.npz")
        self.zip = zipfile.ZipFile(self.tmp, "w", zipfile.ZIP_STORED, allowZip64=True)

    def add(self, name: str, value: np.ndarray) -> None:
        # a fixed member time: the same inputs give the same file bytes
        info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
        with self.zip.open(info, "w", force_zip64=True) as fh:
            np.lib.format.write_array(fh, np.asanyarray(value), allow_pickle=False)

    def commit(self) -> None:
        self.zip.close()
        os.replace(self.tmp, self.path)

    def abort(self) -> None:
        self.zip.close()
        self.tmp.unlink(missing_ok=True)


def export_scene(token: str, frames: list[dict], args, stage: list[str]) -> dict:
    """All arrays of one scene; `stage[0]` tracks the stage being run (for failures)."""
    log_file = str(args.logs / f"{frames[3].get('log_name', '?')}.pkl")
    stage[0] = "log"
    rec = export_log(token, frames, log_file)
    if args.metric_cache is not None:
        stage[0] = "metric_cache"
        path = metric_cache_path(args.metric_cache, str(rec["log_name"]), token)
        mc = export_metric_cache(token, path)
        if int(mc["cache_time_us"]) != int(rec["timestamp_us"]):
            why = (f"cache time {int(mc['cache_time_us'])} us != log frame-3 time "
                   f"{int(rec['timestamp_us'])} us")  # fmt: skip
            raise ExportError(token, stage[0], str(path), why, "ego_state.time_point")
        rec.update(mc)
    if args.maps is not None:
        stage[0] = "map"
        rec.update(export_map(token, frames, args, log_file))
    if args.vlm_cache is not None:
        stage[0] = "vlm"
        path = vlm_path(args.vlm_cache, str(rec["log_name"]), token)
        rec.update(SI.staging_inputs(token, vlm=read_vlm(token, path), vlm_file=str(path),
                                     vlm_dim=args.vlm_dim))  # fmt: skip
    if args.sensor_blobs is not None:
        stage[0] = "camera"
        rec.update(SI.staging_inputs(token, frames[3].get("cams"), args.sensor_blobs,
                                     log_file=log_file))  # fmt: skip
    stage[0] = "write"
    bad = [n for n, v in rec.items() if np.asarray(v).dtype.hasobject]
    if bad:  # the reader loads with allow_pickle=False
        raise ExportError(token, "write", log_file, f"object arrays {bad}")
    return rec


def shard_entry(path, tokens, failed, resumed, groups, shapes) -> dict:
    """The manifest's record of one shard; shapes: the (L, D) of its VLM states."""
    return {"shard": path.name, "tokens": len(tokens), "failed": failed, "resumed": resumed,
            "groups": list(groups),
            "vlm_hidden_shapes": sorted({tuple(int(n) for n in s) for s in shapes})}  # fmt: skip


def export_shard(k: int, tokens: list[str], scenes: dict, args, failures) -> dict:
    path = args.out / f"shard_{k:05d}.npz"
    groups = requested_groups(args)
    if shard_ok(path, tokens, groups, map_params(args)):
        with np.load(path, allow_pickle=False) as z:
            failed = [str(t) for t in z["failed_tokens"]]
            have = [str(g) for g in z["groups"]]
            shapes = z["vlm_hidden_shapes"] if "vlm" in have else np.zeros((0, 2), np.int64)
        return shard_entry(path, tokens, failed, True, have, shapes)
    writer = ShardWriter(path)
    ok, failed, shapes = [], [], []
    try:
        for token in tokens:
            stage = ["log"]
            try:
                rec = export_scene(token, scenes[token], args, stage)
            except Exception as e:  # noqa: BLE001 - every failure is logged with its stage
                failed.append(token)
                failures.write(json.dumps({
                    "token": token, "stage": getattr(e, "stage", stage[0]), "shard": path.name,
                    "file": getattr(e, "file", None), "field": getattr(e, "field", None),
                    "error": str(e), "traceback": traceback.format_exc()}) + "\n")  # fmt: skip
                failures.flush()
                continue
            i = len(ok)
            ok.append(token)
            if "vlm_hidden_bf16" in rec:
                shapes.append(rec["vlm_hidden_bf16"].shape)
            for name, v in rec.items():
                writer.add(f"{i:05d}/{name}", v)
            del rec  # the shard holds one scene at a time
        writer.add("tokens", np.array(ok, dtype=str))
        writer.add("failed_tokens", np.array(failed, dtype=str))
        writer.add("exporter_version", np.array(EXPORTER_VERSION))
        writer.add("groups", np.array(groups, dtype=str))
        if args.vlm_cache is not None:  # (n, 2) L, D per exported scene: the manifest's record
            writer.add("vlm_hidden_shapes", np.array(shapes, np.int64).reshape(-1, 2))
        if args.maps is not None:
            writer.add("map_params", np.array(map_params(args), dtype=str))
    except BaseException:
        writer.abort()
        raise
    writer.commit()
    return shard_entry(path, tokens, failed, False, groups, shapes)


def source_commits() -> dict:
    """The navsim / nuplan-devkit commits (setup_env.sh's record, else the source trees')."""
    rec = Path(sys.prefix) / "bridge_sources.json"
    if rec.exists():
        return json.loads(rec.read_text())
    return {}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--logs", type=Path, required=True, help="navsim_logs/<data_split> folder")
    p.add_argument("--metric-cache", type=Path, help="navsim v1.1 metric_cache folder")
    p.add_argument("--tokens", type=Path, help="file with the split's tokens, one a line")
    p.add_argument("--split", required=True, help="split name recorded in the manifest")
    p.add_argument("--out", type=Path, required=True, help="staging folder")
    p.add_argument("--shard-size", type=int, default=256)
    p.add_argument("--vlm-cache", type=Path,
                   help="the release's VLM cache: DIR/<log_name>/<token>/internvl_feature.gz "
                   "(group 'vlm'; needs torch)")  # fmt: skip
    p.add_argument("--vlm-dim", type=int, default=1536,
                   help="the VLM hidden width D every file must have (default 1536)")  # fmt: skip
    p.add_argument("--sensor-blobs", type=Path,
                   help="sensor_blobs/<data_split> folder: frame 3's four cameras as JPEG files "
                   "(group 'cam')")  # fmt: skip
    g = p.add_argument_group("map", "lane baselines and speed limits from the nuPlan map "
                             "(group 'map')")  # fmt: skip
    g.add_argument("--maps", type=Path, help="NUPLAN_MAPS_ROOT: holds <map-version>.json and "
                   "<location>/<version>/map.gpkg")  # fmt: skip
    g.add_argument("--map-version", default=SI.DEFAULT_MAP_VERSION,
                   help=f"map version (default {SI.DEFAULT_MAP_VERSION}, navsim's)")  # fmt: skip
    g.add_argument("--map-radius", type=float, default=SI.DEFAULT_MAP_RADIUS,
                   help="half side [m] of the global square around the frame-3 ego whose lanes "
                   f"are exported (default {SI.DEFAULT_MAP_RADIUS:g}: covers the pack's +-150 m "
                   "reach box at any heading)")  # fmt: skip
    args = p.parse_args(argv)
    if args.vlm_cache is not None:
        require_torch()
        if not args.vlm_cache.is_dir():
            p.error(f"--vlm-cache {args.vlm_cache}: not a folder")
    if args.sensor_blobs is not None and not args.sensor_blobs.is_dir():
        p.error(f"--sensor-blobs {args.sensor_blobs}: not a folder")
    if args.maps is not None and not args.maps.is_dir():
        p.error(f"--maps {args.maps}: not a folder (NUPLAN_MAPS_ROOT)")
    if not (np.isfinite(args.map_radius) and args.map_radius > 0):
        p.error(f"--map-radius {args.map_radius}: wanted a positive number of metres")
    args.out.mkdir(parents=True, exist_ok=True)
    want = None
    if args.tokens:
        want = [t.strip() for t in args.tokens.read_text().split() if t.strip()]
    start = time.time()
    scenes = find_scenes(args.logs, want)
    tokens = sorted(scenes)
    not_found = sorted(set(want or ()) - set(tokens))
    with open(args.out / "failures.jsonl", "a") as failures:
        for t in not_found:
            failures.write(json.dumps({"token": t, "stage": "find", "error": "not among the "
                                       "logs' scenes (filter_scenes)"}) + "\n")  # fmt: skip
        shards = [export_shard(k, tokens[lo : lo + args.shard_size], scenes, args, failures)
                  for k, lo in enumerate(range(0, len(tokens), args.shard_size))]  # fmt: skip
    failed = sorted({t for s in shards for t in s["failed"]} | set(not_found))
    vlm_shapes = sorted({tuple(s) for sh in shards for s in sh["vlm_hidden_shapes"]})
    maps = None
    if args.maps is not None:
        maps = {"root": str(args.maps), "version": args.map_version,
                "query_radius_m": float(args.map_radius), "layers": list(MAP_OBJECT_LAYERS),
                "query": "get_proximal_map_objects at the frame-3 ego rear axle"}  # fmt: skip
    manifest = {
        "exporter_version": EXPORTER_VERSION,
        "split": args.split,
        "sources": source_commits(),
        "numpy": np.__version__,
        "num_tokens": len(tokens) + len(not_found),
        "token_list_sha256": hashlib.sha256("\n".join(tokens).encode()).hexdigest(),
        "shard_size": args.shard_size,
        "shards": shards,
        "failed_tokens": failed,
        "metric_cache": args.metric_cache is not None,
        "groups": [g for g in OPTIONAL_GROUPS if g in requested_groups(args)],
        "vlm_hidden_shape": list(vlm_shapes[0]) if len(vlm_shapes) == 1 else None,
        "vlm_hidden_shapes": [list(s) for s in vlm_shapes],
        "vlm_dim": args.vlm_dim if args.vlm_cache is not None else None,
        "camera_order": list(SI.CAMERAS) if args.sensor_blobs is not None else None,
        "maps": maps,
        "written_at_unix": time.time(),
    }
    tmp = args.out / "manifest.json.tmp"
    tmp.write_text(json.dumps(manifest, indent=1))
    os.replace(tmp, args.out / "manifest.json")
    n = len(tokens) + len(not_found)
    print(f"export {args.split}: N = {n} tokens, {n - len(failed)} exported, {len(failed)} "
          f"failed ({time.time() - start:.1f} s) -> {args.out}")  # fmt: skip
    for t in failed[:50]:
        print(f"  failed: {t} (see failures.jsonl)")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
