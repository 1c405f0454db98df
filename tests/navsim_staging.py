"""Staging shards (navsim_bridge/export.py's output) built from the NAVSIM bridge fixture,
without navsim: the log-side arrays from the OpenScene log pickles (plain pickle, numpy), the
metric-cache side from `metric_cache/<token>.npz` (already in cfjax's metric-cache layout).

The log side reproduces what `export_log` computes with navsim's `Scene` (v1.1):
`get_future_trajectory` / `get_history_trajectory` are nuPlan's
`convert_absolute_to_relative_se2_array` of the frames' (x, y, yaw) ego poses, yaw from the
ego2global quaternion; velocities / accelerations pass through float32 as navsim's
`EgoStatus` stores them. `tests/test_navsim_pack.py` checks it against a staging set the real
exporter wrote, when one is around.

`groups` adds the shard groups of `navsim_bridge/staging_inputs.py` with stand-in values:
`vlm` random bf16 states (L, D) whose first `vlm_pad_rows` rows repeat row 0 (as a left pad
does), with the cache's command / status check values taken from the log; `cam` four small
real JPEG files (Pillow, seeded per token and view) with plausible intrinsics; `map` lanes
built by the exporter's own numpy builder (`navsim_bridge/staging_inputs.py::map_arrays`):
by default one per LANE / LANE_CONNECTOR object of the scene's drivable map, its baseline a
known polyline (the object's first ring, open; not a centreline), speed limits cycling
13.9 / None / 11.1 m/s, queried at the cache's ego (x, y) with the exporter's default radius.
"""

from __future__ import annotations

import hashlib
import io
import json
import pickle
import sys
from pathlib import Path

import ml_dtypes
import numpy as np

# Arrays of the fixture's metric-cache npz that are fixture labels or the log's business.
_NOT_CACHE = {"token", "log_name", "timestamp_us", "expert_poses", "scene_name", "scene_kind",
              "edge_cases"}  # fmt: skip


def _yaw(q) -> float:
    """pyquaternion `Quaternion(w, x, y, z).yaw_pitch_roll[0]`."""
    w, x, y, z = (float(v) for v in q)
    n = np.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def _relative(origin: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """nuPlan `convert_absolute_to_relative_se2_array` (float64)."""
    theta = -origin[2]
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    rel = poses - origin[None]
    rel[..., :2] = rel[..., :2] @ rot.T
    rel[:, 2] = np.arctan2(np.sin(rel[:, 2]), np.cos(rel[:, 2]))
    return rel


def log_arrays(frames: list[dict]) -> dict[str, np.ndarray]:
    """export.py's log-side arrays of one 14-frame scene (frame 3 is now)."""
    pose = np.array([[*np.asarray(f["ego2global_translation"], np.float64)[:2],
                      _yaw(f["ego2global_rotation"])] for f in frames])  # fmt: skip
    hist = frames[:4]
    names = sorted({t for fr in hist for t in fr["anns"]["track_tokens"]})
    col = {t: i for i, t in enumerate(names)}
    box = np.zeros((4, len(names), 7))
    present = np.zeros((4, len(names)), bool)
    kind = [""] * len(names)
    for k, fr in enumerate(hist):
        for j, t in enumerate(fr["anns"]["track_tokens"]):
            box[k, col[t]] = fr["anns"]["gt_boxes"][j]
            present[k, col[t]] = True
            kind[col[t]] = str(fr["anns"]["gt_names"][j])
    lights = frames[3].get("traffic_lights") or []
    dyn = [np.asarray(f["ego_dynamic_state"]) for f in hist]
    return {
        "token": np.array(frames[3]["token"]),
        "log_name": np.array(frames[3]["log_name"]),
        "timestamp_us": np.array(int(frames[3]["timestamp"]), np.int64),
        "expert_poses": _relative(pose[3], pose[4:12]),
        "future_poses": _relative(pose[3], pose[4:14]),
        "history_poses": _relative(pose[3], pose[0:4]),
        "ego_velocity": np.stack([np.array(d[:2], np.float32).astype(np.float64) for d in dyn]),
        "ego_acceleration": np.stack(
            [np.array(d[2:], np.float32).astype(np.float64) for d in dyn]
        ),  # fmt: skip
        "driving_command": np.stack([np.asarray(f["driving_command"], np.int64) for f in hist]),
        "traffic_lights": np.array([[int(a), int(b)] for a, b in lights], np.int64).reshape(-1, 2),
        "history_box": box,
        "history_present": present,
        "history_names": np.array(kind, dtype=str),
        "history_tokens": np.array(names, dtype=str),
    }


def scene_arrays(root: Path, token: str, frames: list[dict]) -> dict[str, np.ndarray]:
    """Log side + metric cache of one fixture scene, as export.py's staging record."""
    rec = log_arrays(frames)
    with np.load(root / "metric_cache" / f"{token}.npz", allow_pickle=False) as z:
        for k in z.files:
            if k not in _NOT_CACHE:
                rec[k] = z[k]
        rec["cache_time_us"] = np.array(int(z["timestamp_us"]), np.int64)
    return rec


VLM_SHAPE = (40, 24)  # (L, D) of the stand-in VLM states
JPEG_SIZE = (96, 54)  # (W, H) of the stand-in camera files (16:9, as the 1920 x 1080 originals)


def _seed(token: str, salt: str) -> int:
    return int.from_bytes(hashlib.sha256(f"{salt}/{token}".encode()).digest()[:8], "little")


def vlm_arrays(token: str, rec: dict, shape=VLM_SHAPE) -> dict[str, np.ndarray]:
    """Stand-in `vlm` group arrays of one scene (staging_inputs.py's names and dtypes)."""
    rng = np.random.default_rng(_seed(token, "vlm"))
    hidden = rng.normal(size=shape).astype(ml_dtypes.bfloat16)
    pad = int(rng.integers(0, shape[0] // 4))
    hidden[:pad] = hidden[0]
    cmd = rec["driving_command"][3].astype(np.float32)
    status = np.concatenate([cmd, rec["ego_velocity"][3], rec["ego_acceleration"][3]])
    return {"vlm_hidden_bf16": hidden.view(np.uint16),
            "vlm_pad_rows": np.array(pad, np.int32), "vlm_command_one_hot": cmd,
            "vlm_status_feature": status.astype(np.float32)}  # fmt: skip


def jpeg_bytes(token: str, view: int, size=JPEG_SIZE) -> bytes:
    """A small real JPEG file: smooth colour gradients plus noise, seeded per token and view."""
    from PIL import Image

    rng = np.random.default_rng(_seed(token, f"cam{view}"))
    w, h = size
    y, x = np.mgrid[0:h, 0:w]
    base = rng.uniform(0, 255, 3)[None, None] + 80 * np.sin(
        x[..., None] / rng.uniform(4, 20, 3) + y[..., None] / rng.uniform(4, 20, 3)
    )
    img = np.clip(base + rng.normal(0, 20, (h, w, 3)), 0, 255).astype(np.uint8)
    out = io.BytesIO()
    Image.fromarray(img, "RGB").save(out, format="JPEG", quality=90)
    return out.getvalue()


def cam_arrays(token: str, size=JPEG_SIZE) -> dict[str, np.ndarray]:
    """Stand-in `cam` group arrays of one scene: 4 JPEGs [CAM_F0, CAM_B0, CAM_L0, CAM_R0]."""
    blobs = [jpeg_bytes(token, v, size) for v in range(4)]
    w, h = size
    k = np.array([[w / 2, 0, w / 2], [0, w / 2, h / 2], [0, 0, 1]], np.float32)
    s2l = np.repeat(np.eye(4, dtype=np.float32)[None], 4, 0)
    for v, yaw in enumerate((0.0, np.pi, np.pi / 2, -np.pi / 2)):
        s2l[v, :2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        s2l[v, :3, 3] = [1.5, 0.0, 1.6]
    return {"camera_jpeg": np.frombuffer(b"".join(blobs), np.uint8).copy(),
            "camera_jpeg_size": np.array([len(b) for b in blobs], np.int32),
            "camera_intrinsics": np.repeat(k[None], 4, 0), "camera_sensor2lidar": s2l}  # fmt: skip


def staging_inputs_module():
    """navsim_bridge/staging_inputs.py (numpy only): the exporter's own group builders."""
    bridge = str(Path(__file__).resolve().parents[1] / "navsim_bridge")
    if bridge not in sys.path:
        sys.path.insert(0, bridge)
    import staging_inputs

    return staging_inputs


MAP_SPEEDS = (13.9, None, 11.1)  # m/s, cycled over a scene's stand-in lanes


def map_lanes_of_cache(rec: dict) -> list[tuple]:
    """Stand-in lanes of one scene: (id, layer, baseline (n, 3) global, speed limit) per LANE /
    LANE_CONNECTOR object of its drivable map; the baseline is the object's first ring as an
    open polyline, heading along it."""
    si = staging_inputs_module()
    counts = rec["drivable_area_map_ring_num_vertices"]
    starts = np.concatenate([[0], np.cumsum(counts)])
    first = {}
    for r, o in enumerate(rec["drivable_area_map_ring_object"]):
        first.setdefault(int(o), r)
    lanes = []
    for o, (tok, layer) in enumerate(zip(rec["drivable_area_map_tokens"],
                                         rec["drivable_area_map_map_types"])):  # fmt: skip
        if int(layer) not in si.MAP_LAYERS.values():
            continue
        r = first[o]
        xy = rec["drivable_area_map_ring_vertices"][starts[r] : starts[r + 1]].astype(np.float64)
        d = np.diff(xy, axis=0)
        h = np.arctan2(d[:, 1], d[:, 0])
        base = np.concatenate([xy, np.concatenate([h, h[-1:]])[:, None]], 1)
        lanes.append((str(tok), int(layer), base, MAP_SPEEDS[len(lanes) % 3]))
    return lanes


def map_group(token: str, rec: dict, lanes: list[tuple] | None = None,
              radius: float | None = None) -> dict[str, np.ndarray]:  # fmt: skip
    """The `map` group arrays of one scene (staging_inputs.map_arrays): `lanes` (id, layer,
    baseline (n, 3) global, speed limit or None), by default `map_lanes_of_cache`; queried
    at the cache's ego (x, y) with `radius` (default the exporter's)."""
    si = staging_inputs_module()
    lanes = map_lanes_of_cache(rec) if lanes is None else lanes
    radius = si.DEFAULT_MAP_RADIUS if radius is None else radius
    return si.map_arrays(token, lanes, rec["ego_state"][:2], radius, "<stand-in map>")


def fixture_scenes(root: Path, tokens: list[str] | None = None) -> dict[str, list[dict]]:
    """token -> the 14 frames of its log (frame 3's token), every fixture log."""
    out = {}
    for path in sorted((root / "logs").glob("*.pkl")):
        with open(path, "rb") as fh:
            frames = pickle.load(fh)
        token = str(frames[3]["token"])
        if tokens is None or token in tokens:
            out[token] = frames
    return out


def write_staging(root: Path, out: Path, tokens: list[str] | None = None, shard_size: int = 16,
                  edit=None, groups: tuple[str, ...] = ()) -> list[str]:  # fmt: skip
    """Write export.py-style staging shards of the fixture into `out`; returns the tokens.

    edit(token, arrays) -> arrays: a hook to corrupt a scene for the bad-input tests (it sees
    the group arrays too). groups: groups to add ("vlm", "cam", "map"), listed in the
    manifest's "groups"."""
    out.mkdir(parents=True, exist_ok=True)
    scenes = fixture_scenes(root, tokens)
    order = sorted(scenes)
    shards = []
    for k, lo in enumerate(range(0, len(order), shard_size)):
        part = order[lo : lo + shard_size]
        arrays = {}
        for i, t in enumerate(part):
            rec = scene_arrays(root, t, scenes[t])
            if "vlm" in groups:
                rec.update(vlm_arrays(t, rec))
            if "cam" in groups:
                rec.update(cam_arrays(t))
            if "map" in groups:
                rec.update(map_group(t, rec))
            if edit is not None:
                rec = edit(t, rec)
            arrays.update({f"{i:05d}/{name}": v for name, v in rec.items()})
        path = out / f"shard_{k:05d}.npz"
        np.savez(str(path), tokens=np.array(part, dtype=str),
                 failed_tokens=np.array([], dtype=str), exporter_version=np.array(1),
                 **arrays)  # fmt: skip
        shards.append({"shard": path.name, "tokens": len(part), "failed": [], "resumed": False})
    manifest = {"exporter_version": 1, "split": "fixture", "sources": {}, "num_tokens": len(order),
                "token_list_sha256": hashlib.sha256("\n".join(order).encode()).hexdigest(),
                "shard_size": shard_size, "shards": shards, "failed_tokens": [],
                "metric_cache": True, "written_by": "tests/navsim_staging.py"}  # fmt: skip
    if groups:
        manifest["groups"] = list(groups)
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return order


def read_staging(folder) -> dict[str, dict]:
    """token -> {array name: array} of every scene in a staging folder's shards."""
    out = {}
    for f in sorted(Path(folder).glob("shard_*.npz")):
        with np.load(f) as z:
            for i, t in enumerate(str(x) for x in z["tokens"]):
                out[t] = {k.split("/", 1)[1]: z[k] for k in z.files if k.startswith(f"{i:05d}/")}
    return out
