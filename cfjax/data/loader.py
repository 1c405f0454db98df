"""Loading scenes through grain: seeded shuffle, per-process slices, resumable iterators,
fixed-size padding with masks at batch time (static shapes for jit).

    it = make_iterator("data/synth/train", batch_size=32, seed=0)
    batch = next(it)                 # dict of numpy arrays, shapes in `batch_spec`
    state = it.get_state()           # store beside the train state (e.g. with orbax)
    it.set_state(state)              # resumes at the same element
    scene = to_pdm_scene(batch)      # the PDM score's input

Bad data raises the `cfjax.data.schema.DataError` subclass that names file, scene and field;
with `on_error="skip"` every record is checked when the source opens, bad ones are left out,
and `source.skipped` lists them (also reported through `warnings`).
"""

from __future__ import annotations

import dataclasses
import glob
import os
import warnings

import grain
import ml_dtypes
import numpy as np

from cfjax.data.schema import DataError, FieldShapeError
from cfjax.data.shards import ShardReader
from cfjax.metrics.scene import NUM_OBSERVATION_STEPS, PDMScene


def shard_paths(path: str | list[str]) -> list[str]:
    """Shard files of a split directory (sorted), a glob, or a list of files."""
    if isinstance(path, (list, tuple)):
        return [str(p) for p in path]
    if os.path.isdir(path):
        files = sorted(glob.glob(os.path.join(path, "*.cfs")))
    else:
        files = sorted(glob.glob(path))
    if not files:
        raise FileNotFoundError(f"no shard files (*.cfs) at {path!r}")
    return files


class SceneSource:
    """grain random-access source over the scenes of several shard files.

    Element i is a dict of unpadded numpy arrays (`cfjax.data.schema.FIELDS`).
    on_error: "raise" (default) or "skip" (checks every record up front, counts and reports).
    """

    def __init__(self, path: str | list[str], on_error: str = "raise"):
        if on_error not in ("raise", "skip"):
            raise ValueError(f"SceneSource: on_error must be 'raise' or 'skip', got {on_error!r}")
        self.on_error = on_error
        self.readers = [ShardReader(p) for p in shard_paths(path)]
        self.skipped: list[str] = []
        index = []
        for r, reader in enumerate(self.readers):
            if on_error == "raise":
                reader.check_size()
                index.extend((r, i) for i in range(len(reader)))
                continue
            for i in range(len(reader)):
                try:
                    reader.read(i)
                    index.append((r, i))
                except DataError as err:
                    self.skipped.append(str(err))
        if self.skipped:
            warnings.warn(
                f"SceneSource skipped {len(self.skipped)} bad scenes of "
                f"{len(index) + len(self.skipped)}; first: {self.skipped[0]}",
                stacklevel=2,
            )
        self.index = np.asarray(index, np.int64).reshape(-1, 2)
        metas = [rd.meta for rd in self.readers]
        self.meta = metas[0] if metas else {}

    def __len__(self) -> int:
        return int(self.index.shape[0])

    def __getitem__(self, i: int) -> dict:
        r, k = self.index[int(i)]
        return self.readers[r].read(int(k))

    def __repr__(self) -> str:
        return f"SceneSource({len(self.readers)} shards, {len(self)} scenes)"


@dataclasses.dataclass(frozen=True)
class PadConfig:
    """Padding sizes of a batch (static under jit). A scene that does not fit raises."""

    polygons: int = 96
    vertices: int = 20
    centerline: int = 128
    agents: int = 16
    vlm_length: int = 64


def _fit(name: str, n: int, cap: int, scene) -> None:
    if n > cap:
        raise FieldShapeError("<batch>", scene, name, f"{n} entries exceed the padding size "
                              f"{cap}; raise PadConfig")  # fmt: skip


def pad_scene(rec: dict, pad: PadConfig, bev_size: int) -> dict:
    """One stored scene -> fixed-shape arrays with masks (the keys of `batch_spec`)."""
    scene = int(rec["scene_id"])
    n_poly = len(rec["polygon_num_vertices"])
    _fit("polygon_num_vertices", n_poly, pad.polygons, scene)
    counts = rec["polygon_num_vertices"]
    if n_poly:
        _fit("polygon_vertices", int(counts.max()), pad.vertices, scene)
    verts = np.zeros((pad.polygons, pad.vertices, 2), np.float32)
    vmask = np.zeros((pad.polygons, pad.vertices), bool)
    row = np.repeat(np.arange(n_poly), counts)
    col = np.arange(len(row)) - np.repeat(np.cumsum(counts) - counts, counts)
    verts[row, col] = rec["polygon_vertices"]
    vmask[row, col] = True
    layer = np.full(pad.polygons, -1, np.int32)
    layer[:n_poly] = rec["polygon_layer"]
    on_route = np.zeros(pad.polygons, bool)
    on_route[:n_poly] = rec["polygon_on_route"]

    n_c = len(rec["centerline"])
    _fit("centerline", n_c, pad.centerline, scene)
    centerline = np.zeros((pad.centerline, 3), np.float32)
    centerline[:n_c] = rec["centerline"]
    centerline[n_c:] = rec["centerline"][-1]  # repeat the end: harmless for projections
    cmask = np.arange(pad.centerline) < n_c

    n_a = len(rec["agent_type"])
    _fit("agent_type", n_a, pad.agents, scene)

    def agents(name, fill=0):
        arr = rec[name]
        out = np.full((pad.agents,) + arr.shape[1:], fill, arr.dtype)
        out[:n_a] = arr
        return out

    agent_type = agents("agent_type", -1).astype(np.int32)

    n_l, dim = rec["vlm_hidden"].shape
    _fit("vlm_hidden", n_l, pad.vlm_length, scene)
    vlm = np.zeros((pad.vlm_length, dim), ml_dtypes.bfloat16)
    vlm[:n_l] = rec["vlm_hidden"]
    bev = np.unpackbits(rec["bev"], axis=-1, count=bev_size * bev_size)
    bev = bev.reshape(-1, bev_size, bev_size).astype(np.float32)

    return {
        "scene_id": np.int64(scene),
        "scene_type": np.int32(rec["scene_type"]),
        "command": np.int32(rec["command"]),
        "bev": bev,
        "ego_status": rec["ego_status"].astype(np.float32),
        "vlm_hidden": vlm,
        "vlm_mask": np.arange(pad.vlm_length) < n_l,
        "vlm_length": np.int32(n_l),
        "expert": rec["expert"].astype(np.float32),
        "expert_long": rec["expert_long"].astype(np.float32),
        "reference": rec["reference"].astype(np.float32),
        "traffic_light": np.int32(rec["traffic_light"]),
        "closed_exit": np.int32(rec["closed_exit"]),
        "construction": np.bool_(rec["construction"]),
        "lead_braking": np.bool_(rec["lead_braking"]),
        "lane_change": np.int32(rec["lane_change"]),
        "speed_limit": np.float32(rec["speed_limit"]),
        # PDMScene fields (cfjax.metrics.scene), same names.
        "initial_state": rec["initial_state"].astype(np.float32),
        "polygon_vertices": verts,
        "polygon_vertex_mask": vmask,
        "polygon_layer": layer,
        "polygon_on_route": on_route,
        "centerline": centerline,
        "centerline_mask": cmask,
        "agent_box": agents("agent_box"),
        "agent_velocity": agents("agent_velocity"),
        "agent_present": agents("agent_present", False),
        "agent_type": agent_type,
        "agent_is_dynamic": agents("agent_is_dynamic", False),
        "agent_history_box": agents("agent_history_box"),
        "agent_history_present": agents("agent_history_present", False),
        "reference_poses": rec["reference"].astype(np.float32),
    }


def batch_spec(batch_size: int, pad: PadConfig, bev_channels: int, bev_size: int, vlm_dim: int):
    """{key: (shape, dtype)} of a batch from `make_iterator`."""
    b, p, a, t = batch_size, pad.polygons, pad.agents, NUM_OBSERVATION_STEPS
    return {
        "scene_id": ((b,), np.int64),
        "scene_type": ((b,), np.int32),
        "command": ((b,), np.int32),
        "bev": ((b, bev_channels, bev_size, bev_size), np.float32),
        "ego_status": ((b, 11), np.float32),
        "vlm_hidden": ((b, pad.vlm_length, vlm_dim), ml_dtypes.bfloat16),
        "vlm_mask": ((b, pad.vlm_length), np.bool_),
        "vlm_length": ((b,), np.int32),
        "expert": ((b, 8, 3), np.float32),
        "expert_long": ((b, 8, 3), np.float32),
        "reference": ((b, 8, 3), np.float32),
        "traffic_light": ((b,), np.int32),
        "closed_exit": ((b,), np.int32),
        "construction": ((b,), np.bool_),
        "lead_braking": ((b,), np.bool_),
        "lane_change": ((b,), np.int32),
        "speed_limit": ((b,), np.float32),
        "initial_state": ((b, 11), np.float32),
        "polygon_vertices": ((b, p, pad.vertices, 2), np.float32),
        "polygon_vertex_mask": ((b, p, pad.vertices), np.bool_),
        "polygon_layer": ((b, p), np.int32),
        "polygon_on_route": ((b, p), np.bool_),
        "centerline": ((b, pad.centerline, 3), np.float32),
        "centerline_mask": ((b, pad.centerline), np.bool_),
        "agent_box": ((b, a, t, 5), np.float32),
        "agent_velocity": ((b, a, t, 2), np.float32),
        "agent_present": ((b, a, t), np.bool_),
        "agent_type": ((b, a), np.int32),
        "agent_is_dynamic": ((b, a), np.bool_),
        "agent_history_box": ((b, a, 4, 5), np.float32),
        "agent_history_present": ((b, a, 4), np.bool_),
        "reference_poses": ((b, 8, 3), np.float32),
    }


class _Pad(grain.transforms.Map):
    def __init__(self, pad: PadConfig, bev_size: int):
        self.pad, self.bev_size = pad, bev_size

    def map(self, element):
        return pad_scene(element, self.pad, self.bev_size)


def make_dataset(
    path: str | list[str],
    batch_size: int,
    pad: PadConfig = PadConfig(),
    seed: int = 0,
    shuffle: bool = True,
    num_epochs: int | None = None,
    shard_index: int = 0,
    shard_count: int = 1,
    drop_remainder: bool = True,
    on_error: str = "raise",
) -> grain.MapDataset:
    """grain pipeline: source -> seeded shuffle (reshuffled every epoch) -> repeat ->
    per-process slice -> pad -> batch.

    shard_index / shard_count: this process takes positions shard_index, shard_index + count,
    ... of the one global shuffled stream (use jax.process_index() / jax.process_count() for
    multi-host), with batch_size the per-process batch. Why slice after the shuffle: then
    global batch i (the processes' batches i together) holds the same scenes as batch i of a
    1-process run with batch_size x count, whatever the process count. num_epochs None repeats
    forever.
    """
    if not 0 <= shard_index < shard_count:
        raise ValueError(f"make_dataset: shard_index {shard_index} not in [0, {shard_count})")
    source = SceneSource(path, on_error=on_error)
    bev_size = int(source.meta.get("world", {}).get("bev", {}).get("size", 64))
    ds = grain.MapDataset.source(source)
    if shuffle:
        ds = ds.shuffle(seed=seed)
    if num_epochs != 1:
        ds = ds.repeat(num_epochs)
    if shard_count > 1:
        ds = ds[shard_index::shard_count]
    ds = ds.map(_Pad(pad, bev_size))
    return ds.batch(batch_size, drop_remainder=drop_remainder)


def make_iterator(
    path: str | list[str], batch_size: int, num_threads: int = 0, **kw
) -> grain.DatasetIterator:
    """Iterator over batches of `make_dataset`; it has get_state() / set_state(state).

    num_threads > 0 reads and pads scenes in that many background threads (grain
    ReadOptions) with a prefetch buffer of 2 batches; the state stays checkpointable.
    """
    ds = make_dataset(path, batch_size, **kw)
    if num_threads > 0:
        opts = grain.ReadOptions(num_threads=num_threads, prefetch_buffer_size=2)
        return iter(ds.to_iter_dataset(opts))
    return iter(ds)


def to_pdm_scene(batch: dict) -> PDMScene:
    """The PDM score's `PDMScene` from a batch (or one padded scene)."""
    names = [f.name for f in dataclasses.fields(PDMScene)]
    return PDMScene(**{n: batch[n] for n in names})
