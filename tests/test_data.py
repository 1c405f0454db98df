"""Shards and the grain loader: round trip, resumable iteration, sharding, bad input."""

from __future__ import annotations

import json
import os
import struct

import numpy as np
import pytest

from cfjax.data import (
    CorruptShardError,
    FieldShapeError,
    MissingFieldError,
    NonFiniteError,
    PadConfig,
    SceneSource,
    SchemaVersionError,
    ShardReader,
    batch_spec,
    make_dataset,
    make_iterator,
    write_shard,
)
from cfjax.data import shards as shards_mod
from cfjax.data.schema import SCHEMA_VERSION
from cfjax.world import CHANNELS, WorldConfig, generate_scenes
from cfjax.world.generate import GenerateArgs, generate_dataset


@pytest.fixture(scope="module")
def records():
    return generate_scenes(0, "test", range(12), WorldConfig())


def write_set(root, split, parts, seed=0, world=None):
    """A data set folder as the generator lays it out: root/split/shard_*.cfs + manifest."""
    world = world or WorldConfig().to_dict()
    meta = {"world": world, "seed": seed, "split": split, "bev_channels": list(CHANNELS)}
    d = os.path.join(root, split)
    os.makedirs(d, exist_ok=True)
    files = {}
    for k, part in enumerate(parts):
        write_shard(os.path.join(d, f"shard_{k:05d}.cfs"), part, meta)
        files[f"shard_{k:05d}.cfs"] = len(part)
    entry = {"scenes": sum(files.values()), "shards": len(files), "files": files}
    manifest = {"schema_version": SCHEMA_VERSION, "seed": seed, "world": world,
                "bev_channels": list(CHANNELS), "splits": {split: entry}}  # fmt: skip
    with open(os.path.join(root, "manifest.json"), "w") as fh:
        json.dump(manifest, fh)
    return d


@pytest.fixture(scope="module")
def split_dir(tmp_path_factory, records):
    root = tmp_path_factory.mktemp("set")
    return write_set(str(root), "test", [records[:7], records[7:]])


def _bits(a):
    return np.atleast_1d(np.ascontiguousarray(a)).view(np.uint8)


def test_round_trip_is_exact(split_dir, records):
    source = SceneSource(split_dir)
    assert len(source) == len(records)
    for i, rec in enumerate(records):
        got = source[i]
        assert got.keys() == rec.keys()
        for k in rec:
            assert got[k].dtype == rec[k].dtype and got[k].shape == rec[k].shape, k
            assert np.array_equal(_bits(got[k]), _bits(rec[k])), k


def test_batches_have_static_shapes_and_masks(split_dir):
    pad = PadConfig()
    it = make_iterator(split_dir, batch_size=4, pad=pad, seed=0)
    spec = batch_spec(4, pad, 8, 64, 64)
    for _ in range(4):
        batch = next(it)
        assert batch.keys() == spec.keys()
        for k, (shape, dtype) in spec.items():
            assert batch[k].shape == shape and batch[k].dtype == np.dtype(dtype), k
        assert np.array_equal(batch["vlm_mask"].sum(-1), batch["vlm_length"])
        assert not np.any(np.asarray(batch["vlm_hidden"], np.float32)[~batch["vlm_mask"]])


def test_withheld_vlm_states_leave_every_other_field_unchanged(split_dir):
    plain = next(make_iterator(split_dir, batch_size=4, seed=0))
    withheld = next(make_iterator(split_dir, batch_size=4, seed=0, withhold_vlm=True))
    assert plain.keys() == withheld.keys() and plain["vlm_mask"].any()
    for k in plain:
        assert withheld[k].shape == plain[k].shape and withheld[k].dtype == plain[k].dtype, k
        if k in ("vlm_hidden", "vlm_mask", "vlm_length"):
            assert not np.any(np.asarray(withheld[k], np.float32)), k
        else:
            np.testing.assert_array_equal(withheld[k], plain[k], err_msg=k)


def test_iterator_resumes_at_same_element(split_dir):
    it = make_iterator(split_dir, batch_size=3, seed=4)
    for _ in range(5):  # crosses an epoch boundary (12 scenes = 4 batches)
        next(it)
    state = it.get_state()
    expected = [next(it)["scene_id"] for _ in range(3)]
    fresh = make_iterator(split_dir, batch_size=3, seed=4)
    fresh.set_state(state)
    assert [next(fresh)["scene_id"].tolist() for _ in range(3)] == [e.tolist() for e in expected]
    threaded = make_iterator(split_dir, batch_size=3, seed=4, num_threads=2)
    threaded.set_state(state)
    assert next(threaded)["scene_id"].tolist() == expected[0].tolist()


def test_unthreaded_iterator_reads_only_what_is_asked_for(split_dir, monkeypatch):
    # num_threads 0 reads in the caller's thread, one batch per `next`: never grain's
    # default 16 threads reading 500 batches ahead of the training loop.
    import threading

    from cfjax.data import loader

    reads = []  # (source, thread) of every scene read, other tests' lingering readers too
    read = loader.SceneSource.__getitem__

    def spy(self, i):
        reads.append((self, threading.get_ident()))
        return read(self, i)

    monkeypatch.setattr(loader.SceneSource, "__getitem__", spy)
    it = make_iterator(split_dir, batch_size=3, seed=4)
    for n in (1, 2):
        next(it)
        ours = [thread for source, thread in reads if source is it.scene_source]
        assert len(ours) == 3 * n
    assert set(ours) == {threading.get_ident()}


def test_seeded_shuffle_and_process_sharding(split_dir):
    def order(**kw):
        ds = make_dataset(split_dir, batch_size=1, num_epochs=1, **kw)
        return [int(b["scene_id"][0]) for b in ds]

    a, b, c = order(seed=1), order(seed=1), order(seed=2)
    assert a == b and a != c and sorted(a) == list(range(12))
    assert order(seed=1, shuffle=False) == list(range(12))
    p0, p1 = order(seed=1, shard_index=0, shard_count=2), order(seed=1, shard_index=1,
                                                                   shard_count=2)  # fmt: skip
    assert not set(p0) & set(p1) and sorted(p0 + p1) == list(range(12))

    # Two processes with half the batch see the global batches of one process (repeated
    # epochs included): the shuffle is global, the slice comes after it.
    def batches(count, index, batch):
        ds = make_dataset(split_dir, batch_size=batch, seed=3, shard_index=index,
                          shard_count=count)  # fmt: skip
        return [set(int(x) for x in ds[i]["scene_id"]) for i in range(7)]

    one = batches(1, 0, 4)
    two = [a | b for a, b in zip(batches(2, 0, 2), batches(2, 1, 2))]
    assert one == two
    with pytest.raises(ValueError, match="shard_index"):
        make_dataset(split_dir, batch_size=1, shard_index=2, shard_count=2)


def test_truncated_shard(tmp_path, records):
    path = str(tmp_path / "t.cfs")
    write_shard(path, records[:4])
    size = os.path.getsize(path)
    with open(path, "r+b") as fh:
        fh.truncate(size - 100)
    with pytest.raises(CorruptShardError, match=r"t\.cfs: scene 3, .*truncated"):
        SceneSource(path)
    with open(path, "r+b") as fh:
        fh.truncate(20)
    with pytest.raises(CorruptShardError, match=r"t\.cfs: scene -, field 'header'"):
        ShardReader(path)


def test_corrupted_byte_names_field(tmp_path, records):
    path = str(tmp_path / "c.cfs")
    write_shard(path, records[:3])
    reader = ShardReader(path)
    # Flip a byte at the end of record 1: its last field, vlm_hidden.
    pos = int(reader.offsets[1] + reader.sizes[1] - 3)
    with open(path, "r+b") as fh:
        fh.seek(pos)
        byte = fh.read(1)
        fh.seek(pos)
        fh.write(bytes([byte[0] ^ 0xFF]))
    reader = ShardReader(path)
    reader.read(0)
    scene = int(records[1]["scene_id"])
    with pytest.raises(CorruptShardError, match=rf"c\.cfs: scene {scene}, field 'vlm_hidden'"):
        reader.read(1)
    # Skip mode counts and reports it; the other scenes stay.
    with pytest.warns(UserWarning, match="skipped 1 bad scenes of 3"):
        source = SceneSource(path, on_bad_scene="skip")
    assert len(source) == 2 and "vlm_hidden" in source.skipped[0]
    assert [int(source[i]["scene_id"]) for i in range(2)] == [
        int(records[0]["scene_id"]),
        int(records[2]["scene_id"]),
    ]


def test_missing_field(tmp_path, records):
    rec = dict(records[0])
    del rec["expert"]
    path = str(tmp_path / "m.cfs")
    write_shard(path, [records[1], rec], validate=False)
    with pytest.raises(MissingFieldError, match=r"m\.cfs: scene 0, field 'expert'"):
        ShardReader(path).read(1)
    with pytest.raises(MissingFieldError, match="field 'expert'"):
        write_shard(str(tmp_path / "never.cfs"), [rec])


def test_missing_field_in_header(tmp_path, records, monkeypatch):
    fields = tuple(f for f in shards_mod.FIELDS if f.name != "caption")
    monkeypatch.setattr(shards_mod, "FIELDS", fields)
    path = str(tmp_path / "h.cfs")
    write_shard(path, records[:1], validate=False)
    monkeypatch.undo()
    with pytest.raises(MissingFieldError, match=r"h\.cfs: scene all, field 'caption'"):
        ShardReader(path)


def test_wrong_schema_version(tmp_path, records, monkeypatch):
    monkeypatch.setattr(shards_mod, "SCHEMA_VERSION", 99)
    path = str(tmp_path / "v.cfs")
    write_shard(path, records[:1])
    monkeypatch.undo()
    with pytest.raises(SchemaVersionError, match=r"v\.cfs: .*schema v99"):
        SceneSource(path)


def test_a_version_1_data_set_says_regenerate(tmp_path, records, monkeypatch):
    """Schema v2 added the semantic-fact fields: a v1 set (manifest and shards) is refused
    with an error that says to regenerate it."""
    assert SCHEMA_VERSION == 2
    monkeypatch.setattr(shards_mod, "SCHEMA_VERSION", 1)
    root = str(tmp_path / "old")
    d = write_set(root, "test", [records[:2]])
    monkeypatch.undo()
    man = json.load(open(os.path.join(root, "manifest.json")))
    man["schema_version"] = 1
    json.dump(man, open(os.path.join(root, "manifest.json"), "w"))
    with pytest.raises(SchemaVersionError, match=r"schema v1, this cfjax reads v2; regenerate"):
        SceneSource(d)
    with pytest.raises(SchemaVersionError, match=r"shard has schema v1.*regenerate the data set"):
        ShardReader(os.path.join(d, "shard_00000.cfs"))
    for name in ("expert_blind", "twin_id", "twin_fact", "hazard", "stop_distance"):
        assert name in records[0]


def test_non_finite_value(tmp_path, records):
    rec = dict(records[2])
    box = rec["agent_box"].copy()
    box[0, 10, 1] = np.nan
    rec["agent_box"] = box
    path = str(tmp_path / "n.cfs")
    write_shard(path, [rec], validate=False)
    scene = int(rec["scene_id"])
    with pytest.raises(NonFiniteError, match=rf"scene {scene}, field 'agent_box'.*\(0, 10, 1\)"):
        SceneSource(path)[0]
    with pytest.raises(NonFiniteError):
        write_shard(path, [rec])


def test_header_tamper_detected(tmp_path, records):
    path = str(tmp_path / "x.cfs")
    write_shard(path, records[:1])
    with open(path, "r+b") as fh:
        fh.seek(8)
        n, _ = struct.unpack("<QI", fh.read(12))
        head = json.loads(fh.read(n))
    assert head["schema_version"] == SCHEMA_VERSION and head["num_records"] == 1
    with open(path, "r+b") as fh:
        fh.seek(20 + 5)
        fh.write(b"#")
    with pytest.raises(CorruptShardError, match="field 'header'"):
        ShardReader(path)


def test_padding_overflow_is_named(split_dir):
    it = make_iterator(split_dir, batch_size=2, pad=PadConfig(agents=1))
    with pytest.raises(FieldShapeError, match="field 'agent_type'.*PadConfig"):
        for _ in range(6):
            next(it)


def test_generate_command_writes_loadable_dataset(tmp_path, records):
    out = str(tmp_path / "ds")
    manifest = generate_dataset(GenerateArgs(out=out, train=0, test=5, shard_size=3, workers=1))
    assert manifest["splits"]["test"]["scenes"] == 5
    source = SceneSource(os.path.join(out, "test"))
    assert len(source) == 5 and len(source.readers) == 2
    for i in range(5):
        assert np.array_equal(source[i]["expert"], records[i]["expert"])
    with pytest.raises(FileExistsError):
        generate_dataset(GenerateArgs(out=out, train=0, test=5, workers=1))
    # Two worker processes write the same scenes.
    out2 = str(tmp_path / "ds2")
    generate_dataset(GenerateArgs(out=out2, train=0, test=5, shard_size=2, workers=2))
    source2 = SceneSource(os.path.join(out2, "test"))
    for i in range(5):
        a, b = source[i], source2[i]
        assert all(np.array_equal(_bits(a[k]), _bits(b[k])) for k in a)
