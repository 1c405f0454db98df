"""The `vlm/` and `cam/` shard groups of a packed NAVSIM set: pack (same partition and order
as the core shards, bf16 bits kept, failures named), load (only the groups asked for, joined
by record index and checked by token), the camera preprocessing's parity with the release's
Pillow calls, and the errors a broken set raises."""

from __future__ import annotations

import json
import shutil

import ml_dtypes
import numpy as np
import pytest
from conftest import FIXTURES
from navsim_staging import VLM_SHAPE, jpeg_bytes, read_staging, write_staging

from cfjax.data import navsim as NP
from cfjax.data import shards as S
from cfjax.data.loader import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    SceneInputs,
    SceneSource,
    batch_spec,
    dataset_padding,
    decode_view,
    make_iterator,
)
from cfjax.data.schema import (
    CAMERA_VIEWS,
    DataError,
    IncompleteDatasetError,
    MismatchedShardError,
    decode_token,
)

ROOT = FIXTURES / "navsim_bridge"
SIZE = (28, 56)  # (H, W): 14-pixel patches, 2 x 4 per view
pytestmark = pytest.mark.skipif(not (ROOT / "logs").is_dir(), reason=f"fixture {ROOT} absent")


def _tokens(n: int) -> list[str]:
    return sorted(t.stem for t in (ROOT / "metric_cache").glob("*.npz"))[:n]


@pytest.fixture(scope="module")
def grouped(tmp_path_factory):
    """10 fixture scenes with both groups, staged 4 a shard, packed 3 a shard (4 shards)."""
    base = tmp_path_factory.mktemp("navsim_groups")
    tokens = write_staging(ROOT, base / "st", tokens=_tokens(10), shard_size=4,
                           groups=("vlm", "cam"))  # fmt: skip
    lines: list[str] = []
    manifest = NP.pack(base / "st", base / "out", split="train", shard_size=3, log=lines.append)
    return base, tokens, manifest


def test_pack_writes_the_groups_beside_the_core_shards(grouped):
    base, tokens, manifest = grouped
    split = base / "out" / "train"
    core = sorted(p.name for p in split.glob("*.cfs"))
    assert core == [f"shard_{k:05d}.cfs" for k in range(4)]
    for g in ("vlm", "cam"):
        assert sorted(p.name for p in (split / g).glob("*.cfs")) == core, g
    assert manifest["shard_groups"] == ["vlm", "cam"]
    nav = manifest["navsim"]
    assert nav["vlm"] == {"length": VLM_SHAPE[0], "dim": VLM_SHAPE[1], "dtype": "bfloat16"}
    assert nav["vlm_length"] == VLM_SHAPE[0] and manifest["world"]["vlm_dim"] == VLM_SHAPE[1]
    info = NP.split_info(manifest, "train")["shard_groups"]
    assert info["vlm"]["length"]["max"] == VLM_SHAPE[0] and info["cam"]["jpeg_bytes"]["min"] > 0
    staged = read_staging(base / "st")
    for name in core:
        reader = S.ShardReader(str(split / name))
        for g in ("vlm", "cam"):
            other = S.ShardReader(str(split / g / name))
            assert not other.core and other.groups == (g,) and "core" not in reader.header
            assert other.scene_ids == reader.scene_ids
            for i in range(len(reader)):
                token = decode_token(reader.read(i)["token"])
                rec = other.read(i)
                assert decode_token(rec["token"]) == token
                st = staged[token]
                if g == "vlm":
                    # Stored as bfloat16 with the staging's bit patterns, unchanged.
                    assert rec["vlm_hidden"].dtype == np.dtype(ml_dtypes.bfloat16)
                    np.testing.assert_array_equal(rec["vlm_hidden"].view(np.uint16),
                                                  st["vlm_hidden_bf16"])  # fmt: skip
                    assert rec["vlm_pad_rows"] == st["vlm_pad_rows"]
                    np.testing.assert_array_equal(rec["vlm_status_feature"],
                                                  st["vlm_status_feature"])  # fmt: skip
                else:
                    assert rec["camera_jpeg"].tobytes() == st["camera_jpeg"].tobytes()
                    np.testing.assert_array_equal(rec["camera_jpeg_size"], st["camera_jpeg_size"])
                    np.testing.assert_array_equal(rec["camera_sensor2lidar"],
                                                  st["camera_sensor2lidar"])  # fmt: skip
    # The core records keep an empty VLM state of the set's width.
    assert S.ShardReader(str(split / core[0])).read(0)["vlm_hidden"].shape == (0, VLM_SHAPE[1])


def test_the_loader_reads_only_the_groups_asked_for(grouped, tmp_path):
    base, tokens, manifest = grouped
    copy = tmp_path / "out"
    shutil.copytree(base / "out", copy)
    split = str(copy / "train")
    # Default: the set's VLM states, no cameras. Cameras: images (4, H, W, 3) float32.
    assert SceneSource(split).groups == ("vlm",)
    src = SceneSource(split, inputs=SceneInputs(cameras=SIZE))
    assert src.groups == ("vlm", "cam")
    rec = src[0]
    assert rec["images"].shape == (4, *SIZE, 3) and rec["images"].dtype == np.float32
    assert "camera_jpeg" not in rec and rec["vlm_hidden"].shape == VLM_SHAPE
    assert SceneSource(split, inputs=SceneInputs(vlm=False)).groups == ()
    # A BEV model's loader never opens vlm/ or cam/: it works with both folders gone...
    shutil.rmtree(copy / "train" / "cam")
    shutil.rmtree(copy / "train" / "vlm")
    batch = next(make_iterator(split, 5, shuffle=False, num_epochs=1,
                               inputs=SceneInputs(vlm=False)))  # fmt: skip
    assert batch["vlm_hidden"].shape == (5, 1, VLM_SHAPE[1]) and not batch["vlm_mask"].any()
    assert "images" not in batch
    assert dataset_padding(split, read_vlm=False).vlm_length == 1
    # ... while one that needs them names the missing file and group.
    with pytest.raises(IncompleteDatasetError, match="vlm/") as err:
        SceneSource(split)
    assert err.value.file.endswith("train/vlm/shard_00000.cfs")


def test_batches_with_cameras_and_vlm_states(grouped):
    base, tokens, manifest = grouped
    split = str(base / "out" / "train")
    staged = read_staging(base / "st")
    inputs = SceneInputs(vlm=True, cameras=SIZE)
    batch = next(make_iterator(split, 10, shuffle=False, num_epochs=1, inputs=inputs))
    pad = dataset_padding(split)
    spec = batch_spec(10, pad, 8, 64, VLM_SHAPE[1], cameras=SIZE)
    for k in ("images", "vlm_hidden", "vlm_mask", "bev", "ego_status"):
        assert batch[k].shape == spec[k][0] and batch[k].dtype == spec[k][1], k
    assert [decode_token(t) for t in batch["token"]] == tokens
    for i, t in enumerate(tokens):
        np.testing.assert_array_equal(batch["vlm_hidden"][i].view(np.uint16),
                                      staged[t]["vlm_hidden_bf16"])  # fmt: skip
        for v in range(4):
            start = int(np.sum(staged[t]["camera_jpeg_size"][:v]))
            blob = staged[t]["camera_jpeg"][start : start + staged[t]["camera_jpeg_size"][v]]
            np.testing.assert_array_equal(batch["images"][i, v], decode_view(blob.tobytes(), SIZE))
    # Every stored row valid by default (the release); the option masks the left pad.
    assert batch["vlm_mask"].all()
    masked = next(make_iterator(split, 10, shuffle=False, num_epochs=1,
                                inputs=SceneInputs(vlm=True, mask_vlm_pad=True)))  # fmt: skip
    rows = np.array([int(staged[t]["vlm_pad_rows"]) for t in tokens])
    assert rows.any()
    np.testing.assert_array_equal(masked["vlm_mask"].sum(1), VLM_SHAPE[0] - rows)
    for i, r in enumerate(rows):
        assert not masked["vlm_mask"][i, :r].any() and masked["vlm_mask"][i, r:].all()


@pytest.mark.parametrize("size", [SIZE, (672, 1148)])
def test_camera_preprocessing_equals_the_release_pillow_calls(size, tmp_path):
    """decode_view == PIL.Image.open(f).convert("RGB").resize((W, H)) / 255, ImageNet
    normalised, bit for bit (the release's feature builder, Pillow's default resample)."""
    from PIL import Image

    h, w = size
    path = tmp_path / "view.jpg"
    path.write_bytes(jpeg_bytes("0123456789abcdef", 2, (192, 108)))
    want = np.asarray(Image.open(path).convert("RGB").resize((w, h)), np.float32) / 255.0
    want = ((want - IMAGENET_MEAN) / IMAGENET_STD).astype(np.float32)
    got = decode_view(path.read_bytes(), size)
    assert got.shape == (h, w, 3) and got.dtype == np.float32
    assert got.tobytes() == want.tobytes()


def test_a_scene_lacking_a_group_fails_the_pack(tmp_path):
    tokens = _tokens(5)
    gone, other, bad_cmd, bad_jpeg = tokens[1], tokens[2], tokens[3], tokens[4]

    def edit(token, rec):
        if token == gone:
            del rec["vlm_hidden_bf16"]
        if token == other:
            rec["camera_jpeg_size"] = rec["camera_jpeg_size"][:3]
        if token == bad_cmd:
            rec["vlm_command_one_hot"] = np.roll(rec["vlm_command_one_hot"], 1)
        if token == bad_jpeg:
            rec["camera_jpeg"] = rec["camera_jpeg"].copy()
            rec["camera_jpeg"][0] = 0  # view 0 loses its start-of-image marker
        return rec

    write_staging(ROOT, tmp_path / "st", tokens=tokens, shard_size=3, edit=edit,
                  groups=("vlm", "cam"))  # fmt: skip
    manifest = NP.pack(tmp_path / "st", tmp_path / "out", log=lambda *_: None)
    fails = {f["token"]: f for f in map(json.loads, (tmp_path / "out" / "failures.jsonl")
                                        .read_text().splitlines())}  # fmt: skip
    assert sorted(fails) == sorted([gone, other, bad_cmd, bad_jpeg])
    assert fails[gone]["field"] == "vlm_hidden_bf16" and "group 'vlm'" in fails[gone]["error"]
    assert fails[other]["field"] == "camera_jpeg_size"
    assert fails[bad_cmd]["field"] == "vlm_command_one_hot"
    assert fails[bad_jpeg]["field"] == "camera_jpeg" and CAMERA_VIEWS[0] in fails[bad_jpeg]["error"]
    for f in fails.values():
        assert f["file"].endswith(".npz") and f["token"] in f["error"]
    # The packed scenes keep one group record each, in the core order.
    assert manifest["splits"]["navtest"]["scenes"] == 1
    src = SceneSource(str(tmp_path / "out" / "navtest"), inputs=SceneInputs(cameras=SIZE))
    assert decode_token(src[0]["token"]) == tokens[0] and src[0]["images"].shape[0] == 4


def test_add_needs_the_groups_of_the_set(grouped, tmp_path):
    base, tokens, _ = grouped
    out = tmp_path / "set"
    shutil.copytree(base / "out", out)
    rest = [t for t in _tokens(14) if t not in tokens]
    write_staging(ROOT, tmp_path / "plain", tokens=rest[:2])
    with pytest.raises(NP.PackError, match="shard groups") as err:
        NP.pack(tmp_path / "plain", out, split="test", add=True, log=lambda *_: None)
    assert err.value.field == "shard_groups"
    write_staging(ROOT, tmp_path / "both", tokens=rest[:2], groups=("vlm", "cam"))
    both = NP.pack(tmp_path / "both", out, split="test", add=True, log=lambda *_: None)
    assert both["world"]["vlm_dim"] == VLM_SHAPE[1] and both["shard_groups"] == ["vlm", "cam"]
    assert len(SceneSource(str(out / "test"), inputs=SceneInputs(cameras=SIZE))) == 2


def test_mismatched_or_broken_group_shards_name_file_token_field(grouped, tmp_path):
    base, tokens, _ = grouped
    out = tmp_path / "out"
    shutil.copytree(base / "out", out)
    vlm = out / "train" / "vlm"
    # Another shard's group file: other scenes.
    shutil.copy(vlm / "shard_00001.cfs", vlm / "shard_00000.cfs")
    with pytest.raises(MismatchedShardError, match="scene_ids|in its order") as err:
        SceneSource(str(out / "train"))
    assert err.value.file == str(vlm / "shard_00000.cfs")
    # Same scene ids, another token: refused when the record is read, naming both.
    shutil.copy(base / "out" / "train" / "vlm" / "shard_00000.cfs", vlm / "shard_00000.cfs")
    reader = S.ShardReader(str(vlm / "shard_00000.cfs"))
    recs = [dict(reader.read(i)) for i in range(len(reader))]
    recs[1]["token"] = recs[2]["token"]
    S.write_shard(str(vlm / "shard_00000.cfs"), recs, reader.meta, groups=("vlm",), core=False)
    src = SceneSource(str(out / "train"))
    src[0]
    with pytest.raises(MismatchedShardError, match="holds token") as err:
        src[1]
    assert err.value.field == "token" and err.value.scene == tokens[1]
    assert err.value.file == str(vlm / "shard_00000.cfs")
    # A JPEG that does not decode: the file, the token, camera_jpeg and the view.
    cam = out / "train" / "cam" / "shard_00001.cfs"
    reader = S.ShardReader(str(cam))
    recs = [dict(reader.read(i)) for i in range(len(reader))]
    blob = recs[0]["camera_jpeg"].copy()
    n0 = int(recs[0]["camera_jpeg_size"][0])
    blob[2 : n0 - 2] = 7  # markers kept, body garbage
    recs[0]["camera_jpeg"] = blob
    S.write_shard(str(cam), recs, reader.meta, groups=("cam",), core=False)
    src = SceneSource(str(out / "train"), inputs=SceneInputs(cameras=SIZE))
    with pytest.raises(DataError, match="does not decode") as err:
        src[3]
    assert err.value.file == str(cam) and err.value.field == "camera_jpeg"
    assert err.value.scene == tokens[3] and CAMERA_VIEWS[0] in str(err.value)
    # A set without the cam group: cameras refused, naming the manifest field.
    write_staging(ROOT, tmp_path / "plain", tokens=tokens[:2])
    NP.pack(tmp_path / "plain", tmp_path / "plain_out", log=lambda *_: None)
    with pytest.raises(IncompleteDatasetError, match="no 'cam'|holds no camera") as err:
        SceneSource(str(tmp_path / "plain_out" / "navtest"), inputs=SceneInputs(cameras=SIZE))
    assert err.value.field == "shard_groups"
