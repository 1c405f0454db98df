"""The staging arrays of the optional exporter groups: VLM hidden state, cameras, map lanes.

Pure numpy (no navsim, no torch): `export.py` calls `staging_inputs` / `map_arrays` for every
scene, and cfjax-side tests call the same functions to build fake staging files, so the format
is defined here once. Import it with numpy alone (any numpy >= 1.23).

Arrays per scene (stored in a staging shard as `{i:05d}/<name>`, like the other arrays):

group "vlm" (from the release's `internvl_feature.gz`, values converted to numpy):
- `vlm_hidden_bf16` uint16 (L, D): the bfloat16 bit pattern of `last_hidden_state`
  (float32 (L, D); official L = 2800, D = 1536), rounded to nearest even; NaN -> 0x7FC0.
  `bf16_bits_to_float32` widens it back exactly. 2 L D bytes: 8.6 MB for (2800, 1536).
- `vlm_pad_rows` int32 (): the tokenizer's left padding: the length of the leading run of
  rows of `last_hidden_state` that are bitwise identical to row 0 if that run is >= 2, else 0.
  The release treats all L rows as valid; this only lets a loader mask the pad rows.
- `vlm_command_one_hot` float32 (4,): `high_command_one_hot` (check value).
- `vlm_status_feature` float32 (8,): `status_feature` = command 4, velocity 2 [m/s],
  acceleration 2 [m/s^2] (check value).

group "cam" (frame 3, the current frame, of the 14-frame scene):
- `camera_jpeg` uint8 (NJ,): the ORIGINAL JPEG files of the cameras `CAMERAS` =
  [CAM_F0, CAM_B0, CAM_L0, CAM_R0] (the release's stacking order), concatenated in that order,
  byte for byte (no decode / re-encode); each starts with FF D8 and ends with FF D9.
- `camera_jpeg_size` int32 (4,): their sizes in bytes, same order (`split_jpegs` cuts them).
- `camera_intrinsics` float32 (4, 3, 3): `cam_intrinsic` [px], same order.
- `camera_sensor2lidar` float32 (4, 4, 4): [[sensor2lidar_rotation, sensor2lidar_translation
  [m]], [0, 0, 0, 1]], camera -> lidar frame, same order.
Files: `<sensor_blobs>/<cams[ch]["data_path"]>`. A real scene's 4 originals: ~1 MB (an
estimate for 1920 x 1080 JPEGs, not measured here).

group "map" (nuPlan map API, `--maps`; global frame, float64, as the map holds it): the LANE
and LANE_CONNECTOR objects of `get_proximal_map_objects(frame-3 ego (x, y), radius)`, i.e.
every object whose polygon meets the axis-aligned square [x +- radius] x [y +- radius], sorted
by (id, layer) so the file is deterministic. M objects, V baseline vertices in all:
- `map_lane_ids` str (M,): the map object ids (`MapObject.id`);
- `map_lane_layer` int32 (M,): nuPlan `SemanticMapLayer` value, LANE 0 or LANE_CONNECTOR 11
  (`MAP_LAYERS`); ids are unique per layer, not across layers;
- `map_lane_num_points` int32 (M,): vertices of each baseline (>= 2), same order;
- `map_lane_baseline` float64 (V, 3): `baseline_path.discrete_path` of each object (x, y [m],
  heading [rad], the `StateSE2` values unchanged), concatenated in the same order;
- `map_lane_speed_limit_mps` float64 (M,): `speed_limit_mps` [m/s], NaN where nuPlan returns
  None (its own test for a missing or NaN value); never negative or infinite;
- `map_query_xy` float64 (2,): the query point, the frame-3 ego rear axle (global);
- `map_query_radius` float64 (): the query half side [m] (export.py `--map-radius`).
Size: 24 V + ~30 M bytes a scene (not measured on a real map: no nuPlan map was at hand).

Every error is an `InputError` naming the file, token, stage ("vlm" / "camera" / "map") and
field.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

CAMERAS = ("CAM_F0", "CAM_B0", "CAM_L0", "CAM_R0")
JPEG_SOI = b"\xff\xd8"
JPEG_EOI = b"\xff\xd9"
BF16_NAN = np.uint16(0x7FC0)
VLM_ARRAYS = ("vlm_hidden_bf16", "vlm_pad_rows", "vlm_command_one_hot", "vlm_status_feature")
CAM_ARRAYS = ("camera_jpeg", "camera_jpeg_size", "camera_intrinsics", "camera_sensor2lidar")
MAP_ARRAYS = ("map_lane_ids", "map_lane_layer", "map_lane_num_points", "map_lane_baseline",
              "map_lane_speed_limit_mps", "map_query_xy", "map_query_radius")  # fmt: skip
MAP_LAYERS = {"LANE": 0, "LANE_CONNECTOR": 11}  # nuPlan SemanticMapLayer values
DEFAULT_MAP_VERSION = "nuplan-maps-v1.0"  # what navsim v1.1's Scene._build_map_api opens
# >= 150 m x sqrt(2): the pack's default reach box (|x|, |y| <= 150 m in the ego frame) lies
# inside the global query square at any ego heading.
DEFAULT_MAP_RADIUS = 213.0


class InputError(Exception):
    """A per-token input failure: the file, token, stage and field it concerns."""

    def __init__(self, token: str, stage: str, file: str, why: str, field: str = ""):
        self.token, self.stage, self.file, self.field = token, stage, file, field
        where = f", field {field}" if field else ""
        super().__init__(f"{file}: token {token}, stage {stage}{where}: {why}")


# --------------------------------------------------------------------------- bf16


def bf16_bits(x: np.ndarray) -> np.ndarray:
    """float32 array -> uint16 bfloat16 bit patterns, same shape, round to nearest even.

    Integer ops on the float32 bits (numpy has no bfloat16): add 0x7FFF plus the lowest kept
    bit, drop the low 16 bits. Ties go to the even pattern, subnormals round like normals (no
    flush), a carry out of the largest finite magnitudes gives +-inf, inf stays inf. Every NaN
    becomes the quiet NaN 0x7FC0 (torch's scalar conversion does the same; its vectorised CPU
    kernels give 0xFFFF, also a NaN).
    """
    x = np.asarray(x)
    if x.dtype != np.float32:
        raise TypeError(f"bf16_bits needs float32, got {x.dtype}")
    flat = np.ascontiguousarray(x).reshape(-1)  # 1-D: array (not scalar) arithmetic, no warnings
    u = flat.view(np.uint32)
    # uint32 arithmetic wraps only for NaN inputs (>= 0xFF800001 + bias), replaced below.
    rounded = (u + (np.uint32(0x7FFF) + ((u >> np.uint32(16)) & np.uint32(1)))) >> np.uint32(16)
    out = rounded.astype(np.uint16)
    out[np.isnan(flat)] = BF16_NAN
    return out.reshape(x.shape)


def bf16_bits_to_float32(bits: np.ndarray) -> np.ndarray:
    """uint16 bfloat16 bit patterns -> float32 (exact), same shape."""
    bits = np.asarray(bits)
    if bits.dtype != np.uint16:
        raise TypeError(f"bf16_bits_to_float32 needs uint16, got {bits.dtype}")
    return (bits.astype(np.uint32) << np.uint32(16)).view(np.float32)


def left_pad_rows(hidden: np.ndarray) -> int:
    """Length of the leading run of rows bitwise identical to row 0 if >= 2, else 0.

    hidden: (L, D) float32. Bitwise (on the float32 bits), so NaN rows compare equal to
    themselves and -0.0 differs from 0.0. All L rows equal gives L.
    """
    u = np.ascontiguousarray(hidden).view(np.uint32)
    same = (u == u[:1]).all(axis=1)
    run = len(same) if same.all() else int(np.argmin(same))
    return run if run >= 2 else 0


# --------------------------------------------------------------------------- groups


def vlm_arrays(
    token: str, vlm: Mapping[str, np.ndarray], file: str = "-", dim: int | None = None
) -> dict[str, np.ndarray]:
    """The "vlm" group of one scene.

    vlm: the release's feature dict as numpy arrays: `last_hidden_state` float32 (L, D),
    `high_command_one_hot` (4,), `status_feature` (8,) (any real dtype; stored as float32);
    other keys are ignored. dim: the required D, if given. file: named in errors.
    """

    def get(key: str, shape: tuple | None) -> np.ndarray:
        if key not in vlm:
            raise InputError(token, "vlm", file, f"no key {key!r} (has {sorted(vlm)})", key)
        v = np.asarray(vlm[key])
        if shape is not None and v.shape != shape:
            raise InputError(token, "vlm", file, f"shape {v.shape}, expected {shape}", key)
        if v.dtype.kind not in "biuf":
            raise InputError(token, "vlm", file, f"dtype {v.dtype} is not numeric", key)
        return v

    h = get("last_hidden_state", None)
    if h.ndim != 2 or h.shape[0] < 1 or h.shape[1] < 1:
        raise InputError(token, "vlm", file, f"shape {h.shape}, expected (L, D)",
                         "last_hidden_state")  # fmt: skip
    if dim is not None and h.shape[1] != dim:
        raise InputError(token, "vlm", file, f"shape {h.shape}: D = {h.shape[1]}, expected "
                         f"{dim}", "last_hidden_state")  # fmt: skip
    if h.dtype != np.float32:
        # bf16 bits must come from the float32 values exactly (a float64 input would round
        # twice); widen a bf16 / f16 tensor to float32 before calling.
        raise InputError(token, "vlm", file, f"dtype {h.dtype}, expected float32",
                         "last_hidden_state")  # fmt: skip
    return {
        "vlm_hidden_bf16": bf16_bits(h),
        "vlm_pad_rows": np.array(left_pad_rows(h), np.int32),
        "vlm_command_one_hot": get("high_command_one_hot", (4,)).astype(np.float32),
        "vlm_status_feature": get("status_feature", (8,)).astype(np.float32),
    }


def read_jpeg(token: str, path: Path, field: str = "") -> bytes:
    """The bytes of a JPEG file, checked for the SOI (FF D8) start and EOI (FF D9) end.

    Zero bytes after the EOI (padding some writers and copy tools leave) are accepted and
    kept; anything else after it, or no EOI, is a truncated or foreign file."""
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        why = "missing" if isinstance(e, FileNotFoundError) else f"unreadable ({e!r})"
        raise InputError(token, "camera", str(path), why, field) from e
    body = data.rstrip(b"\x00")
    if len(body) < 4 or body[:2] != JPEG_SOI or body[-2:] != JPEG_EOI:
        why = (f"not a complete JPEG ({len(data)} bytes, starts {data[:2].hex()}, ends "
               f"{data[-2:].hex()}; want ffd8 ... ffd9)")  # fmt: skip
        raise InputError(token, "camera", str(path), why, field)
    return data


def camera_arrays(
    token: str, cams: Mapping, sensor_blobs: str | os.PathLike, log_file: str = "-"
) -> dict[str, np.ndarray]:
    """The "cam" group of one scene from its frame-3 `cams` dict (OpenScene log layout).

    cams[ch] for ch in CAMERAS needs `data_path` (relative to sensor_blobs),
    `cam_intrinsic` (3, 3), `sensor2lidar_rotation` (3, 3), `sensor2lidar_translation` (3,).
    log_file: named in errors about the dict.
    """
    blobs, sizes, intr, s2l = [], [], [], []
    for ch in CAMERAS:

        def calib(key: str, shape: tuple, ch=ch) -> np.ndarray:
            field = f'cams["{ch}"]["{key}"]'
            if key not in cams[ch]:
                raise InputError(token, "camera", log_file, "missing", field)
            v = np.asarray(cams[ch][key], np.float64)
            if v.shape != shape:
                raise InputError(token, "camera", log_file, f"shape {v.shape}, want {shape}",
                                 field)  # fmt: skip
            return v

        if ch not in cams:
            raise InputError(token, "camera", log_file, f"no camera {ch} (has {sorted(cams)})",
                             f'cams["{ch}"]')  # fmt: skip
        if not cams[ch].get("data_path"):
            raise InputError(token, "camera", log_file, "missing or empty",
                             f'cams["{ch}"]["data_path"]')  # fmt: skip
        path = Path(sensor_blobs) / str(cams[ch]["data_path"])
        data = read_jpeg(token, path, f'cams["{ch}"]["data_path"]')
        m = np.eye(4)
        m[:3, :3] = calib("sensor2lidar_rotation", (3, 3))
        m[:3, 3] = calib("sensor2lidar_translation", (3,))
        intr.append(calib("cam_intrinsic", (3, 3)))
        s2l.append(m)
        blobs.append(data)
        sizes.append(len(data))
    return {
        "camera_jpeg": np.frombuffer(b"".join(blobs), np.uint8).copy(),
        "camera_jpeg_size": np.array(sizes, np.int32),
        "camera_intrinsics": np.stack(intr).astype(np.float32),
        "camera_sensor2lidar": np.stack(s2l).astype(np.float32),
    }


def split_jpegs(camera_jpeg: np.ndarray, camera_jpeg_size: np.ndarray) -> list[bytes]:
    """`camera_jpeg` (NJ,) uint8 -> the 4 JPEG files' bytes, in CAMERAS order."""
    ends = np.cumsum(np.asarray(camera_jpeg_size, np.int64))
    if len(ends) != len(CAMERAS) or ends[-1] != len(camera_jpeg):
        raise ValueError(f"camera_jpeg_size {list(camera_jpeg_size)} does not add up to "
                         f"{len(camera_jpeg)} bytes of camera_jpeg")  # fmt: skip
    buf = np.asarray(camera_jpeg, np.uint8).tobytes()
    return [buf[a:b] for a, b in zip([0, *ends[:-1]], ends)]


def map_arrays(
    token: str,
    lanes: Iterable[tuple],
    query_xy,
    radius: float,
    file: str = "-",
) -> dict[str, np.ndarray]:
    """The "map" group of one scene (module docstring).

    lanes: (id, layer, baseline, speed_limit_mps) per map object: id str, layer a
    `MAP_LAYERS` value, baseline (n >= 2, 3) x, y, heading (global; any real sequence, stored
    as float64 exactly), speed_limit_mps a float or None. query_xy (2,) and radius: the
    query. Nothing is simplified: every vertex is kept. Raises InputError (stage "map") naming
    `file` and the object's field, e.g. `LANE[20003].baseline_path.discrete_path`, for a
    baseline that is not (n >= 2, 3) finite numbers, a negative or infinite speed limit, an
    unknown layer, an empty id or an (id, layer) given twice.
    """
    names = {v: k for k, v in MAP_LAYERS.items()}
    rows = []
    for oid, layer, baseline, limit in lanes:
        where = f"{names.get(layer, layer)}[{oid}]"
        if not isinstance(oid, str) or not oid:
            raise InputError(token, "map", file, f"id {oid!r}, wanted a non-empty str", where)
        if layer not in names:
            raise InputError(token, "map", file, f"layer {layer!r}, wanted one of "
                             f"{MAP_LAYERS}", where)  # fmt: skip
        field = f"{where}.baseline_path.discrete_path"
        try:
            xyh = np.array(baseline, np.float64)
        except (TypeError, ValueError) as e:
            raise InputError(token, "map", file, f"not numbers ({e})", field) from e
        if xyh.ndim != 2 or xyh.shape[0] < 2 or xyh.shape[1] != 3:
            raise InputError(token, "map", file, f"shape {xyh.shape}, wanted (n >= 2, 3) "
                             "(x, y, heading)", field)  # fmt: skip
        if not np.isfinite(xyh).all():
            bad = tuple(int(i) for i in np.argwhere(~np.isfinite(xyh))[0])
            raise InputError(token, "map", file, f"non-finite value at {bad}", field)
        if limit is None:
            speed = np.nan  # nuPlan: no (or a NaN) speed limit in the map
        else:
            try:
                speed = float(limit)
            except (TypeError, ValueError) as e:
                raise InputError(token, "map", file, f"{limit!r} is not a number",
                                 f"{where}.speed_limit_mps") from e  # fmt: skip
            if not np.isfinite(speed) or speed < 0:
                raise InputError(token, "map", file, f"{speed} m/s, wanted a finite value "
                                 ">= 0 or None", f"{where}.speed_limit_mps")  # fmt: skip
        rows.append((oid, int(layer), xyh, speed))
    rows.sort(key=lambda r: (r[0], r[1]))
    for a, b in zip(rows, rows[1:]):
        if a[:2] == b[:2]:
            raise InputError(token, "map", file, "the map returned this object twice",
                             f"{names[a[1]]}[{a[0]}]")  # fmt: skip
    q = np.array(query_xy, np.float64).reshape(-1)
    if q.shape != (2,) or not np.isfinite(q).all():
        raise InputError(token, "map", file, f"query point {q.tolist()}", "map_query_xy")
    if not np.isfinite(radius) or radius <= 0:
        raise InputError(token, "map", file, f"query radius {radius}", "map_query_radius")
    baseline = np.concatenate([r[2] for r in rows]) if rows else np.zeros((0, 3), np.float64)
    return {
        "map_lane_ids": np.array([r[0] for r in rows], dtype=str),
        "map_lane_layer": np.array([r[1] for r in rows], np.int32),
        "map_lane_num_points": np.array([len(r[2]) for r in rows], np.int32),
        "map_lane_baseline": baseline,
        "map_lane_speed_limit_mps": np.array([r[3] for r in rows], np.float64),
        "map_query_xy": q,
        "map_query_radius": np.array(float(radius), np.float64),
    }


def staging_inputs(
    token: str,
    cams: Mapping | None = None,
    sensor_blobs: str | os.PathLike | None = None,
    vlm: Mapping[str, np.ndarray] | None = None,
    *,
    log_file: str = "-",
    vlm_file: str = "-",
    vlm_dim: int | None = None,
) -> dict[str, np.ndarray]:
    """The optional-group arrays of one scene: "cam" if sensor_blobs is given (then cams,
    the log's frame-3 `cams` dict, is required), "vlm" if vlm (see `vlm_arrays`) is given.

    Returns {name: array} with the names, dtypes and shapes of the module docstring, the VLM
    arrays first. Raises InputError (stage "vlm" or "camera") naming file, token and field.
    """
    out: dict[str, np.ndarray] = {}
    if vlm is not None:
        out.update(vlm_arrays(token, vlm, vlm_file, vlm_dim))
    if sensor_blobs is not None:
        if cams is None:
            raise InputError(token, "camera", log_file, "frame 3 has no cams", "cams")
        out.update(camera_arrays(token, cams, sensor_blobs, log_file))
    return out
