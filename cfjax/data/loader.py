"""Loading scenes through grain: seeded shuffle, per-process slices, resumable iterators,
fixed-size padding with masks at batch time (static shapes for jit).

    it = make_iterator("data/synth/train", batch_size=32, seed=0)
    batch = next(it)                 # dict of numpy arrays, shapes in `batch_spec`
    state = it.get_state()           # store beside the train state (e.g. with orbax)
    it.set_state(state)              # resumes at the same element
    scene = to_pdm_scene(batch)      # the PDM score's input

A split folder (OUT/train) is read only as part of a complete data set: OUT/manifest.json
must exist (the generator writes it last) and list exactly the shards present, and every
shard's meta (schema version, seed, split, world config, BEV channels) must agree with it and
with the other shards; scene ids must not repeat. A glob or a list of shard files is a
hand-picked selection: no completeness check, but the same agreement checks (with the
manifest of their data set when there is one).

Shard groups (a packed NAVSIM set's `vlm/` and `cam/` folders beside a split's core shards)
are read only when asked for (`SceneInputs`): the VLM
states join as `vlm_hidden` (L, D) bfloat16, the cameras are decoded into `images`
(4, H, W, 3) float32 (`decode_cameras`, the release's Pillow preprocessing).

Bad data raises the `cfjax.data.schema.DataError` subclass that names file, scene and field;
with `on_bad_scene="skip"` every record is checked when the source opens, bad ones are left
out, counted in `source.num_skipped`, listed in `source.skipped` and reported through
`warnings` (the iterator of `make_iterator` carries the same as `skipped_scenes` /
`num_skipped_scenes`).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import glob
import io
import json
import math
import os
import pathlib
import threading
import typing
import warnings
from typing import Literal

import grain
import jax
import ml_dtypes
import numpy as np

from cfjax.data.schema import (
    CAMERA_VIEWS,
    SCHEMA_VERSION,
    SHARD_GROUPS,
    DataError,
    FieldShapeError,
    IncompleteDatasetError,
    MismatchedShardError,
    NonFiniteError,
    SchemaVersionError,
    decode_token,
)
from cfjax.data.shards import ShardReader
from cfjax.metrics.scene import NUM_OBSERVATION_STEPS, PDMScene

MANIFEST = "manifest.json"
BadScene = Literal["raise", "skip"]
_REGENERATE = "regenerate it (python -m cfjax.world.generate --out {root} --overwrite ...)"
_REPACK = "repack it from its staging files (python -m cfjax.data.navsim pack STAGING {root})"


def read_manifest(root: str) -> dict:
    """The manifest of the data set at `root`, which must exist (it marks a complete set)
    and carry this cfjax's schema version."""
    path = os.path.join(root, MANIFEST)
    try:
        with open(path) as fh:
            manifest = json.load(fh)
    except FileNotFoundError:
        raise IncompleteDatasetError(
            path, "-", "manifest", "missing: the data set is incomplete (an interrupted "
            "generator or copy?) or not a cfjax data set; " + _REGENERATE.format(root=root)
        ) from None  # fmt: skip
    except ValueError as err:
        raise IncompleteDatasetError(path, "-", "manifest", f"not valid JSON ({err}); "
                                     + _REGENERATE.format(root=root)) from None  # fmt: skip
    if not isinstance(manifest, dict) or not isinstance(manifest.get("splits"), dict):
        raise IncompleteDatasetError(path, "-", "splits", "the manifest has no 'splits' table; "
                                     + _REGENERATE.format(root=root))  # fmt: skip
    if manifest.get("schema_version") != SCHEMA_VERSION:
        again = (_REPACK if "navsim" in manifest else _REGENERATE).format(root=root)
        raise SchemaVersionError(
            path, "-", "schema_version", f"data set has schema v{manifest.get('schema_version')}"
            f", this cfjax reads v{SCHEMA_VERSION}; " + again
        )  # fmt: skip
    return manifest


def shard_paths(path: str | list[str]) -> list[str]:
    """Shard files of a split directory (sorted), a glob, or a list of files."""
    if isinstance(path, (list, tuple)):
        if not path:
            raise FileNotFoundError("shard_paths: an empty list of shard files")
        return [str(p) for p in path]
    if os.path.isdir(path):
        files = sorted(glob.glob(os.path.join(path, "*.cfs")))
        if not files and os.path.exists(os.path.join(path, MANIFEST)):
            raise FileNotFoundError(
                f"{path!r} is a data set's root folder; pass one of its splits, e.g. "
                f"{os.path.join(path, 'train')!r}"
            )
    else:
        files = sorted(glob.glob(path))
    if not files:
        raise FileNotFoundError(f"no shard files (*.cfs) at {path!r}")
    return files


def _flatten(d, prefix: str = "") -> dict:
    if not isinstance(d, dict):
        return {prefix: d}
    out = {}
    for k in sorted(d):
        out.update(_flatten(d[k], f"{prefix}.{k}" if prefix else str(k)))
    return out


def _facts(meta: dict, schema_version) -> dict:
    """What every shard of one data set shares, flattened ('world.bev.size', ...)."""
    facts = {"schema_version": schema_version}
    for key in ("seed", "split", "bev_channels"):
        facts[key] = meta.get(key, "<absent>")
    facts.update(_flatten(meta.get("world", "<absent>"), "world"))
    return facts


def _first_difference(got: dict, want: dict) -> str | None:
    for key in list(want) + [k for k in got if k not in want]:
        if got.get(key, "<absent>") != want.get(key, "<absent>"):
            return key
    return None


@dataclasses.dataclass(frozen=True)
class SceneInputs:
    """The optional inputs a loader reads besides the core shards.

    vlm: read the `vlm/` shard group (the VLM hidden states): None reads it when the set has
        one, False never (the batch then holds the core record's empty states: the padding
        is one masked row), True requires it on a set that has shard groups.
    cameras: (H, W) pixels: read the `cam/` group and give `images` float32 (4, H, W, 3)
        per scene (`decode_cameras`); None: no cameras (the BEV raster only).
    mask_vlm_pad: mark the `vlm_pad_rows` leading (tokenizer-pad) rows invalid in
        `vlm_mask`; False (default) marks every stored row valid, as the release does.
    """

    vlm: bool | None = None
    cameras: tuple[int, int] | None = None
    mask_vlm_pad: bool = False

    def __post_init__(self):
        if self.cameras is not None:
            h, w = self.cameras
            if not (_positive_int(h) and _positive_int(w)):
                raise ValueError(f"SceneInputs.cameras: {self.cameras!r}, wanted (H, W) >= 1")
            object.__setattr__(self, "cameras", (int(h), int(w)))


# ImageNet mean / std of the release's camera normalisation (torchvision's values), float32.
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)
DECODE_THREADS = 4  # one per view: Pillow releases the GIL while decoding and resizing
_POOL: concurrent.futures.ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def _pool() -> concurrent.futures.ThreadPoolExecutor:
    # Module-level and lazy: a source is pickled into grain workers, a pool cannot be.
    global _POOL
    with _POOL_LOCK:
        if _POOL is None:
            _POOL = concurrent.futures.ThreadPoolExecutor(DECODE_THREADS, "cfjax-jpeg")
        return _POOL


def decode_view(jpeg: bytes, size: tuple[int, int]) -> np.ndarray:
    """One camera JPEG -> float32 (H, W, 3), size = (H, W): the release's preprocessing,
    `PIL.Image.open(f).convert("RGB").resize((W, H))` (bicubic), then /255 and the ImageNet
    mean / std, in float32. Raises what Pillow raises for a file it cannot decode."""
    from PIL import Image

    h, w = size
    with Image.open(io.BytesIO(jpeg)) as img:
        rgb = img.convert("RGB").resize((w, h), Image.Resampling.BICUBIC)
        x = np.asarray(rgb, np.uint8).astype(np.float32)
    return (x / np.float32(255.0) - IMAGENET_MEAN) / IMAGENET_STD


def decode_cameras(rec: dict, size: tuple[int, int], file: str = "<record>",
                   token: str = "?") -> np.ndarray:  # fmt: skip
    """float32 (4, H, W, 3) images of a record's `camera_jpeg` (views in `CAMERA_VIEWS`
    order, `decode_view` each, the 4 in parallel threads). A view that does not decode
    raises DataError naming the file, the token and field camera_jpeg (with the view)."""
    blob = np.asarray(rec["camera_jpeg"], np.uint8)
    sizes = np.asarray(rec["camera_jpeg_size"], np.int64)
    starts = np.concatenate([[0], np.cumsum(sizes)])
    views = [blob[starts[v] : starts[v + 1]].tobytes() for v in range(len(CAMERA_VIEWS))]
    futures = [_pool().submit(decode_view, v, size) for v in views]
    out = np.empty((len(views), *size, 3), np.float32)
    for v, fut in enumerate(futures):
        try:
            out[v] = fut.result()
        except Exception as err:  # noqa: BLE001 - Pillow raises OSError, ValueError, SyntaxError...
            raise DataError(file, token, "camera_jpeg", f"view {v} ({CAMERA_VIEWS[v]}, "
                            f"{sizes[v]} bytes) does not decode: {type(err).__name__}: "
                            f"{err}") from None  # fmt: skip
    return out


class SceneSource:
    """grain random-access source over the scenes of several shard files.

    Element i is a dict of unpadded numpy arrays (`cfjax.data.schema.FIELDS`).
    path: a split folder of a complete data set (OUT/train), a glob or a list of shard files.
    on_bad_scene: "raise" (default) or "skip": check every record up front, leave out the bad
        ones (and shards whose header cannot be read), count and report them.
    check: validate every record read against the schema and the data set's BEV size and
        VLM width (on by default; checksums are verified either way).
    inputs: which shard groups to join (`SceneInputs`; None: `SceneInputs()`). A group
        record is read from <split>/<group>/<core shard's name>, record i with core record
        i; its token must be the core record's. Its fields replace or join the core
        record's (`vlm_hidden` (L, D) replaces the empty core one); with `inputs.cameras`
        the JPEGs are decoded into `images` (4, H, W, 3) float32 and the raw camera fields
        dropped. `self.groups` lists the groups read.
    """

    def __init__(self, path: str | list[str], on_bad_scene: BadScene = "raise", check: bool = True,
                 inputs: SceneInputs | None = None):  # fmt: skip
        if on_bad_scene not in ("raise", "skip"):
            raise ValueError(
                f"SceneSource: on_bad_scene must be 'raise' or 'skip', got {on_bad_scene!r}"
            )
        self.on_bad_scene, self.check = on_bad_scene, bool(check)
        self.inputs = SceneInputs() if inputs is None else inputs
        files = shard_paths(path)
        self.skipped: list[str] = []
        self.num_skipped = 0
        self.manifest, self.split, root = self._find_manifest(path, files)
        listed = self._split_entry().get("files")
        listed = listed if isinstance(listed, dict) else None
        whole = not isinstance(path, (list, tuple)) and os.path.isdir(path)
        if whole:
            self._check_complete(files, listed, root)
        self.readers = []
        for p in files:
            try:
                self.readers.append(ShardReader(p))
            except DataError as err:
                if on_bad_scene == "raise":
                    raise
                lost = (listed or {}).get(os.path.basename(p), 0)
                self.skipped.append(f"{err} (whole shard left out, {lost or 'unknown'} scenes)")
                self.num_skipped += lost
        self._check_agreement(whole)
        self.meta = self._meta()
        self.bev_size, self.bev_channels, self.vlm_dim = self._sizes()
        self.groups = self._groups(root)
        self.group_readers = [self._open_groups(reader) for reader in self.readers]
        index, total = [], self.num_skipped
        for r, reader in enumerate(self.readers):
            total += len(reader)
            if on_bad_scene == "raise":
                reader.check_size()
                for g in self.group_readers[r].values():
                    g.check_size()
                index.extend((r, i) for i in range(len(reader)))
                continue
            for i in range(len(reader)):
                try:
                    self._read(r, i, decode=False, validate=True)
                    index.append((r, i))
                except DataError as err:
                    self.skipped.append(str(err))
                    self.num_skipped += 1
        if self.skipped:
            shown = "; ".join(self.skipped[:3])
            more = f"; and {len(self.skipped) - 3} more" if len(self.skipped) > 3 else ""
            warnings.warn(
                f"SceneSource skipped {self.num_skipped} bad scenes of {total}: {shown}{more}",
                stacklevel=2,
            )
        self.index = np.asarray(index, np.int64).reshape(-1, 2)

    def _groups(self, root) -> tuple[str, ...]:
        """The shard groups to read: those `self.inputs` asks for, in schema order."""
        have = (self.manifest or {}).get("shard_groups", [])
        have = [g for g in have if g in SHARD_GROUPS] if isinstance(have, list) else []
        where = os.path.join(root, MANIFEST) if root else "<shard files>"
        want = []
        vlm = self.inputs.vlm
        if vlm or (vlm is None and "vlm" in have):
            if "vlm" not in have and have:
                raise IncompleteDatasetError(where, "-", "shard_groups", f"the set has groups "
                                             f"{have}, no 'vlm': it holds no VLM states; "
                                             "repack with them")  # fmt: skip
            if "vlm" in have:
                want.append("vlm")
        if self.inputs.cameras is not None:
            if "cam" not in have:
                raise IncompleteDatasetError(where, "-", "shard_groups", f"the set has groups "
                                             f"{have}, no 'cam': it holds no camera images "
                                             "(use the BEV input, --data.scene-input bev, or "
                                             "repack with cameras)")  # fmt: skip
            want.append("cam")
        return tuple(g for g in SHARD_GROUPS if g in want)

    def _open_groups(self, reader: ShardReader) -> dict[str, ShardReader]:
        """{group: reader} of the group shards beside a core shard, checked to hold its
        scenes in its order."""
        out = {}
        folder, name = os.path.split(reader.path)
        for g in self.groups:
            path = os.path.join(folder, g, name)
            if not os.path.isfile(path):
                raise IncompleteDatasetError(path, "all", f"{g}/", "missing: the set lists "
                                             f"shard group {g!r} but this core shard ({name}) "
                                             "has no group shard; repack the set or copy the "
                                             "whole split folder")  # fmt: skip
            other = ShardReader(path)
            if other.core or other.groups != (g,):
                raise MismatchedShardError(path, "all", "groups", f"a shard of groups "
                                           f"{list(other.groups)} (core {other.core}), wanted "
                                           f"shard group {g!r} alone")  # fmt: skip
            if other.scene_ids != reader.scene_ids:
                raise MismatchedShardError(path, "all", "scene_ids", f"{len(other)} records "
                                           f"that are not the {len(reader)} scenes of "
                                           f"{reader.path} in its order: a group shard of "
                                           "another pack? Repack the set")  # fmt: skip
            out[g] = other
        return out

    def _read(self, r: int, i: int, decode: bool = True, validate: bool | None = None) -> dict:
        """Core record i of reader r joined with its group records; validate (None: `check`)
        checks them against the schema and the set's sizes. decode False skips the camera
        decode (the up-front pass of on_bad_scene="skip" checks the records, not the JPEG
        pixels: a JPEG that does not decode raises when its scene is read)."""
        validate = self.check if validate is None else validate
        reader = self.readers[r]
        scene = reader.scene_ids[i]
        rec = reader.read(i, validate=validate)
        if validate:
            self._check_record(rec, reader.path, scene)
        if not self.group_readers[r]:
            return rec
        rec = dict(rec)
        token = decode_token(rec["token"]) if "token" in rec else str(scene)
        for other in self.group_readers[r].values():
            extra = other.read(i, validate=validate)
            got = decode_token(extra["token"])
            if got != token:
                raise MismatchedShardError(other.path, token, "token", f"record {i} holds "
                                           f"token {got}, core record {i} of {reader.path} "
                                           f"holds {token}: the group shard is not this "
                                           "shard's; repack the set")  # fmt: skip
            rec.update({k: v for k, v in extra.items() if k not in ("scene_id", "token")})
        if "cam" in self.group_readers[r] and decode:
            path = self.group_readers[r]["cam"].path
            rec["images"] = decode_cameras(rec, self.inputs.cameras, path, token)
        if self.inputs.cameras is not None:
            for k in ("camera_jpeg", "camera_jpeg_size"):
                rec.pop(k, None)
        return rec

    def _split_entry(self) -> dict:
        """The manifest's table of this split ({} without a manifest)."""
        entry = (self.manifest or {}).get("splits", {}).get(self.split)
        return entry if isinstance(entry, dict) else {}

    @staticmethod
    def _find_manifest(path, files: list[str]):
        """(manifest or None, split name, data set root) of the files' data set."""
        dirs = {os.path.dirname(os.path.abspath(f)) for f in files}
        if len(dirs) != 1:
            return None, None, None
        split_dir = dirs.pop()
        root, split = os.path.dirname(split_dir), os.path.basename(split_dir)
        if isinstance(path, (list, tuple)) or not os.path.isdir(path):
            # A hand-picked selection: use its data set's manifest when there is one.
            if not os.path.exists(os.path.join(root, MANIFEST)):
                return None, split, root
        manifest = read_manifest(root)
        if split not in manifest["splits"]:
            raise IncompleteDatasetError(
                os.path.join(root, MANIFEST), "-", "splits", f"no split {split!r} (it lists "
                f"{sorted(manifest['splits'])}): {split_dir} is not part of this data set; "
                + _REGENERATE.format(root=root)
            )  # fmt: skip
        return manifest, split, root

    def _check_complete(self, files: list[str], listed, root) -> None:
        if self.manifest is None:
            return
        entry = self._split_entry()
        split_dir = os.path.dirname(os.path.abspath(files[0]))
        names = [os.path.basename(f) for f in files]
        if isinstance(listed, dict):
            for name in listed:
                if name not in names:
                    raise IncompleteDatasetError(
                        os.path.join(split_dir, name), "all", "-", "listed in the manifest "
                        "but missing; " + _REGENERATE.format(root=root)
                    )  # fmt: skip
            for name in names:
                if name not in listed:
                    raise IncompleteDatasetError(
                        os.path.join(split_dir, name), "all", "-", "not in the manifest (a "
                        "shard of another data set?); move it away or "
                        + _REGENERATE.format(root=root)
                    )  # fmt: skip
        elif entry.get("shards") not in (None, len(files)):
            raise IncompleteDatasetError(
                split_dir, "all", "-", f"{len(files)} shard files, the manifest says "
                f"{entry.get('shards')}; " + _REGENERATE.format(root=root)
            )  # fmt: skip

    def _check_agreement(self, whole: bool) -> None:
        """Every shard agrees with the manifest (or, without one, with the first shard)."""
        if not self.readers:
            return
        man = self.manifest
        if man is not None:
            meta = {k: man.get(k, "<absent>") for k in ("seed", "world", "bev_channels")}
            want = _facts({**meta, "split": self.split}, man.get("schema_version"))
            against = "the manifest"
        else:
            first = self.readers[0]
            want = _facts(first.meta, first.header.get("schema_version"))
            against = f"the first shard {first.path}"
        entry = self._split_entry()
        listed = entry.get("files") if isinstance(entry.get("files"), dict) else {}
        seen: dict[int, str] = {}
        total = 0
        for reader in self.readers:
            got = _facts(reader.meta, reader.header.get("schema_version"))
            key = _first_difference(got, want)
            if key is not None:
                raise MismatchedShardError(
                    reader.path, "all", f"meta.{key}", f"{got.get(key, '<absent>')!r}, but "
                    f"{against} says {want.get(key, '<absent>')!r}: a shard of another data "
                    "set? Move it away or regenerate the data set"
                )  # fmt: skip
            name = os.path.basename(reader.path)
            if whole and name in listed and listed[name] != len(reader):
                raise IncompleteDatasetError(
                    reader.path, "all", "num_records", f"{len(reader)} scenes, the manifest "
                    f"says {listed[name]}; regenerate the data set"
                )  # fmt: skip
            for scene in reader.scene_ids:
                other = seen.setdefault(int(scene), reader.path)
                if other != reader.path:
                    raise MismatchedShardError(
                        reader.path, int(scene), "scene_id", f"repeats a scene of {other}: "
                        "a copied shard or one of another data set? Move it away"
                    )  # fmt: skip
            if len(set(reader.scene_ids)) != len(reader.scene_ids):
                raise MismatchedShardError(reader.path, "all", "scene_ids", "repeated ids "
                                           "within the shard")  # fmt: skip
            total += len(reader)
        legacy = whole and man is not None and not listed and not self.skipped
        if legacy and entry.get("scenes") not in (None, total):
            raise IncompleteDatasetError(
                os.path.dirname(self.readers[0].path), "all", "-", f"{total} scenes, the "
                f"manifest says {entry.get('scenes')}; regenerate the data set"
            )  # fmt: skip

    def _meta(self) -> dict:
        if self.manifest is not None:
            man = self.manifest
            return {"world": man.get("world", {}), "seed": man.get("seed"), "split": self.split,
                    "bev_channels": man.get("bev_channels")}  # fmt: skip
        return dict(self.readers[0].meta) if self.readers else {}

    def _sizes(self) -> tuple[int | None, int | None, int | None]:
        """(BEV pixels per side, BEV channels, VLM width) every record must have."""
        world = self.meta.get("world") if isinstance(self.meta.get("world"), dict) else {}
        size = (world.get("bev") or {}).get("size")
        channels = self.meta.get("bev_channels")
        channels = len(channels) if isinstance(channels, list) else None
        dim = world.get("vlm_dim")
        if (size is None or channels is None or dim is None) and self.readers:
            # Shards without meta (hand-written): the first readable record sets the sizes.
            for reader in self.readers:
                if len(reader) and not reader.truncated:
                    try:
                        rec = reader.read(0, validate=False)
                    except DataError:
                        continue
                    ch, nb = rec["bev"].shape
                    channels = channels if channels is not None else ch
                    dim = dim if dim is not None else rec["vlm_hidden"].shape[1]
                    if size is None:
                        size = math.isqrt(8 * nb)
                        if math.ceil(size * size / 8) != nb:
                            why = f"{nb} packed bytes are no square raster (no world.bev.size)"
                            raise FieldShapeError(reader.path, reader.scene_ids[0], "bev", why)
                    break
        return size, channels, dim

    def _check_record(self, rec: dict, path: str, scene) -> dict:
        """The record's BEV and VLM sizes are the data set's (shapes the schema leaves free)."""
        if self.bev_size is not None and self.bev_channels is not None:
            want = (self.bev_channels, math.ceil(self.bev_size**2 / 8))
            if tuple(rec["bev"].shape) != want:
                raise FieldShapeError(
                    path, scene, "bev", f"packed shape {tuple(rec['bev'].shape)}, wanted {want}: "
                    f"{self.bev_channels} channels of a {self.bev_size} x {self.bev_size} "
                    "raster, as the data set's meta says"
                )  # fmt: skip
        if self.vlm_dim is not None and rec["vlm_hidden"].shape[-1] != self.vlm_dim:
            raise FieldShapeError(
                path, scene, "vlm_hidden", f"width {rec['vlm_hidden'].shape[-1]}, the data "
                f"set's VLM width (world.vlm_dim) is {self.vlm_dim}"
            )  # fmt: skip
        return rec

    def __len__(self) -> int:
        return int(self.index.shape[0])

    def __getitem__(self, i: int) -> dict:
        r, k = self.index[int(i)]
        return self._read(int(r), int(k))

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

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if not (isinstance(value, (int, np.integer)) and not isinstance(value, bool)):
                raise ValueError(f"PadConfig.{f.name}: {value!r}, wanted an integer >= 1")
            if value < (2 if f.name == "centerline" else 1):
                raise ValueError(f"PadConfig.{f.name}: {value}, wanted >= "
                                 f"{2 if f.name == 'centerline' else 1}")  # fmt: skip


def pad_config(manifest: dict, read_vlm: bool = True) -> PadConfig:
    """The padding of a data set: a packed NAVSIM set's manifest sizes (`navsim.padding`, the
    maxima over all its splits, so every split batches to one shape; VLM length
    `navsim.vlm_length`, the longest VLM state over its splits, or 1 when it holds none or
    read_vlm is False: its `vlm/` group is not read), else the defaults (the synthetic
    world's sizes)."""
    nav = manifest.get("navsim")
    if isinstance(nav, dict) and isinstance(nav.get("padding"), dict):
        length = int(nav.get("vlm_length", 0)) if read_vlm else 0
        return PadConfig(**nav["padding"], vlm_length=max(1, length))
    return PadConfig()


def dataset_padding(path: str | list[str], read_vlm: bool = True) -> PadConfig:
    """`pad_config` of the data set holding `path` (a split folder or shard files: the
    manifest is in the folder above), or the defaults when there is no manifest there."""
    first = pathlib.Path(path[0] if isinstance(path, (list, tuple)) and path else str(path))
    folder = first.parent if first.suffix else first
    for root in (folder.parent, folder):
        manifest = root / MANIFEST
        if manifest.is_file():
            try:
                return pad_config(json.loads(manifest.read_text()), read_vlm)
            except (OSError, ValueError):
                return PadConfig()  # read_manifest names a broken manifest where it matters
    return PadConfig()


def _fit(name: str, n: int, cap: int, scene) -> None:
    if n > cap:
        raise FieldShapeError("<batch>", scene, name, f"{n} entries exceed the padding size "
                              f"{cap}; raise PadConfig")  # fmt: skip


def pad_scene(rec: dict, pad: PadConfig, bev_size: int, vlm_dim: int | None = None,
              mask_vlm_pad: bool = False) -> dict:  # fmt: skip
    """One stored scene -> fixed-shape arrays with masks (the keys of `batch_spec`).

    bev_size: pixels per side of the stored raster; the packed BEV must hold exactly that
    many bits per channel (rounded up to bytes). vlm_dim: the VLM width, if it must match.
    vlm_mask (L_pad,) bool is True on the scene's L stored rows; mask_vlm_pad also sets its
    first `vlm_pad_rows` rows False (a record of the `vlm/` group; the tokenizer's left pad).
    A record with `images` (V, H, W, 3) float32 (`SceneSource` with cameras) passes them on.
    """
    scene = int(rec["scene_id"])
    nb = rec["bev"].shape[-1]
    if nb != math.ceil(bev_size * bev_size / 8):
        raise FieldShapeError("<scene>", scene, "bev", f"{nb} packed bytes per channel, a "
                              f"{bev_size} x {bev_size} raster has "
                              f"{math.ceil(bev_size * bev_size / 8)}")  # fmt: skip
    if vlm_dim is not None and rec["vlm_hidden"].shape[-1] != vlm_dim:
        raise FieldShapeError("<scene>", scene, "vlm_hidden", f"width "
                              f"{rec['vlm_hidden'].shape[-1]}, wanted {vlm_dim}")  # fmt: skip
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
    vlm_mask = np.arange(pad.vlm_length) < n_l
    if mask_vlm_pad and "vlm_pad_rows" in rec:
        vlm_mask &= np.arange(pad.vlm_length) >= int(rec["vlm_pad_rows"])
    images = {"images": np.asarray(rec["images"], np.float32)} if "images" in rec else {}
    bev = np.unpackbits(rec["bev"], axis=-1, count=bev_size * bev_size)
    bev = bev.reshape(-1, bev_size, bev_size).astype(np.float32)

    return {
        "scene_id": np.int64(scene),
        "scene_type": np.int32(rec["scene_type"]),
        "command": np.int32(rec["command"]),
        "bev": bev,
        "ego_status": rec["ego_status"].astype(np.float32),
        "vlm_hidden": vlm,
        "vlm_mask": vlm_mask,
        "vlm_length": np.int32(n_l),
        "expert": rec["expert"].astype(np.float32),
        "expert_long": rec["expert_long"].astype(np.float32),
        "expert_blind": rec["expert_blind"].astype(np.float32),
        "reference": rec["reference"].astype(np.float32),
        "traffic_light": np.int32(rec["traffic_light"]),
        "route_exit": np.int32(rec["route_exit"]),
        "stop_distance": np.float32(rec["stop_distance"]),
        "hazard": np.bool_(rec["hazard"]),
        "hazard_distance": np.float32(rec["hazard_distance"]),
        "decision_distance": np.float32(rec["decision_distance"]),
        "twin_id": np.int32(rec["twin_id"]),
        "twin_fact": np.int32(rec["twin_fact"]),
        "twin_side": np.int32(rec["twin_side"]),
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
        **_navsim_extras(rec, pad, n_poly),
        **images,
    }


def _navsim_extras(rec: dict, pad: PadConfig, n_poly: int) -> dict:
    """The `navsim` field group of a record, padded (absent for synthetic-world records):
    token (16,) uint8, timestamp_us int64, polygon_object (P,) int32 (-1 for padding rings),
    reference_states (41, 11) and ego_history (4, 11) float32."""
    if "polygon_object" not in rec:
        return {}
    obj = np.full(pad.polygons, -1, np.int32)
    obj[:n_poly] = rec["polygon_object"]
    return {
        "token": np.asarray(rec["token"], np.uint8),
        "timestamp_us": np.int64(rec["timestamp_us"]),
        "polygon_object": obj,
        "reference_states": rec["reference_states"].astype(np.float32),
        "ego_history": rec["ego_history"].astype(np.float32),
    }


def batch_spec(batch_size: int, pad: PadConfig, bev_channels: int, bev_size: int, vlm_dim: int,
               cameras: tuple[int, int] | None = None):  # fmt: skip
    """{key: (shape, dtype)} of a batch from `make_iterator` (cameras (H, W): with `images`
    (B, 4, H, W, 3) float32, `SceneInputs.cameras`)."""
    b, p, a, t = batch_size, pad.polygons, pad.agents, NUM_OBSERVATION_STEPS
    images = {} if cameras is None else {
        "images": ((b, len(CAMERA_VIEWS), *cameras, 3), np.float32)}  # fmt: skip
    return {
        **images,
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
        "expert_blind": ((b, 8, 3), np.float32),
        "reference": ((b, 8, 3), np.float32),
        "traffic_light": ((b,), np.int32),
        "route_exit": ((b,), np.int32),
        "stop_distance": ((b,), np.float32),
        "hazard": ((b,), np.bool_),
        "hazard_distance": ((b,), np.float32),
        "decision_distance": ((b,), np.float32),
        "twin_id": ((b,), np.int32),
        "twin_fact": ((b,), np.int32),
        "twin_side": ((b,), np.int32),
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
    def __init__(self, pad: PadConfig, bev_size: int, vlm_dim: int | None,
                 mask_vlm_pad: bool = False):  # fmt: skip
        self.pad, self.bev_size, self.vlm_dim = pad, bev_size, vlm_dim
        self.mask_vlm_pad = mask_vlm_pad

    def map(self, element):
        return pad_scene(element, self.pad, self.bev_size, self.vlm_dim, self.mask_vlm_pad)


def _positive_int(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= 1


class _WithholdVLM(grain.transforms.Map):
    """The scene with no VLM states: every token masked (vlm_mask False, vlm_length 0) and
    zeroed, so that a model reading them gets nothing from them (the BEV-only ablation of a
    VLM-reading model: same network, same shapes, the VLM input removed)."""

    def map(self, element):
        out = dict(element)
        out["vlm_hidden"] = np.zeros_like(element["vlm_hidden"])
        out["vlm_mask"] = np.zeros_like(element["vlm_mask"])
        out["vlm_length"] = np.zeros_like(element["vlm_length"])
        return out


def make_dataset(
    path: str | list[str],
    batch_size: int,
    pad: PadConfig | None = None,
    seed: int = 0,
    shuffle: bool = True,
    num_epochs: int | None = None,
    shard_index: int = 0,
    shard_count: int = 1,
    drop_remainder: bool = True,
    on_bad_scene: BadScene = "raise",
    check: bool = True,
    withhold_vlm: bool = False,
    inputs: SceneInputs | None = None,
) -> grain.MapDataset:
    """grain pipeline: source -> seeded shuffle (reshuffled every epoch) -> repeat ->
    per-process slice -> pad -> batch.

    shard_index / shard_count: this process takes positions shard_index, shard_index + count,
    ... of the one global shuffled stream (use jax.process_index() / jax.process_count() for
    multi-host), with batch_size the per-process batch. Why slice after the shuffle: then
    global batch i (the processes' batches i together) holds the same scenes as batch i of a
    1-process run with batch_size x count, whatever the process count. num_epochs None repeats
    forever. on_bad_scene / check: see `SceneSource`; the source is `dataset.scene_source`.
    withhold_vlm: give every scene without its VLM states (`_WithholdVLM`).
    pad: None pads to the data set's own sizes (`dataset_padding`: a packed NAVSIM set's
    manifest, else the synthetic world's defaults).
    inputs: the shard groups to read (`SceneInputs`: VLM states, cameras; None: the set's
    VLM states, no cameras).
    Raises ValueError when a finite number of epochs gives no full batch (drop_remainder).
    """
    if not _positive_int(batch_size):
        raise ValueError(f"make_dataset: batch_size {batch_size!r}, wanted an integer >= 1")
    if num_epochs is not None and not _positive_int(num_epochs):
        raise ValueError(f"make_dataset: num_epochs {num_epochs!r}, wanted None or >= 1")
    if not _positive_int(shard_count):
        raise ValueError(f"make_dataset: shard_count {shard_count!r}, wanted >= 1")
    if not 0 <= shard_index < shard_count:
        raise ValueError(f"make_dataset: shard_index {shard_index} not in [0, {shard_count})")
    source = SceneSource(path, on_bad_scene=on_bad_scene, check=check, inputs=inputs)
    if pad is None:
        groups = (source.manifest or {}).get("shard_groups") or []
        pad = dataset_padding(path, read_vlm="vlm" in source.groups or "vlm" not in groups)
    if not isinstance(pad, PadConfig):
        raise TypeError(f"make_dataset: pad must be a PadConfig, got {type(pad).__name__}")
    if len(source) == 0:
        raise IncompleteDatasetError(str(path), "-", "-", "no scenes to read"
                                     + (" (all skipped)" if source.skipped else ""))  # fmt: skip
    if num_epochs is not None and drop_remainder:
        per_process = len(source) * num_epochs // shard_count
        if per_process < batch_size:
            raise ValueError(
                f"make_dataset: {path} has {len(source)} scenes; {num_epochs} epoch(s) over "
                f"{shard_count} process(es) give {per_process} per process, less than one "
                f"batch of {batch_size} (drop_remainder): lower the batch size or add scenes"
            )
    ds = grain.MapDataset.source(source)
    if shuffle:
        ds = ds.shuffle(seed=seed)
    if num_epochs != 1:
        ds = ds.repeat(num_epochs)
    if shard_count > 1:
        ds = ds[shard_index::shard_count]
    ds = ds.map(_Pad(pad, source.bev_size or 64, source.vlm_dim, source.inputs.mask_vlm_pad))
    if withhold_vlm:
        ds = ds.map(_WithholdVLM())
    ds = ds.batch(batch_size, drop_remainder=drop_remainder)
    ds.scene_source = source
    return ds


def make_iterator(
    path: str | list[str],
    batch_size: int,
    num_threads: int = 0,
    on_bad_scene: BadScene = "raise",
    check: bool = True,
    **kw,
) -> grain.DatasetIterator:
    """Iterator over batches of `make_dataset`; it has get_state() / set_state(state).

    num_threads > 0 reads and pads scenes in that many background threads (grain
    ReadOptions) with a prefetch buffer of 2 batches; 0 reads each batch in the thread that
    calls `next` (the training loop's `DevicePrefetch` thread, for one). The state stays
    checkpointable either way, in the same format.
    on_bad_scene "skip" leaves out scenes that fail decoding or validation; the iterator's
    `skipped_scenes` (messages naming file and scene) and `num_skipped_scenes` report them.
    check: validate every scene read (schema, finiteness, BEV size, VLM width).
    """
    if not isinstance(num_threads, (int, np.integer)) or num_threads < 0:
        raise ValueError(f"make_iterator: num_threads {num_threads!r}, wanted an integer >= 0")
    ds = make_dataset(path, batch_size, on_bad_scene=on_bad_scene, check=check, **kw)
    source = ds.scene_source
    # Never grain's defaults (`iter(ds)`: 16 threads, 500 batches ahead): on a 2-core host
    # they read a whole stage's batches at its start, and their GIL traffic made the
    # set-up and tracing of the first train step take 14 s instead of 4.5 s.
    opts = grain.ReadOptions(num_threads=num_threads, prefetch_buffer_size=2 if num_threads else 0)
    it = iter(ds.to_iter_dataset(opts))
    it.scene_source = source
    it.skipped_scenes = list(source.skipped)
    it.num_skipped_scenes = source.num_skipped
    return it


def _concrete(value) -> bool:
    """Values readable on this host: not a tracer, not an array spread over processes."""
    if isinstance(value, jax.core.Tracer):
        return False
    return not isinstance(value, jax.Array) or value.is_fully_addressable


@functools.cache
def _pdm_hints() -> dict:
    """(dtype names, dims) of every PDMScene field, from its jaxtyping annotations."""
    hints = typing.get_type_hints(PDMScene)
    out = {}
    for f in dataclasses.fields(PDMScene):
        hint = hints.get(f.name)
        dtypes, dims = getattr(hint, "dtypes", None), getattr(hint, "dim_str", None)
        if dtypes is not None and dims is not None:
            out[f.name] = (tuple(dtypes), dims.split())
    return out


def _check_pdm_inputs(values: dict) -> None:
    """Dtype, rank, named sizes and leading batch dims of the PDMScene fields agree; floats
    are finite (only for concrete arrays: under jit the values are not known)."""
    bound: dict[str, tuple[int, str]] = {}
    batch: tuple[int, ...] | None = None
    for name, (dtypes, dims) in _pdm_hints().items():
        if name not in values:
            continue
        value = values[name]
        if value is None:
            continue
        dtype = np.dtype(value.dtype if hasattr(value, "dtype") else np.asarray(value).dtype)
        if dtype.name not in dtypes:
            raise ValueError(f"to_pdm_scene: field {name!r} has dtype {dtype.name}, wanted "
                             f"one of {', '.join(dtypes)}")  # fmt: skip
        shape = tuple(np.shape(value))
        named = [d for d in dims if d != "..." and not d.startswith("*")]
        variadic = len(named) != len(dims)
        if len(shape) < len(named) or (not variadic and len(shape) != len(named)):
            raise ValueError(f"to_pdm_scene: field {name!r} has shape {shape}, wanted "
                             f"({' '.join(dims)})")  # fmt: skip
        tail = shape[len(shape) - len(named) :]
        for dim, size in zip(named, tail):
            dim = dim.lstrip("#")
            if dim.isdigit() and int(dim) != size:
                raise ValueError(f"to_pdm_scene: field {name!r} has shape {shape}, wanted "
                                 f"({' '.join(dims)}): dimension {dim} is {size}")  # fmt: skip
            if not dim.isdigit() and dim != "_":
                size0, first = bound.setdefault(dim, (size, name))
                if size0 != size:
                    raise ValueError(f"to_pdm_scene: field {name!r} has {dim} = {size}, field "
                                     f"{first!r} has {dim} = {size0}")  # fmt: skip
        if variadic:
            lead = shape[: len(shape) - len(named)]
            try:
                batch = lead if batch is None else tuple(np.broadcast_shapes(batch, lead))
            except ValueError:
                raise ValueError(f"to_pdm_scene: field {name!r} has batch dims {lead}, the "
                                 f"fields before it {batch}") from None  # fmt: skip
        if dtype.kind == "f" or dtype.name == "bfloat16":
            if not _concrete(value):
                continue
            arr = np.asarray(value, np.float32)
            bad = ~np.isfinite(arr)
            if bad.any():
                first_bad = tuple(int(i) for i in np.argwhere(bad)[0])
                raise NonFiniteError("<batch>", "-", name, f"{int(bad.sum())} non-finite "
                                     f"values, first at index {first_bad}")  # fmt: skip


def _required(field: dataclasses.Field) -> bool:
    return field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING


def to_pdm_scene(batch: dict, check: bool = True) -> PDMScene:
    """The PDM score's `PDMScene` from a batch (or one padded scene).

    check (default on): every field is present, with the annotated dtype and shape, sizes
    and batch dims agreeing across fields, floats finite and masks prefixes (values only
    outside jit); errors name the field. check=False skips all but the presence check.
    """
    # Fields with a default (optional extras of the score) are passed on only when present.
    required = [f.name for f in dataclasses.fields(PDMScene) if _required(f)]
    names = required + [
        f.name for f in dataclasses.fields(PDMScene) if not _required(f) and f.name in batch
    ]
    missing = [n for n in required if n not in batch]
    if missing:
        raise ValueError(f"to_pdm_scene: the batch lacks {', '.join(missing)} (PDMScene "
                         "fields; build batches with cfjax.data.pad_scene or "
                         "make_iterator)")  # fmt: skip
    values = {n: batch[n] for n in names}
    if not check:
        return PDMScene(**values)
    _check_pdm_inputs(values)
    scene = PDMScene(**values)
    if all(_concrete(v) for v in values.values()):
        scene.validate()
    return scene
