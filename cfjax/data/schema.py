"""The versioned on-disk schema of a scene (synthetic world and NAVSIM-derived data alike).

Every scene is a record of named arrays. Shapes use symbols for sizes that vary per scene
(stored unpadded; padding happens at batch time, `cfjax.data.loader`) and integers for fixed
sizes. All poses and coordinates are in the ego's rear-axle frame at t = 0 (x forward, y left,
heading in rad). The full field table with units lives in docs/schema.md; `FIELDS` is the
machine-readable copy the reader checks every record against.

Symbols: P polygons, NV total polygon vertices, NL lanes, NLP total lane points, C centreline
points, A agents, K reference candidates, L VLM tokens, D VLM width, CH BEV channels, NB packed
BEV bytes per channel, NT caption bytes.

Schema version history:
    1  first version (agents over 51 steps at 0.1 s: 0 .. 5 s, since the PDM score's TTC looks
       ahead up to 4.9 s).
    2  semantic facts the PDM score sees: expert_blind, route_exit, stop_distance, hazard,
       hazard_distance, decision_distance, twin_id / twin_fact / twin_side (twin split);
       expert_long became the release's cubic spline (at t = 0.528 .. 5 s, no longer linear
       at 0.625 s steps), so v1 targets differ too.

Field groups: a kind of data set may carry a group of fields beside `FIELDS`; a shard lists
its groups in its header ("groups", absent for none) and the reader then requires them. The
synthetic world writes no group. `navsim` (`NAVSIM_FIELDS`, written by `python -m
cfjax.data.navsim pack`): the scene token as 16 ASCII bytes (uint8, like `caption`, so a
record stays plain numbers), the frame-3 time in us, the ring -> map object index (P counts
rings there: holes and MultiPolygon parts are rings of their object, each repeating the
object's layer and on-route flag), and the 41-state PDM-Closed reference the score tracks.

Shard groups (`SHARD_GROUPS`): `vlm` (`VLM_FIELDS`) and `cam` (`CAM_FIELDS`) live in shards
of their own beside the core shards (header "core": false; records hold `scene_id`, the
token and the group's fields), same partition and order, so a loader that does not need them
never reads them. `vlm_hidden` there is the VLM's last hidden state, stored as bfloat16 (2
bytes a value, decoded through ml_dtypes), and replaces the core record's empty one.
"""

from __future__ import annotations

import dataclasses

import ml_dtypes
import numpy as np

SCHEMA_VERSION = 2
SHARD_FORMAT = "cfjax-scene-shard"


@dataclasses.dataclass(frozen=True)
class Field:
    name: str
    dtype: str
    shape: tuple  # ints are fixed sizes, strings are per-scene symbols
    doc: str

    @property
    def np_dtype(self) -> np.dtype:
        return np_dtype(self.dtype)


def np_dtype(name: str) -> np.dtype:
    """numpy dtype for a schema dtype name ('bfloat16' via ml_dtypes)."""
    return np.dtype(ml_dtypes.bfloat16) if name == "bfloat16" else np.dtype(name)


FIELDS: tuple[Field, ...] = (
    Field("scene_id", "int64", (), "index of the scene in its split"),
    Field("scene_type", "int8", (), "cfjax.world.scenes.SCENE_TYPES index"),
    Field("command", "int8", (), "NAVSIM driving command: 0 left, 1 straight, 2 right, 3 unknown"),
    Field("attempts", "int16", (), "layouts drawn until the expert passed its checks"),
    Field("ego_status", "float32", (11,), "model input: pose 3, velocity 2, accel 2, command 4"),
    Field("initial_state", "float32", (11,), "NAVSIM StateIndex ego state for the PDM score"),
    Field("expert", "float32", (8, 3), "expert trajectory, 8 poses at 0.5 s"),
    Field("expert_long", "float32", (8, 3), "cubic spline of the 10 expert poses, 8 at 0.53..5 s"),
    Field("expert_blind", "float32", (8, 3), "expert of the same scene with every fact off"),
    Field("reference", "float32", (8, 3), "PDM-Closed-style reference, 8 poses at 0.5 s"),
    Field("reference_candidates", "float32", ("K", 8, 3), "candidates the reference is from"),
    Field("bev", "uint8", ("CH", "NB"), "binary BEV raster, np.packbits over H*W per channel"),
    Field("polygon_vertices", "float32", ("NV", 2), "all polygon rings, concatenated [m]"),
    Field("polygon_num_vertices", "int32", ("P",), "vertices of each ring"),
    Field("polygon_layer", "int8", ("P",), "NAVSIM SemanticMapLayer of each polygon"),
    Field("polygon_on_route", "bool", ("P",), "lane / connector of the route's roadblocks"),
    Field("lane_points", "float32", ("NLP", 2), "lane centrelines (2 m spacing), concatenated"),
    Field("lane_num_points", "int32", ("NL",), "points of each lane centreline"),
    Field("centerline", "float32", ("C", 3), "route centreline (x, y, heading), 2 m spacing"),
    Field("agent_box", "float32", ("A", 51, 5), "(x, y, heading, length, width), 0..5 s"),
    Field("agent_velocity", "float32", ("A", 51, 2), "(vx, vy) in the ego frame [m/s]"),
    Field("agent_present", "bool", ("A", 51), "the agent exists at that step"),
    Field("agent_history_box", "float32", ("A", 4, 5), "boxes at t = -1.5, -1, -0.5, 0 s"),
    Field("agent_history_present", "bool", ("A", 4), "history presence"),
    Field("agent_type", "int8", ("A",), "NAVSIM TrackedObjectType"),
    Field("agent_is_dynamic", "bool", ("A",), "a moving-object class (nuPlan Agent)"),
    Field("agent_id", "int32", ("A",), "track id, unique within the scene"),
    Field("traffic_light", "int8", (), "0 none, 1 green, 2 red (not in the BEV)"),
    Field("closed_exit", "int8", (), "-1 none, else the closed exit's command (not in the BEV)"),
    Field("route_exit", "int8", (), "junction: the exit the PDM route takes (command), else -1"),
    Field("stop_distance", "float32", (), "junction: route distance to the stop line [m], or -1"),
    Field("hazard", "bool", (), "a stalled vehicle or road works beyond the raster (caption)"),
    Field("hazard_distance", "float32", (), "route distance to the hazard's rear [m], or -1"),
    Field("construction", "bool", (), "a construction zone lowers the limit (not in the BEV)"),
    Field("lead_braking", "bool", (), "the lead car's brake lights are on (not in the BEV)"),
    Field("lane_change", "int8", (), "expert lane change: +1 left, -1 right, 0 none"),
    Field("speed_limit", "float32", (), "lowest speed limit ahead [m/s]"),
    Field("decision_distance", "float32", (), "4 s path length between yielding and going [m]"),
    Field("twin_id", "int32", (), "twin split: the pair index, else -1"),
    Field("twin_fact", "int8", (), "twin split: cfjax.world.scenes.FACTS index, else -1"),
    Field("twin_side", "int8", (), "twin split: 1 fact on, 0 fact off, else -1"),
    Field("caption", "uint8", ("NT",), "UTF-8 caption of the scene's semantics"),
    Field("vlm_hidden", "bfloat16", ("L", "D"), "VLM hidden states, unpadded, true length L"),
)
FIELD_BY_NAME = {f.name: f for f in FIELDS}

TOKEN_LENGTH = 16  # NAVSIM scene tokens: 16 lowercase hex digits
NAVSIM_FIELDS: tuple[Field, ...] = (
    Field("token", "uint8", (TOKEN_LENGTH,), "NAVSIM scene token (frame-3 lidar_pc), ASCII"),
    Field("timestamp_us", "int64", (), "frame-3 timestamp [us] (NAVSIM's time grid)"),
    Field("polygon_object", "int32", ("P",), "map object of each ring, 0 .. objects - 1"),
    Field(
        "reference_states",
        "float32",
        (41, 11),
        "PDM-Closed reference 0..4 s at 0.1 s, StateIndex columns, poses in the ego frame",
    ),
    Field(
        "ego_history",
        "float32",
        (4, 11),
        "frames 0..3 (3 = now) in the ego_status layout: pose in the frame-3 ego frame, "
        "velocity, acceleration, command one-hot; row 3 equals ego_status",
    ),
)
# Shard groups: fields stored in shards of their own (OUT/<split>/<group>/shard_*.cfs, beside
# the core shards OUT/<split>/shard_*.cfs, same partition and record order), so a loader that
# does not need them never reads their bytes. Each record repeats the scene's token, which the
# loader checks against the core record of the same index. `vlm_hidden` is the core field's
# own definition: the core record keeps an empty (0, D) one, the group's replaces it.
_TOKEN = NAVSIM_FIELDS[0]
VLM_FIELDS: tuple[Field, ...] = (
    _TOKEN,
    FIELD_BY_NAME["vlm_hidden"],
    Field("vlm_pad_rows", "int32", (), "leading tokenizer-pad rows of vlm_hidden (0: none)"),
    Field("vlm_command_one_hot", "float32", (4,), "the VLM cache's command one-hot (check)"),
    Field("vlm_status_feature", "float32", (8,), "the VLM cache's cmd 4 + v 2 + a 2 (check)"),
)
CAMERA_VIEWS = ("CAM_F0", "CAM_B0", "CAM_L0", "CAM_R0")  # the release's stacking order
CAM_FIELDS: tuple[Field, ...] = (
    _TOKEN,
    Field("camera_jpeg", "uint8", ("NJ",), "the 4 original JPEG files, concatenated"),
    Field("camera_jpeg_size", "int32", (4,), "bytes of each view's JPEG, CAMERA_VIEWS order"),
    Field("camera_intrinsics", "float32", (4, 3, 3), "K of each view at its original size [px]"),
    Field("camera_sensor2lidar", "float32", (4, 4, 4), "camera -> lidar transform [m]"),
)
SHARD_GROUPS: dict[str, tuple[Field, ...]] = {"vlm": VLM_FIELDS, "cam": CAM_FIELDS}
GROUPS: dict[str, tuple[Field, ...]] = {"navsim": NAVSIM_FIELDS, **SHARD_GROUPS}
ALL_FIELDS: dict[str, Field] = {
    **FIELD_BY_NAME,
    **{f.name: f for group in GROUPS.values() for f in group},
}
# A shard of a shard group holds its group's fields and the scene id (`core` False).
_SCENE_ID = FIELD_BY_NAME["scene_id"]


def group_fields(groups=(), core: bool = True) -> tuple[Field, ...]:
    """`FIELDS` (core False: only `scene_id`) then the fields of each named group, each
    name once (unknown group names raise KeyError)."""
    out = list(FIELDS) if core else [_SCENE_ID]
    for g in groups:
        if g not in GROUPS:
            raise KeyError(f"unknown field group {g!r}; this cfjax knows {sorted(GROUPS)}")
        out.extend(f for f in GROUPS[g] if f not in out)
    return tuple(out)


def encode_token(token: str) -> np.ndarray:
    """A 16-hex-digit scene token -> uint8 (16,) ASCII codes (the `token` field)."""
    raw = str(token).encode("ascii")
    if len(raw) != TOKEN_LENGTH:
        raise ValueError(f"token {token!r}: {len(raw)} characters, wanted {TOKEN_LENGTH}")
    return np.frombuffer(raw, np.uint8).copy()


def decode_token(codes) -> str:
    """uint8 (16,) ASCII codes (the `token` field) -> the token string."""
    return np.asarray(codes, np.uint8).tobytes().decode("ascii")


class DataError(ValueError):
    """A data problem; the message names the file, the scene and the field."""

    def __init__(self, file: str, scene: str | int, field: str, why: str):
        self.file, self.scene, self.field, self.why = str(file), scene, field, why
        super().__init__(f"{self.file}: scene {scene}, field {field!r}: {why}")


class CorruptShardError(DataError):
    """Truncated file, bad magic, or a checksum that does not match."""


class SchemaVersionError(DataError):
    """The shard was written with another schema version."""


class MissingFieldError(DataError):
    """A field the schema requires is absent."""


class NonFiniteError(DataError):
    """A float field holds NaN or infinity."""


class FieldShapeError(DataError):
    """A field's dtype or shape does not match the schema."""


class IncompleteDatasetError(DataError):
    """No manifest (an interrupted generator, a half-copied folder), or shards the manifest
    lists are missing or unlisted ones present."""


class MismatchedShardError(DataError):
    """A shard's meta (schema version, seed, split, world config, BEV channels) disagrees with
    the manifest or the other shards, or its scene ids repeat another shard's."""


def validate_record(
    record: dict, file: str = "<memory>", scene: str | int = "?", groups=(), core: bool = True
) -> dict:
    """Check one record against `FIELDS` (and the fields of `groups`; core False: a shard
    group's record, `scene_id` and the groups' fields only); returns it. Raises the
    `DataError` subclasses."""
    sizes: dict[str, int] = {}
    for f in group_fields(groups, core):
        if f.name not in record or record[f.name] is None:
            raise MissingFieldError(file, scene, f.name, "required by schema "
                                    f"v{SCHEMA_VERSION} but absent")  # fmt: skip
        arr = np.asarray(record[f.name])
        if arr.dtype != f.np_dtype:
            raise FieldShapeError(file, scene, f.name, f"dtype {arr.dtype}, wanted {f.dtype}")
        if arr.ndim != len(f.shape):
            raise FieldShapeError(file, scene, f.name, f"shape {arr.shape}, wanted {f.shape}")
        for size, spec in zip(arr.shape, f.shape):
            if isinstance(spec, int):
                ok = size == spec
            else:
                ok = sizes.setdefault(spec, size) == size
            if not ok:
                raise FieldShapeError(
                    file, scene, f.name, f"shape {arr.shape}, wanted {f.shape} with {sizes}"
                )
        if arr.dtype.kind == "f" or f.dtype == "bfloat16":
            if f.dtype == "bfloat16":
                # All exponent bits set is inf / NaN: an integer test on the bit patterns
                # spares a float32 copy of the (2800, 1536) VLM states.
                finite = (np.ascontiguousarray(arr).view(np.uint16) & 0x7F80) != 0x7F80
            else:
                finite = np.isfinite(arr)
            if not finite.all():
                bad = tuple(int(i) for i in np.argwhere(~finite)[0])
                raise NonFiniteError(file, scene, f.name, f"non-finite value at index {bad}")
    if "vlm" in groups:
        rows = int(record["vlm_pad_rows"])
        if not 0 <= rows <= record["vlm_hidden"].shape[0]:
            why = f"{rows}, wanted 0 .. {record['vlm_hidden'].shape[0]} (the rows of vlm_hidden)"
            raise FieldShapeError(file, scene, "vlm_pad_rows", why)
    if "cam" in groups:
        size = np.asarray(record["camera_jpeg_size"], np.int64)
        if size.min() < 1 or int(size.sum()) != record["camera_jpeg"].shape[0]:
            why = (f"{size.tolist()} do not sum to the {record['camera_jpeg'].shape[0]} bytes "
                   "of camera_jpeg (or a view is empty)")  # fmt: skip
            raise FieldShapeError(file, scene, "camera_jpeg_size", why)
    if not core:
        return record
    if int(np.sum(record["polygon_num_vertices"])) != sizes["NV"]:
        raise FieldShapeError(file, scene, "polygon_num_vertices", "does not sum to the "
                              f"{sizes['NV']} rows of polygon_vertices")  # fmt: skip
    if int(np.sum(record["lane_num_points"])) != sizes["NLP"]:
        raise FieldShapeError(file, scene, "lane_num_points", "does not sum to the "
                              f"{sizes['NLP']} rows of lane_points")  # fmt: skip
    if "polygon_object" in record and "navsim" in groups:
        obj = np.asarray(record["polygon_object"])
        if obj.size and (obj.min() < 0 or np.any(np.diff(obj) < 0)):
            why = "must be >= 0 and non-decreasing (the rings of an object are adjacent)"
            raise FieldShapeError(file, scene, "polygon_object", why)
    return record
