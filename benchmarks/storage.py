"""Storage format benchmark: cfjax `.cfs` shards against ArrayRecord, on NAVSIM-shaped scenes.

    python benchmarks/storage.py                         # 24 scenes per group, full sizes
    python benchmarks/storage.py --scenes 4 --small      # the quick test's size

Three record groups, as a NAVSIM export splits them (joined by record index, checked by token):
- core: every schema-v1 field at real-map sizes (hundreds of polygon rings, ~100 agents over
  51 steps, a 1000-point centreline), no VLM rows;
- vlm:  a (2800, 1536) bf16 block (8.6 MB) of LLM-like hidden states: per-channel scales,
  a few large-activation channels and a leading run of identical left-pad rows;
- cam:  four JPEGs of smooth multi-scale noise plus sensor grain at 1920 x 1080, quality 90
  (0.6-1.2 MB each), with intrinsics and extrinsics.

Formats:
- cfs:        `cfjax.data.shards` (one pread per scene, CRC32 per field, uncompressed);
- ar_zstd3:   ArrayRecord, group_size 1, its default zstd level 3; records are msgpack maps
  {field: (dtype, shape, bytes)};
- ar_raw:     the same, uncompressed.

Per group and format it measures the bytes per scene, the write time, and the random-access
read rate through grain (`MapDataset.source(...).shuffle(...).map(decode)`, one thread):
cold (the files' pages dropped with posix_fadvise) and warm (page cache). A read decodes every
field into numpy arrays; JPEG decoding is left out (the same for every format). Then it flips
one byte at fixed fractions of each file (and truncates a copy) and records what error each
reader raises and whether the message names the file, the scene and the field.

Writes benchmarks/results/storage.json with the git commit, the load average before and after,
and a 2048^3 float32 matmul timed in the same run.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import platform
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from unittest import mock

import grain
import ml_dtypes
import msgpack
import numpy as np
import tyro
from array_record.python import array_record_module as ar
from array_record.python.array_record_data_source import ArrayRecordDataSource

from cfjax.data import schema, shards

FORMATS = ("cfs", "ar_zstd3", "ar_raw")
AR_OPTIONS = {"ar_zstd3": "group_size:1,zstd:3", "ar_raw": "group_size:1,uncompressed"}
FLIP_FRACTIONS = (0.0005, 0.25, 0.5, 0.75, 0.9995)


@dataclasses.dataclass
class Args:
    scenes: int = 24
    """scenes per group"""
    shard_size: int = 8
    """scenes per shard file"""
    small: bool = False
    """reduced record sizes (VLM 280 x 1536, 480 x 270 JPEGs, 30 rings) for a quick test"""
    repeats: int = 3
    """timed passes per measurement (median reported), after one warm-up pass"""
    out: Path = Path("benchmarks/results/storage.json")
    workdir: Path | None = None
    """where the shard files go (default: a temporary folder, removed afterwards)"""


# ---------------------------------------------------------------------------------------------
# Records


def _token(i: int) -> np.ndarray:
    return np.frombuffer(f"{i:016x}".encode(), np.uint8).copy()


def core_record(rng: np.random.Generator, i: int, small: bool) -> dict:
    """Every schema-v1 field at NAVSIM map sizes (P rings, A agents, C centreline points)."""
    p, a, c, nl = (30, 10, 200, 20) if small else (320, 100, 1000, 200)
    nv = rng.integers(8, 160, p).astype(np.int32)  # lane polygons carry many vertices
    ang = [np.sort(rng.uniform(0, 2 * np.pi, n)) for n in nv]
    centres = rng.uniform(-150, 150, (p, 2))
    ring = [
        centres[k] + rng.uniform(3, 40) * np.stack([np.cos(t), np.sin(t)], -1)
        for k, t in enumerate(ang)
    ]
    lane_n = rng.integers(20, 100, nl).astype(np.int32)
    f32 = np.float32
    rec = {
        "scene_id": np.int64(i),
        "scene_type": np.int8(5),
        "command": np.int8(1),
        "attempts": np.int16(0),
        "ego_status": rng.normal(size=11).astype(f32),
        "initial_state": rng.normal(size=11).astype(f32),
        "expert": rng.normal(size=(8, 3)).astype(f32),
        "expert_long": rng.normal(size=(8, 3)).astype(f32),
        "reference": rng.normal(size=(8, 3)).astype(f32),
        "reference_candidates": rng.normal(size=(1, 8, 3)).astype(f32),
        "bev": np.packbits(rng.random((8, 64 * 64)) < 0.2, axis=-1),
        "polygon_vertices": np.concatenate(ring).astype(f32),
        "polygon_num_vertices": nv,
        "polygon_layer": rng.choice(np.array([0, 1, 11, 15, 17], np.int8), p),
        "polygon_on_route": rng.random(p) < 0.2,
        "lane_points": rng.uniform(-150, 150, (int(lane_n.sum()), 2)).astype(f32),
        "lane_num_points": lane_n,
        "centerline": np.cumsum(rng.normal(size=(c, 3)), 0).astype(f32),
        "agent_box": rng.normal(size=(a, 51, 5)).astype(f32),
        "agent_velocity": rng.normal(size=(a, 51, 2)).astype(f32),
        "agent_present": rng.random((a, 51)) < 0.9,
        "agent_history_box": rng.normal(size=(a, 4, 5)).astype(f32),
        "agent_history_present": rng.random((a, 4)) < 0.9,
        "agent_type": rng.integers(0, 7, a).astype(np.int8),
        "agent_is_dynamic": rng.random(a) < 0.5,
        "agent_id": np.arange(a, dtype=np.int32),
        "traffic_light": np.int8(0),
        "closed_exit": np.int8(-1),
        "construction": np.bool_(False),
        "lead_braking": np.bool_(False),
        "lane_change": np.int8(0),
        "speed_limit": f32(13.9),
        "caption": np.frombuffer(b"go straight, no lead car, green light" * 4, np.uint8).copy(),
        "vlm_hidden": np.zeros((0, 1536), ml_dtypes.bfloat16),
    }
    return _fill_schema(rec)


def _fill_schema(rec: dict) -> dict:
    """Zeros for schema fields this benchmark does not model (sizes of shared symbols are
    taken from the record, other symbols are 0), so the core group is a full schema record."""
    sizes = {}
    for f in schema.FIELDS:
        if f.name in rec:
            for n, spec in zip(np.shape(rec[f.name]), f.shape):
                if isinstance(spec, str):
                    sizes.setdefault(spec, n)
    for f in schema.FIELDS:
        if f.name not in rec:
            shape = tuple(d if isinstance(d, int) else sizes.get(d, 0) for d in f.shape)
            rec[f.name] = np.zeros(shape, f.np_dtype)
    return rec


def vlm_record(rng: np.random.Generator, i: int, small: bool) -> dict:
    """(L, 1536) bf16 LLM-like hidden states with a leading run of identical pad rows."""
    length, width = (280, 1536) if small else (2800, 1536)
    scale = rng.lognormal(0.0, 0.5, width).astype(np.float32)
    scale[rng.choice(width, 4, replace=False)] *= 50.0  # large-activation channels
    h = rng.standard_normal((length, width), np.float32) * scale
    pad = int(rng.integers(length // 20, length // 6))
    h[:pad] = h[0]
    return {
        "scene_id": np.int64(i),
        "token": _token(i),
        "vlm_hidden": h.astype(ml_dtypes.bfloat16),
    }


def jpeg_pool(rng: np.random.Generator, n: int, small: bool) -> list[bytes]:
    """n camera-like JPEGs: multi-scale smooth noise + per-image sensor grain, quality 90."""
    from PIL import Image

    w, h = (480, 270) if small else (1920, 1080)
    out = []
    for k in range(n):
        img = np.zeros((h, w, 3), np.float32)
        for step, amp in ((4, 12.0), (8, 60.0), (32, 30.0), (128, 20.0)):
            coarse = rng.standard_normal((h // step + 2, w // step + 2, 3)).astype(np.float32)
            up = [
                np.asarray(Image.fromarray(coarse[..., ch]).resize((w + 2 * step, h + 2 * step),
                           Image.BICUBIC))[:h, :w]
                for ch in range(3)
            ]  # fmt: skip
            img += amp * np.stack(up, -1)
        img += rng.standard_normal((h, w, 3)).astype(np.float32) * (2.0 + 14.0 * k / max(n - 1, 1))
        buf = io.BytesIO()
        Image.fromarray(np.clip(img + 128, 0, 255).astype(np.uint8)).save(buf, "JPEG", quality=90)
        out.append(buf.getvalue())
    return out


def cam_record(rng: np.random.Generator, i: int, pool: list[bytes]) -> dict:
    """Four views [f0, b0, l0, r0]: concatenated JPEG bytes, their sizes and calibrations."""
    views = [pool[(i + k) % len(pool)] for k in range(4)]
    return {
        "scene_id": np.int64(i),
        "token": _token(i),
        "camera_jpeg": np.frombuffer(b"".join(views), np.uint8).copy(),
        "camera_jpeg_size": np.array([len(v) for v in views], np.int32),
        "camera_intrinsics": rng.normal(size=(4, 3, 3)).astype(np.float32),
        "camera_sensor2lidar": rng.normal(size=(4, 4, 4)).astype(np.float32),
    }


GROUP_FIELDS = {
    "core": schema.FIELDS,
    "vlm": (
        schema.FIELD_BY_NAME["scene_id"],
        schema.Field("token", "uint8", (16,), "scene token, ASCII"),
        schema.FIELD_BY_NAME["vlm_hidden"],
    ),
    "cam": (
        schema.FIELD_BY_NAME["scene_id"],
        schema.Field("token", "uint8", (16,), "scene token, ASCII"),
        schema.Field("camera_jpeg", "uint8", ("NJ",), "4 JPEG files, concatenated"),
        schema.Field("camera_jpeg_size", "int32", (4,), "bytes of each JPEG"),
        schema.Field("camera_intrinsics", "float32", (4, 3, 3), "camera matrices"),
        schema.Field("camera_sensor2lidar", "float32", (4, 4, 4), "extrinsics"),
    ),
}


def _group_schema(group: str):
    """The .cfs writer and reader take their field list from module globals; point them at
    a group's fields (the NAVSIM groups vlm / cam are not in schema v1)."""
    fields = GROUP_FIELDS[group]
    return mock.patch.multiple(shards, FIELDS=fields, ALL_FIELDS={f.name: f for f in fields})


# ---------------------------------------------------------------------------------------------
# Formats


def ar_encode(rec: dict) -> bytes:
    return msgpack.packb(
        {k: (np.asarray(v).dtype.str if np.asarray(v).dtype != ml_dtypes.bfloat16 else "bf16",
             list(np.shape(v)), np.ascontiguousarray(v).tobytes()) for k, v in rec.items()}
    )  # fmt: skip


def ar_decode(blob: bytes) -> dict:
    out = {}
    for k, (dt, shape, data) in msgpack.unpackb(blob).items():
        dtype = np.dtype(ml_dtypes.bfloat16) if dt == "bf16" else np.dtype(dt)
        out[k] = np.frombuffer(data, dtype).reshape(shape)
    return out


class CfsSource(grain.sources.RandomAccessDataSource):
    """Records of several .cfs shards in order, read without schema validation (the
    benchmark's vlm / cam groups are not schema-v1 records)."""

    def __init__(self, paths: list[str], group: str):
        self.group = group
        with _group_schema(group):
            self.readers = [shards.ShardReader(p) for p in paths]
        self.starts = np.cumsum([0] + [len(r) for r in self.readers])

    def __len__(self) -> int:
        return int(self.starts[-1])

    def __getitem__(self, i: int) -> dict:
        k = int(np.searchsorted(self.starts, i, side="right") - 1)
        with _group_schema(self.group):
            return self.readers[k].read(int(i - self.starts[k]), validate=False)


def write_group(fmt: str, group: str, records: list[dict], folder: Path, shard: int) -> list[str]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for lo in range(0, len(records), shard):
        part = records[lo : lo + shard]
        if fmt == "cfs":
            path = str(folder / f"shard_{lo // shard:05d}.cfs")
            with _group_schema(group):
                shards.write_shard(path, part, meta={"group": group}, validate=False)
        else:
            path = str(folder / f"shard_{lo // shard:05d}.array_record")
            w = ar.ArrayRecordWriter(path, AR_OPTIONS[fmt])
            for r in part:
                w.write(ar_encode(r))
            w.close()
        paths.append(path)
    return paths


def source_for(fmt: str, group: str, paths: list[str]):
    if fmt == "cfs":
        return CfsSource(paths, group), None
    return ArrayRecordDataSource(paths), ar_decode


def drop_cache(paths: list[str]) -> None:
    for p in paths:
        fd = os.open(p, os.O_RDONLY)
        try:
            os.fsync(fd)
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)


def read_pass(fmt: str, group: str, paths: list[str], seed: int) -> tuple[float, int]:
    """One shuffled pass through grain: (seconds, decoded payload bytes)."""
    src, decode = source_for(fmt, group, paths)
    ds = grain.MapDataset.source(src).shuffle(seed=seed)
    if decode is not None:
        ds = ds.map(decode)
    t0 = time.perf_counter()
    nbytes = sum(sum(v.nbytes for v in rec.values()) for rec in ds)
    dt = time.perf_counter() - t0
    if hasattr(src, "close"):
        src.close()
    return dt, nbytes


def same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(
        np.asarray(a[k]).dtype == np.asarray(b[k]).dtype
        and np.shape(a[k]) == np.shape(b[k])
        and np.ascontiguousarray(a[k]).tobytes() == np.ascontiguousarray(b[k]).tobytes()
        for k in a
    )


# ---------------------------------------------------------------------------------------------
# Corruption


def _names(msg: str, path: str, scene: int, token: str, fields) -> dict:
    return {
        "file": os.path.basename(path) in msg,
        "scene": token in msg or f"scene {scene}" in msg,
        "field": any(f"'{f.name}'" in msg or f'"{f.name}"' in msg for f in fields),
    }


def read_all(fmt: str, group: str, paths: list[str]) -> tuple[list[dict] | None, str, str]:
    """Open and read every record; (records or None, error type, message)."""
    try:
        src, decode = source_for(fmt, group, paths)
        recs = [src[i] for i in range(len(src))]
        if decode is not None:
            recs = [decode(r) for r in recs]
        if hasattr(src, "close"):
            src.close()
        return recs, "", ""
    except Exception as e:  # noqa: BLE001 - the benchmark records any failure mode
        return None, type(e).__name__, str(e)


def corruption(fmt: str, group: str, paths: list[str], want: list[dict], tmp: Path) -> list:
    """Flip one byte at fixed fractions of the first shard, and truncate a copy."""
    path = paths[0]
    size = os.path.getsize(path)
    cases = [("flip", f, int(f * (size - 1))) for f in FLIP_FRACTIONS]
    cases.append(("truncate", 0.6, int(0.6 * size)))
    rows = []
    for kind, frac, pos in cases:
        bad = tmp / f"bad_{fmt}_{group}{Path(path).suffix}"
        shutil.copyfile(path, bad)
        with open(bad, "r+b") as fh:
            if kind == "flip":
                fh.seek(pos)
                b = fh.read(1)
                fh.seek(pos)
                fh.write(bytes([b[0] ^ 0xFF]))
            else:
                fh.truncate(pos)
        recs, err, msg = read_all(fmt, group, [str(bad)])
        # Which scene holds the byte: from the .cfs header, else unknown.
        scene = -1
        if fmt == "cfs":
            with _group_schema(group):
                try:
                    hdr = shards.ShardReader(str(path)).header
                    offs = np.asarray(hdr["record_offsets"])
                    k = int(np.searchsorted(offs, pos, side="right") - 1)
                    scene = int(hdr["scene_ids"][k]) if k >= 0 else -1
                except schema.DataError:
                    pass
        silent = recs is not None and not all(same(a, b) for a, b in zip(recs, want))
        token = f"{scene:016x}" if scene >= 0 else "<none>"
        row = {
            "case": kind,
            "at_fraction": frac,
            "byte": pos,
            "detected": recs is None,
            "silent_corruption": bool(silent),
            "harmless": recs is not None and not silent,
            "error": err,
            "message": msg[:300],
            "names": _names(msg, str(bad), scene, token, GROUP_FIELDS[group]) if msg else {},
        }
        rows.append(row)
        bad.unlink()
    return rows


# ---------------------------------------------------------------------------------------------


def matmul_rate(n: int = 2048, repeats: int = 3) -> float:
    import jax
    import jax.numpy as jnp

    a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
    f = jax.jit(jnp.matmul)
    jax.block_until_ready(f(a, a))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(a, a))
        times.append(time.perf_counter() - t0)
    return 2 * n**3 / float(np.median(times))


def git_commit() -> str:
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()  # fmt: skip
        dirty = subprocess.run(["git", "status", "--porcelain"], capture_output=True,
                               text=True).stdout.strip()  # fmt: skip
        return head + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main(args: Args) -> dict:
    start = time.perf_counter()
    load_before = os.getloadavg()
    rate = matmul_rate()
    rng = np.random.default_rng(0)
    pool = jpeg_pool(rng, 8, args.small)
    make = {
        "core": lambda i: core_record(rng, i, args.small),
        "vlm": lambda i: vlm_record(rng, i, args.small),
        "cam": lambda i: cam_record(rng, i, pool),
    }
    own_tmp = args.workdir is None
    work = Path(tempfile.mkdtemp(prefix="cfjax_storage_")) if own_tmp else args.workdir
    rows, corrupt = [], {}
    try:
        for group, build in make.items():
            records = [build(i) for i in range(args.scenes)]
            payload = sum(v.nbytes for r in records for v in r.values()) / len(records)
            for fmt in FORMATS:
                t0 = time.perf_counter()
                paths = write_group(fmt, group, records, work / fmt / group, args.shard_size)
                write_s = time.perf_counter() - t0
                size = sum(os.path.getsize(p) for p in paths)
                got, err, msg = read_all(fmt, group, paths)
                if got is None or not all(same(a, b) for a, b in zip(got, records)):
                    raise RuntimeError(f"{fmt}/{group}: round trip failed: {err} {msg}")
                read_pass(fmt, group, paths, seed=99)  # warm-up (imports, page cache)
                cold, warm = [], []
                for r in range(args.repeats):
                    drop_cache(paths)
                    cold.append(read_pass(fmt, group, paths, seed=r)[0])
                for r in range(args.repeats):
                    warm.append(read_pass(fmt, group, paths, seed=r)[0])
                n = len(records)
                rows.append({
                    "group": group, "format": fmt, "scenes": n,
                    "payload_bytes_per_scene": payload,
                    "file_bytes_per_scene": size / n,
                    "size_vs_payload": size / n / payload,
                    "write_s_per_scene": write_s / n,
                    "cold_scenes_per_s": n / float(np.median(cold)),
                    "warm_scenes_per_s": n / float(np.median(warm)),
                    "cold_s": cold, "warm_s": warm,
                })  # fmt: skip
                corrupt[f"{fmt}/{group}"] = corruption(fmt, group, paths, records, work)
                for p in paths:
                    os.unlink(p)
    finally:
        if own_tmp:
            shutil.rmtree(work, ignore_errors=True)
    jpeg_sizes = [len(j) for j in pool]
    result = {
        "commit": git_commit(),
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count()},
        "load_average_before": load_before,
        "load_average_after": os.getloadavg(),
        "matmul_2048_f32_flops_per_s": rate,
        "args": {k: str(v) for k, v in dataclasses.asdict(args).items()},
        "jpeg_bytes": jpeg_sizes,
        "rows": rows,
        "corruption": corrupt,
        "total_s": time.perf_counter() - start,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1, default=float))
    print_table(result)
    print(f"wrote {args.out} ({result['total_s']:.0f} s)")
    return result


def print_table(result: dict) -> None:
    print(f"commit {result['commit']}, load {result['load_average_before'][0]:.2f} -> "
          f"{result['load_average_after'][0]:.2f}, matmul "
          f"{result['matmul_2048_f32_flops_per_s'] / 1e9:.1f} GFLOP/s, JPEGs "
          f"{min(result['jpeg_bytes']) / 1e6:.2f}-"
          f"{max(result['jpeg_bytes']) / 1e6:.2f} MB")  # fmt: skip
    print(
        "| group | format | payload MB/scene | file MB/scene | size/payload | write ms/scene "
        "| cold scenes/s | warm scenes/s |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for r in result["rows"]:
        print(f"| {r['group']} | {r['format']} | {r['payload_bytes_per_scene'] / 1e6:.3f} | "
              f"{r['file_bytes_per_scene'] / 1e6:.3f} | {r['size_vs_payload']:.3f} | "
              f"{r['write_s_per_scene'] * 1e3:.1f} | {r['cold_scenes_per_s']:.1f} | "
              f"{r['warm_scenes_per_s']:.1f} |")  # fmt: skip
    print("\n| format/group | case | outcome | error | names file / scene / field |")
    print("|---|---|---|---|---|")
    for key, cases in result["corruption"].items():
        for c in cases:
            names = "/".join("y" if c["names"].get(k) else "n" for k in ("file", "scene", "field"))
            outcome = ("detected" if c["detected"] else "SILENT" if c["silent_corruption"]
                       else "harmless (records intact)")  # fmt: skip
            print(
                f"| {key} | {c['case']}@{c['at_fraction']} | {outcome} | {c['error']} | "
                f"{names if c['message'] else '-'} |"
            )


if __name__ == "__main__":
    main(tyro.cli(Args))
