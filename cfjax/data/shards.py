"""Shard files: many scene records in one file, each readable on its own.

Layout (little endian):
    magic  b"CFJXSHRD"                          8 bytes
    header length n, header CRC32               uint64, uint32
    header                                       n bytes of UTF-8 JSON: format, schema_version,
                                                 fields [{name, dtype, ndim}], num_records,
                                                 record_offsets, record_sizes, file_size, meta
    records                                      one after another

A record is a table then the payloads in field order:
    table CRC32                                  uint32 over the table rows
    per field: 4 x int64 dims (-1 padded; dims[0] = -1 marks a missing field), uint32 CRC32
    payload bytes (C order, the header's dtype)

Why this and not npz / array_record: random access to any scene (grain's global shuffle
reads scenes in any order) with one pread per scene; a CRC per field, so a corrupted byte is
reported with its file, scene and field; truncation is detected from the header before any
read; decoding is a zero-copy `np.frombuffer` per field; no dependency beyond numpy.
"""

from __future__ import annotations

import json
import os
import struct
import zlib

import numpy as np

from cfjax.data.schema import (
    ALL_FIELDS,
    FIELDS,
    GROUPS,
    SCHEMA_VERSION,
    SHARD_FORMAT,
    CorruptShardError,
    MissingFieldError,
    SchemaVersionError,
    np_dtype,
    validate_record,
)

MAGIC = b"CFJXSHRD"


def group_fields(groups=(), core: bool = True) -> tuple:
    """`FIELDS` (core False: `scene_id` alone), then the fields of each group
    (`cfjax.data.schema.GROUPS`), each once."""
    unknown = [g for g in groups if g not in GROUPS]
    if unknown:
        raise KeyError(f"unknown field groups {unknown}; this cfjax knows {sorted(GROUPS)}")
    out = list(FIELDS) if core else [ALL_FIELDS["scene_id"]]
    for g in groups:
        out.extend(f for f in GROUPS[g] if f not in out)  # `token` is in several groups
    return tuple(out)


_MAX_DIMS = 4
_ROW = struct.Struct("<4qI")


def _encode(record: dict, names: list[str]) -> bytes:
    rows, payloads = [], []
    for name in names:
        if name not in record:
            rows.append(_ROW.pack(-1, -1, -1, -1, 0))
            continue
        arr = np.ascontiguousarray(record[name], dtype=ALL_FIELDS[name].np_dtype)
        if arr.ndim > _MAX_DIMS:
            raise ValueError(f"field {name!r}: {arr.ndim} dims, at most {_MAX_DIMS}")
        data = arr.tobytes()
        dims = list(arr.shape) + [-1] * (_MAX_DIMS - arr.ndim)
        if arr.ndim == 0:
            dims[0] = -2  # scalar
        rows.append(_ROW.pack(*dims, zlib.crc32(data)))
        payloads.append(data)
    table = b"".join(rows)
    return struct.pack("<I", zlib.crc32(table)) + table + b"".join(payloads)


def write_shard(
    path: str, records: list[dict], meta: dict | None = None, validate: bool = True,
    groups: tuple[str, ...] = (), core: bool = True,
) -> None:  # fmt: skip
    """Write records to `path` atomically (tmp + rename).

    validate: check every record against the schema first (the default; False exists to
    write deliberately bad files for tests of the reader).
    groups: field groups (`cfjax.data.schema.GROUPS`) every record carries beside `FIELDS`;
    listed in the header (a shard without groups has no "groups" entry, as before).
    core: False writes a shard of a shard group (`cfjax.data.schema.SHARD_GROUPS`): its
    records hold `scene_id` and the groups' fields only, and the header says "core": false
    (a core shard has no "core" entry, so its bytes are as before).
    """
    all_fields = group_fields(groups, core)
    names = [f.name for f in all_fields]
    if validate:
        for i, r in enumerate(records):
            validate_record(r, path, int(r.get("scene_id", i)), groups, core)
    blobs = [_encode(r, names) for r in records]
    fields = [{"name": f.name, "dtype": f.dtype, "ndim": len(f.shape)} for f in all_fields]

    def header_bytes(start: int) -> bytes:
        offsets = np.concatenate([[0], np.cumsum([len(b) for b in blobs])])[:-1] + start
        header = {
            "format": SHARD_FORMAT,
            "schema_version": SCHEMA_VERSION,
            "fields": fields,
            "num_records": len(blobs),
            "scene_ids": [int(r["scene_id"]) for r in records],
            "record_offsets": [int(o) for o in offsets],
            "record_sizes": [len(b) for b in blobs],
            "file_size": int(start + sum(len(b) for b in blobs)),
            "meta": meta or {},
        }
        if groups:
            header["groups"] = list(groups)
        if not core:
            header["core"] = False
        return json.dumps(header, sort_keys=True).encode()

    # The header holds absolute offsets, which depend on its own length: iterate to a fixpoint.
    start = 0
    for _ in range(5):
        head = header_bytes(start)
        new_start = len(MAGIC) + 12 + len(head)
        if new_start == start:
            break
        start = new_start
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "wb") as fh:
        fh.write(MAGIC)
        fh.write(struct.pack("<QI", len(head), zlib.crc32(head)))
        fh.write(head)
        for b in blobs:
            fh.write(b)
    os.replace(tmp, path)


class ShardReader:
    """Random access to the records of one shard file (safe to pickle: the file descriptor
    is opened lazily in each process)."""

    def __init__(self, path: str):
        self.path = str(path)
        self._fd = None
        size = os.path.getsize(self.path)
        with open(self.path, "rb") as fh:
            prefix = fh.read(len(MAGIC) + 12)
            if len(prefix) < len(MAGIC) + 12 or prefix[: len(MAGIC)] != MAGIC:
                raise CorruptShardError(self.path, "-", "header", "not a cfjax shard (bad magic "
                                        "or file shorter than the prefix)")  # fmt: skip
            n, crc = struct.unpack("<QI", prefix[len(MAGIC) :])
            head = fh.read(n)
        if len(head) != n or zlib.crc32(head) != crc:
            raise CorruptShardError(self.path, "-", "header", "header truncated or corrupted")
        header = json.loads(head)
        if header.get("format") != SHARD_FORMAT:
            raise CorruptShardError(self.path, "-", "header", f"format {header.get('format')!r}")
        groups = header.get("groups", [])
        if header.get("schema_version") != SCHEMA_VERSION:
            again = ("repack it (python -m cfjax.data.navsim pack STAGING OUT)" if "navsim"
                     in groups or "navsim" in (header.get("meta") or {}) else "regenerate the "
                     "data set (python -m cfjax.world.generate --out DIR --overwrite ...) or "
                     "convert it again")  # fmt: skip
            raise SchemaVersionError(
                self.path,
                "-",
                "schema_version",
                f"shard has schema v{header.get('schema_version')}, this cfjax reads "
                f"v{SCHEMA_VERSION}; {again}",
            )
        unknown = [g for g in groups if g not in GROUPS]
        if unknown:
            why = f"field groups {unknown} are unknown to this cfjax (it knows {sorted(GROUPS)})"
            raise SchemaVersionError(self.path, "-", "groups", why)
        self.header = header
        self.groups = tuple(groups)
        #  False: a shard of a shard group (scene_id and the group's fields, no core fields).
        self.core = header.get("core", True) is not False
        self.meta = header["meta"]
        self.fields = header["fields"]
        self._required = {f.name for f in group_fields(self.groups, self.core)}
        present = {f["name"] for f in self.fields}
        for f in group_fields(self.groups, self.core):
            if f.name not in present:
                raise MissingFieldError(self.path, "all", f.name, "not in the shard's fields")
        self.scene_ids = list(header["scene_ids"])
        self.offsets = np.asarray(header["record_offsets"], np.int64)
        self.sizes = np.asarray(header["record_sizes"], np.int64)
        self.file_size = size
        #  Records that end past the end of the file (a truncated copy).
        self.truncated = [i for i in range(len(self)) if self.offsets[i] + self.sizes[i] > size]

    def __len__(self) -> int:
        return int(self.header["num_records"])

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_fd"] = None
        return state

    def _read(self, i: int) -> bytes:
        if self._fd is None:
            self._fd = os.open(self.path, os.O_RDONLY)
        return os.pread(self._fd, int(self.sizes[i]), int(self.offsets[i]))

    def check_size(self) -> None:
        """Raise CorruptShardError if the file is shorter than its header says."""
        if self.truncated:
            i = self.truncated[0]
            raise CorruptShardError(
                self.path, self.scene_ids[i], "-",
                f"file truncated: {self.file_size} bytes, header says {self.header['file_size']}"
                f"; {len(self.truncated)} of {len(self)} scenes cut off",
            )  # fmt: skip

    def read(self, i: int, validate: bool = True) -> dict:
        """Record i as a dict of numpy arrays (views into one bytes buffer, read-only)."""
        scene = self.scene_ids[i]
        if i in self.truncated:
            raise CorruptShardError(self.path, scene, "-", "record lies past the end of the "
                                    f"file ({self.file_size} bytes): truncated shard")  # fmt: skip
        buf = self._read(i)
        n_f = len(self.fields)
        table_len = 4 + n_f * _ROW.size
        if len(buf) < table_len:
            raise CorruptShardError(self.path, scene, "-", "record shorter than its table")
        (crc,) = struct.unpack_from("<I", buf, 0)
        if zlib.crc32(buf[4:table_len]) != crc:
            raise CorruptShardError(self.path, scene, "-", "record table checksum mismatch")
        out = {}
        pos = table_len
        for k, f in enumerate(self.fields):
            *dims, fcrc = _ROW.unpack_from(buf, 4 + k * _ROW.size)
            name = f["name"]
            if dims[0] == -1:
                if name in self._required:
                    raise MissingFieldError(self.path, scene, name, "absent in this record")
                continue
            shape = () if dims[0] == -2 else tuple(d for d in dims[: f["ndim"]])
            dtype = np_dtype(f["dtype"])
            nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
            data = buf[pos : pos + nbytes]
            pos += nbytes
            if len(data) != nbytes or zlib.crc32(data) != fcrc:
                raise CorruptShardError(self.path, scene, name, "payload checksum mismatch "
                                        "(corrupted bytes)")  # fmt: skip
            out[name] = np.frombuffer(data, dtype).reshape(shape)
        if validate:
            validate_record(out, self.path, scene, self.groups, self.core)
        return out
