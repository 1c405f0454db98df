"""`predictions.npz`: token-keyed planner outputs, the hand-off to navsim's submission writer.

An uncompressed npz (`np.savez`, loads with allow_pickle=False under numpy 1.23 and 2.x):

    token   (N,) <U16      scene token (frame-3 lidar_pc token, 16 hex digits), unique
    poses   (N, 8, 3) f32  (x, y, heading) at 0.5 .. 4.0 s in the rear-axle frame at t = 0
                           (x forward, y left; m, rad), finite
    <name>  (N,) any       optional per-token columns (e.g. candidate_name, scene_name)
    meta    () <U          optional JSON object (commit, config, sampler steps, noise seed)

The navsim side turns each row into `Trajectory(poses, TrajectorySampling(num_poses=8,
interval_length=0.5))`; navsim's scorer needs every token of the split, so `expected_tokens`
makes a missing or an extra token an error that lists them.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterable

import numpy as np

NUM_POSES = 8
_TOKEN = re.compile(r"^[0-9a-f]{16}$")


class PredictionsError(ValueError):
    """A predictions file or its arrays break the format; the message names file and token."""


def check_predictions(
    token, poses, columns: dict | None = None, expected_tokens: Iterable[str] | None = None,
    where: str = "<memory>",
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Checked (token <U16 (N,), poses float32 (N, 8, 3)); raises PredictionsError."""
    token = np.asarray(token)
    if token.ndim != 1 or token.dtype.kind != "U":
        raise PredictionsError(f"{where}: token must be a (N,) str array, got {token.dtype} "
                               f"{token.shape}")  # fmt: skip
    bad = [str(t) for t in token if not _TOKEN.match(str(t))]
    if bad:
        raise PredictionsError(f"{where}: {len(bad)} tokens are not 16 lowercase hex digits: "
                               f"{bad[:10]}")  # fmt: skip
    uniq, counts = np.unique(token, return_counts=True)
    if np.any(counts > 1):
        dup = [str(t) for t in uniq[counts > 1]]
        raise PredictionsError(f"{where}: {len(dup)} duplicate tokens: {dup[:10]}")
    poses = np.asarray(poses)
    if poses.shape != (len(token), NUM_POSES, 3) or poses.dtype.kind != "f":
        raise PredictionsError(f"{where}: poses must be float ({len(token)}, {NUM_POSES}, 3) "
                               f"(x, y, heading at 0.5 .. 4 s), got {poses.dtype} "
                               f"{poses.shape}")  # fmt: skip
    poses = poses.astype(np.float32)
    finite = np.isfinite(poses).all(axis=(1, 2))
    if not finite.all():
        bad = [str(t) for t in token[~finite]]
        raise PredictionsError(f"{where}: non-finite poses for {len(bad)} tokens: {bad[:10]}")
    for name, col in (columns or {}).items():
        if np.shape(col)[:1] != (len(token),):
            raise PredictionsError(f"{where}: column {name!r} has shape {np.shape(col)}, "
                                   f"wanted ({len(token)}, ...)")  # fmt: skip
    if expected_tokens is not None:
        want = {str(t) for t in expected_tokens}
        have = {str(t) for t in token}
        missing, extra = sorted(want - have), sorted(have - want)
        if missing or extra:
            raise PredictionsError(
                f"{where}: token set differs from the split's: {len(missing)} missing "
                f"{missing[:10]}, {len(extra)} extra {extra[:10]}; navsim scores every token "
                "of the split, so predict them all (or fill them on the navsim side with a "
                "listed constant-velocity fallback)"
            )
    return token, poses


def write_predictions(
    path: str | os.PathLike, token, poses, meta: dict | None = None,
    expected_tokens: Iterable[str] | None = None, **columns,
) -> None:  # fmt: skip
    """Check and write `path` atomically (tmp + rename). meta: a JSON-serialisable dict."""
    path = str(path)
    token, poses = check_predictions(token, poses, columns, expected_tokens, path)
    arrays = {"token": token, "poses": poses}
    for name, col in columns.items():
        if name in ("token", "poses", "meta"):
            raise PredictionsError(f"{path}: column name {name!r} is reserved")
        arrays[name] = np.asarray(col)
    if meta is not None:
        arrays["meta"] = np.asarray(json.dumps(meta, sort_keys=True))
    tmp = f"{path}.tmp{os.getpid()}.npz"
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def read_predictions(path: str | os.PathLike, expected_tokens: Iterable[str] | None = None) -> dict:
    """{"token", "poses", "meta" (dict, {} if absent), and every other column}, checked."""
    path = str(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise PredictionsError(f"{path}: not a readable npz ({e})") from e
    for name in ("token", "poses"):
        if name not in arrays:
            raise PredictionsError(f"{path}: no {name!r} array (has {sorted(arrays)})")
    meta = arrays.pop("meta", None)
    columns = {k: v for k, v in arrays.items() if k not in ("token", "poses")}
    token, poses = check_predictions(arrays["token"], arrays["poses"], columns,
                                     expected_tokens, path)  # fmt: skip
    try:
        meta = {} if meta is None else json.loads(str(meta))
    except json.JSONDecodeError as e:
        raise PredictionsError(f"{path}: meta is not JSON ({e})") from e
    return {"token": token, "poses": poses, "meta": meta, **columns}


__all__ = ["PredictionsError", "check_predictions", "read_predictions", "write_predictions"]
