"""Staging shards (navsim_bridge/export.py's output) built from the NAVSIM bridge fixture,
without navsim: the log-side arrays from the OpenScene log pickles (plain pickle, numpy), the
metric-cache side from `metric_cache/<token>.npz` (already in cfjax's metric-cache layout).

The log side reproduces what `export_log` computes with navsim's `Scene` (v1.1):
`get_future_trajectory` / `get_history_trajectory` are nuPlan's
`convert_absolute_to_relative_se2_array` of the frames' (x, y, yaw) ego poses, yaw from the
ego2global quaternion; velocities / accelerations pass through float32 as navsim's
`EgoStatus` stores them. `tests/test_navsim_pack.py` checks it against a staging set the real
exporter wrote, when one is around.
"""

from __future__ import annotations

import hashlib
import json
import pickle
from pathlib import Path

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
                  edit=None) -> list[str]:  # fmt: skip
    """Write export.py-style staging shards of the fixture into `out`; returns the tokens.

    edit(token, arrays) -> arrays: a hook to corrupt a scene for the bad-input tests."""
    out.mkdir(parents=True, exist_ok=True)
    scenes = fixture_scenes(root, tokens)
    order = sorted(scenes)
    shards = []
    for k, lo in enumerate(range(0, len(order), shard_size)):
        part = order[lo : lo + shard_size]
        arrays = {}
        for i, t in enumerate(part):
            rec = scene_arrays(root, t, scenes[t])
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
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return order
