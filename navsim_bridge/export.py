"""Export NAVSIM v1.1 scenes to version-neutral staging npz files (runs in the navsim env).

    python navsim_bridge/export.py --logs $OPENSCENE_DATA_ROOT/navsim_logs/test \
        --metric-cache $NAVSIM_EXP_ROOT/metric_cache --split navtest --out STAGING \
        [--vlm-cache VLM_CACHE] [--sensor-blobs $OPENSCENE_DATA_ROOT/sensor_blobs/test]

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
  `camera_sensor2lidar` float32 (4, 4, 4).
`staging_inputs.py` (numpy only) defines and builds the two optional groups' arrays.

Sizes per scene of the optional groups: "vlm" 2 L D bytes = 8.6 MB for the official
(2800, 1536); "cam" the 4 original JPEGs, ~1 MB for 1920 x 1080 (an estimate). A 256-scene
shard with both is ~2.5 GB on disk. A shard is streamed into its zip one scene at a time, so
the exporter holds one scene's arrays, not a shard's (a smaller --shard-size gives smaller
files, not less memory).

A shard is written to a temporary name and renamed, so a file that exists is complete; a rerun
skips shards whose file loads, has this exporter version, lists the expected tokens and holds
every group now requested (a shard written without `--vlm-cache` is redone when it is given).
A scene that fails at a stage (log, metric_cache, vlm, camera) is left out of its shard and
appended to `OUT/failures.jsonl` (token, stage, file, field, error, traceback); the run prints
N, the exported and the failed count, and `OUT/manifest.json` records the commits, the split,
the SHA-256 of the token list, the optional groups, the VLM (L, D), the shards and every
failed token.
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
EXPORTER_VERSION = 2
STAGES = ("log", "metric_cache", "vlm", "camera")
OPTIONAL_GROUPS = ("vlm", "cam")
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
            + ["cam"] * (args.sensor_blobs is not None))  # fmt: skip


def shard_ok(path: Path, tokens: list[str], groups: list[str]) -> bool:
    """A staging shard that exists, loads, has this exporter version, lists exactly the
    expected tokens (+ failed) and holds every group in `groups` (it may hold more)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            got = [str(t) for t in z["tokens"]] + [str(t) for t in z["failed_tokens"]]
            version = int(z["exporter_version"])
            have = {str(g) for g in z["groups"]}
    except (OSError, ValueError, KeyError, zipfile.BadZipFile):
        return False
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
    if shard_ok(path, tokens, groups):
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
    args = p.parse_args(argv)
    if args.vlm_cache is not None:
        require_torch()
        if not args.vlm_cache.is_dir():
            p.error(f"--vlm-cache {args.vlm_cache}: not a folder")
    if args.sensor_blobs is not None and not args.sensor_blobs.is_dir():
        p.error(f"--sensor-blobs {args.sensor_blobs}: not a folder")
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
