"""Data-set faults: the generator never clobbers or half-writes a set, the loader refuses
incomplete or mixed sets and skips bad scenes only when asked, inputs are checked at the
boundary. Tiny sets (a handful of scenes, one worker) keep this quick."""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import procs
import pytest

from cfjax.data import (
    FieldShapeError,
    IncompleteDatasetError,
    MismatchedShardError,
    NonFiniteError,
    PadConfig,
    SceneSource,
    SchemaVersionError,
    ShardReader,
    make_iterator,
    pad_scene,
    to_pdm_scene,
)
from cfjax.world import WorldConfig
from cfjax.world import generate as gen
from cfjax.world.generate import GenerateArgs, generate_dataset

TIMINGS = ("seconds", "worker_cpu_seconds")


def _gen(out, **kw) -> dict:
    args = dict(out=str(out), train=4, test=2, seed=1, shard_size=2, workers=1)
    args.update(kw)
    return generate_dataset(GenerateArgs(**args))


def _snapshot(root) -> dict:
    """{relative path: bytes} of every file under root."""
    out = {}
    for d, _, files in os.walk(root):
        for f in files:
            path = os.path.join(d, f)
            with open(path, "rb") as fh:
                out[os.path.relpath(path, root)] = fh.read()
    return out


@pytest.fixture(scope="module")
def sets(tmp_path_factory):
    """Reference sets: a (seed 1), b (seed 2), bev32 (32 x 32 BEV), vlm32 (VLM width 32)."""
    root = tmp_path_factory.mktemp("sets")
    _gen(root / "a")
    _gen(root / "b", seed=2)
    _gen(root / "bev32", bev_size=32, test=0)
    _gen(root / "vlm32", vlm_dim=32, test=0)
    return root


@pytest.fixture
def a(sets, tmp_path):
    """A fresh copy of set a to damage."""
    shutil.copytree(sets / "a", tmp_path / "a")
    return tmp_path / "a"


# --- generator -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "bad, option",
    [
        ({"train": -5}, "--train"),
        ({"test": -1}, "--test"),
        ({"train": 0, "test": 0}, "nothing to generate"),
        ({"seed": -1}, "--seed"),
        ({"shard_size": 0}, "--shard-size"),
        ({"workers": 0}, "--workers"),
        ({"vlm_dim": 6}, "--vlm-dim"),
        ({"bev_size": 0}, "--bev-size"),
        ({"bev_resolution": float("nan")}, "--bev-resolution"),
        ({"reference_selector": "best"}, "--reference-selector"),
    ],
)
def test_generator_rejects_out_of_range_options(tmp_path, bad, option):
    with pytest.raises(ValueError, match=option):
        _gen(tmp_path / "x", **bad)
    assert not os.path.exists(tmp_path / "x")


def test_world_config_rejects_bad_sizes():
    with pytest.raises(ValueError, match="WorldConfig.vlm_dim"):
        WorldConfig(vlm_dim=6)
    with pytest.raises(ValueError, match="WorldConfig.max_attempts"):
        WorldConfig(max_attempts=0)


def test_generate_cli_negative_count_exits_nonzero(tmp_path):
    cmd = [sys.executable, "-m", "cfjax.world.generate", "--out", str(tmp_path / "x"),
           "--train", "-5", "--test", "1", "--workers", "1"]  # fmt: skip
    with procs.Workers() as w:
        worker = w.start("generate --train -5", cmd, env=dict(os.environ, JAX_PLATFORMS="cpu"))
        rc = w.wait(worker, timeout=300)
    assert rc == 2 and "error: generate: --train -5" in worker.output(), worker.tail()
    assert "Traceback" not in worker.output()
    assert not os.path.exists(tmp_path / "x")


def test_existing_set_is_never_rewritten_without_overwrite(a):
    before = _snapshot(a)
    with pytest.raises(ValueError, match="nothing to generate"):
        _gen(a, train=0, test=0, seed=7)
    for kw in ({"train": 2, "test": 0}, {"train": 0, "test": 2}, {"seed": 7}):
        with pytest.raises(FileExistsError, match="--overwrite"):
            _gen(a, **kw)
    assert _snapshot(a) == before


def test_overwrite_replaces_the_whole_set(a):
    manifest = _gen(a, train=2, test=0, seed=3, overwrite=True)
    assert sorted(os.listdir(a)) == ["manifest.json", "train"]  # no stale test split
    assert sorted(manifest["splits"]) == ["train"]
    assert json.loads((a / "manifest.json").read_text())["seed"] == 3
    assert [f for f in os.listdir(a.parent) if "partial" in f or "replaced" in f] == []
    with pytest.raises(FileNotFoundError):
        make_iterator(str(a / "test"), batch_size=1)
    assert len(SceneSource(str(a / "train"))) == 2


def test_interrupted_overwrite_keeps_the_old_set(a, monkeypatch):
    before = _snapshot(a)
    real = gen.generate_scenes
    calls = []

    def dies_on_second_shard(*args, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kw)

    monkeypatch.setattr(gen, "generate_scenes", dies_on_second_shard)
    with pytest.raises(KeyboardInterrupt):
        _gen(a, seed=5, overwrite=True)
    assert _snapshot(a) == before
    assert [f for f in os.listdir(a.parent) if f != "a"] == []  # no partial folder left


def test_killed_overwrite_keeps_the_old_set(a):
    """SIGKILL in the middle of `--overwrite`: the old set stays whole and loadable; the
    partial folder has no manifest, so the loader refuses it."""
    before = _snapshot(a)
    cmd = [sys.executable, "-m", "cfjax.world.generate", "--out", str(a), "--train", "400",
           "--test", "0", "--shard-size", "2", "--workers", "1", "--overwrite"]  # fmt: skip
    with procs.Workers() as w:
        worker = w.start("generate --overwrite", cmd, env=dict(os.environ, JAX_PLATFORMS="cpu"))
        partial = a.parent / f"a.partial-{worker.proc.pid}"
        deadline = time.monotonic() + 300
        while not list(partial.glob("train/shard_00001.cfs")):
            assert worker.proc.poll() is None, worker.tail()
            assert time.monotonic() < deadline, "no shard written in 300 s: " + worker.tail()
            time.sleep(0.1)
        os.killpg(worker.proc.pid, signal.SIGKILL)
        worker.proc.wait(timeout=30)
    assert _snapshot(a) == before
    assert len(SceneSource(str(a / "train"))) == 4
    with pytest.raises(IncompleteDatasetError, match="manifest.json.*missing"):
        make_iterator(str(partial / "train"), batch_size=1)
    with pytest.warns(UserWarning, match=rf"{partial.name} left by an interrupted run"):
        _gen(a, overwrite=True)


def test_disk_full_is_one_short_line_and_keeps_the_old_set(a, monkeypatch):
    before = _snapshot(a)

    def full(path, *args, **kw):
        raise OSError(errno.ENOSPC, "No space left on device", path)

    monkeypatch.setattr(gen, "write_shard", full)
    with pytest.raises(
        OSError, match=r"no space left writing .*a\.partial-\d+ \(\d+ MiB free"
    ) as e:
        _gen(a, seed=5, overwrite=True)
    assert "\n" not in str(e.value) and "untouched" in str(e.value)
    assert _snapshot(a) == before and os.listdir(a.parent) == ["a"]


def test_overwrite_refuses_what_it_did_not_write(tmp_path, a):
    # A folder of other files.
    other = tmp_path / "notes"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="manifest"):
        _gen(other, overwrite=True)
    assert (other / "notes.txt").read_text() == "keep me"
    assert sorted(os.listdir(other)) == ["notes.txt"]
    # A data set without its manifest (a converted real set, say): never wiped.
    os.remove(a / "manifest.json")
    before = _snapshot(a)
    with pytest.raises(FileExistsError, match="manifest"):
        _gen(a, overwrite=True)
    assert _snapshot(a) == before
    # A converted data set with a manifest of its own.
    (a / "manifest.json").write_text(json.dumps({"generator": "my-navsim-converter"}))
    with pytest.raises(FileExistsError, match="not written by"):
        _gen(a, overwrite=True)
    # A generated set with a stray file in it.
    shutil.rmtree(a)
    _gen(a)
    (a / "train" / "README").write_text("mine")
    with pytest.raises(FileExistsError, match="README"):
        _gen(a, overwrite=True)


def test_same_seed_same_bytes(tmp_path, sets):
    _gen(tmp_path / "again", workers=2)
    ref, again = _snapshot(sets / "a"), _snapshot(tmp_path / "again")
    assert ref.keys() == again.keys()
    for name in ref:
        if name != "manifest.json":
            assert ref[name] == again[name], name
    m1, m2 = (json.loads(x["manifest.json"]) for x in (ref, again))
    for m in (m1, m2):
        for split in m["splits"].values():
            for key in TIMINGS:
                split.pop(key)
    assert m1 == m2


# --- loader: whole data sets ---------------------------------------------------------------


def test_loader_requires_the_manifest(a):
    os.remove(a / "manifest.json")
    with pytest.raises(IncompleteDatasetError, match=r"manifest.json.*incomplete.*regenerate"):
        make_iterator(str(a / "train"), batch_size=2)


def test_loader_rejects_missing_and_unlisted_shards(a, sets):
    shutil.copy(sets / "b" / "train" / "shard_00001.cfs", a / "train" / "shard_00002.cfs")
    with pytest.raises(IncompleteDatasetError, match=r"shard_00002\.cfs.*not in the manifest"):
        make_iterator(str(a / "train"), batch_size=2)
    # A manifest of an older generator (no file list) still loads, and is checked by counts.
    man = json.loads((a / "manifest.json").read_text())
    del man["generator"], man["splits"]["train"]["files"]
    (a / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(IncompleteDatasetError, match="3 shard files, the manifest says 2"):
        make_iterator(str(a / "train"), batch_size=2)
    os.remove(a / "train" / "shard_00002.cfs")
    assert len(SceneSource(str(a / "train"))) == 4
    os.remove(a / "train" / "shard_00001.cfs")
    with pytest.raises(IncompleteDatasetError, match="1 shard files, the manifest says 2"):
        make_iterator(str(a / "train"), batch_size=2)
    # The current manifest names the missing file.
    man["splits"]["train"]["files"] = {"shard_00000.cfs": 2, "shard_00001.cfs": 2}
    (a / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(IncompleteDatasetError, match=r"shard_00001\.cfs.*missing"):
        make_iterator(str(a / "train"), batch_size=2)


@pytest.mark.parametrize(
    "donor, field",
    [("b", "meta.seed"), ("bev32", "meta.world.bev.size"), ("vlm32", "meta.world.vlm_dim")],
)
def test_loader_rejects_a_shard_of_another_set(a, sets, donor, field):
    odd = a / "train" / "shard_00001.cfs"
    shutil.copy(sets / donor / "train" / "shard_00001.cfs", odd)
    where = rf"shard_00001\.cfs: scene all, field '{field}'"
    with pytest.raises(MismatchedShardError, match=where):
        make_iterator(str(a / "train"), batch_size=2)
    # Hand-picked files of one folder are checked against that set's manifest as well.
    with pytest.raises(MismatchedShardError, match=field):
        SceneSource([str(a / "train" / "shard_00000.cfs"), str(odd)])
    # Files of two sets, no manifest in common: checked against the first shard.
    mixed = [str(sets / "a" / "train" / "shard_00000.cfs"), str(sets / donor / "train" /
                                                                   "shard_00001.cfs")]  # fmt: skip
    with pytest.raises(MismatchedShardError, match=field):
        SceneSource(mixed)


def test_loader_rejects_repeated_scene_ids(a):
    copy = a.parent / "loose"
    copy.mkdir()
    src = a / "train" / "shard_00000.cfs"
    shutil.copy(src, copy / "x.cfs")
    with pytest.raises(MismatchedShardError, match="scene 0, field 'scene_id'.*repeats"):
        SceneSource([str(src), str(copy / "x.cfs")])


def test_loader_rejects_old_schema_and_root_folder(a):
    man = json.loads((a / "manifest.json").read_text())
    man["schema_version"] = 0
    (a / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(SchemaVersionError, match="manifest.json.*v0.*regenerate"):
        make_iterator(str(a / "train"), batch_size=2)
    with pytest.raises(FileNotFoundError, match="root folder.*train"):
        make_iterator(str(a), batch_size=2)


def test_record_whose_bev_disagrees_with_its_meta(tmp_path, sets):
    """A shard whose meta says 64 x 64 but whose records hold 32 x 32 rasters."""
    from cfjax.data import write_shard

    small = SceneSource(str(sets / "bev32" / "train"))
    big = SceneSource(str(sets / "a" / "train"))
    path = str(tmp_path / "lying.cfs")
    write_shard(path, [small[0]], big.readers[0].meta)
    with pytest.raises(FieldShapeError, match=r"lying\.cfs: scene 0, field 'bev'.*64 x 64"):
        SceneSource(path)[0]
    # pad_scene itself refuses a raster of another size (no zero rows made up).
    with pytest.raises(FieldShapeError, match="field 'bev'.*64 x 64"):
        pad_scene(small[0], PadConfig(), 64)
    assert pad_scene(small[0], PadConfig(), 32)["bev"].shape == (8, 32, 32)


def test_too_few_scenes_for_one_batch(sets):
    with pytest.raises(ValueError, match=r"2 scenes.*less than one batch of 4"):
        make_iterator(str(sets / "a" / "test"), batch_size=4, shuffle=False, num_epochs=1)
    # Repeated epochs fill a batch.
    assert next(make_iterator(str(sets / "a" / "test"), batch_size=4))["scene_id"].shape == (4,)


def test_loader_arguments_are_checked(sets):
    path = str(sets / "a" / "train")
    bad = [
        ({"batch_size": 0}, "batch_size"),
        ({"batch_size": 2, "num_epochs": 0}, "num_epochs"),
        ({"batch_size": 2, "on_bad_scene": "ignore"}, "on_bad_scene"),
        ({"batch_size": 2, "num_threads": -1}, "num_threads"),
    ]
    for kw, what in bad:
        with pytest.raises(ValueError, match=what):
            make_iterator(path, **kw)
    with pytest.raises(ValueError, match="PadConfig.agents"):
        PadConfig(agents=0)


# --- loader: bad scenes --------------------------------------------------------------------


def _flip_last_byte_of(path: str, record: int) -> int:
    reader = ShardReader(path)
    pos = int(reader.offsets[record] + reader.sizes[record] - 3)
    with open(path, "r+b") as fh:
        fh.seek(pos)
        byte = fh.read(1)
        fh.seek(pos)
        fh.write(bytes([byte[0] ^ 0xFF]))
    return int(reader.scene_ids[record])


def test_skip_bad_scenes_counts_and_reports(a):
    shard = str(a / "train" / "shard_00001.cfs")
    scene = _flip_last_byte_of(shard, 0)
    it = make_iterator(str(a / "train"), batch_size=2, shuffle=False, num_epochs=1)
    next(it)
    with pytest.raises(Exception, match=rf"shard_00001\.cfs: scene {scene}, field 'vlm_hidden'"):
        next(it)  # the default raises, naming file, scene and field
    with pytest.warns(UserWarning, match=rf"skipped 1 bad scenes of 4.*shard_00001\.cfs: "
                      rf"scene {scene}"):  # fmt: skip
        it = make_iterator(str(a / "train"), batch_size=1, shuffle=False, num_epochs=1,
                           on_bad_scene="skip")  # fmt: skip
    assert it.num_skipped_scenes == 1 and "vlm_hidden" in it.skipped_scenes[0]
    assert sorted(int(b["scene_id"][0]) for b in it) == sorted({0, 1, 2, 3} - {scene})


def test_skip_leaves_out_a_shard_whose_header_is_unreadable(a):
    shard = a / "train" / "shard_00000.cfs"
    with open(shard, "r+b") as fh:
        fh.seek(30)
        fh.write(b"#")
    with pytest.raises(Exception, match=r"shard_00000\.cfs: scene -, field 'header'"):
        make_iterator(str(a / "train"), batch_size=1)
    with pytest.warns(UserWarning, match=r"skipped 2 bad scenes of 4.*whole shard"):
        it = make_iterator(str(a / "train"), batch_size=1, on_bad_scene="skip", num_epochs=1)
    assert it.num_skipped_scenes == 2 and sorted(int(b["scene_id"][0]) for b in it) == [2, 3]


# --- to_pdm_scene --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def batch(sets):
    return next(make_iterator(str(sets / "a" / "train"), batch_size=2, shuffle=False))


def test_to_pdm_scene_checks_its_inputs(batch):
    to_pdm_scene(batch)  # the loader's batch passes

    def broken(name, value):
        return {**batch, name: value}

    nan = batch["initial_state"].copy()
    nan[1, 3] = np.nan
    with pytest.raises(NonFiniteError, match=r"field 'initial_state': 1 non-finite.*\(1, 3\)"):
        to_pdm_scene(broken("initial_state", nan))
    with pytest.raises(ValueError, match="'polygon_vertices' has dtype int32"):
        to_pdm_scene(broken("polygon_vertices", batch["polygon_vertices"].astype(np.int32)))
    with pytest.raises(ValueError, match="'agent_box' has shape"):
        to_pdm_scene(broken("agent_box", batch["agent_box"][..., :4]))
    with pytest.raises(ValueError, match="'agent_type' has A = 3"):
        to_pdm_scene(broken("agent_type", batch["agent_type"][:, :3]))
    with pytest.raises(ValueError, match="'centerline' has batch dims"):
        to_pdm_scene(broken("centerline", np.concatenate([batch["centerline"]] * 2)[:3]))
    with pytest.raises(ValueError, match="lacks agent_box"):
        to_pdm_scene({k: v for k, v in batch.items() if k != "agent_box"})
    assert np.isnan(to_pdm_scene(broken("initial_state", nan), check=False).initial_state).any()


def test_to_pdm_scene_checks_dtypes_under_jit(batch):
    fields = ("initial_state", "polygon_vertices", "polygon_vertex_mask", "polygon_layer",
              "polygon_on_route", "centerline", "centerline_mask", "agent_box",
              "agent_velocity", "agent_present", "agent_type", "agent_is_dynamic",
              "reference_poses")  # fmt: skip
    dev = {k: jnp.asarray(batch[k]) for k in fields}
    ok = jax.jit(lambda b: to_pdm_scene(b).agent_box.sum())(dev)
    assert np.isfinite(float(ok))
    dev["agent_type"] = dev["agent_type"].astype(jnp.float32)
    with pytest.raises(ValueError, match="'agent_type' has dtype float32"):
        jax.jit(lambda b: to_pdm_scene(b).agent_box.sum())(dev)
