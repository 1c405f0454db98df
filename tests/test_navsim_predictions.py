"""predictions.npz: the format of the fixture's submission check, and its checks."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest
from conftest import FIXTURES

from cfjax.navsim.predictions import PredictionsError, read_predictions, write_predictions

FIXTURE = FIXTURES / "navsim_bridge" / "submission_check" / "predictions.npz"


@pytest.fixture()
def fixture_arrays():
    if not FIXTURE.exists():
        pytest.skip(f"fixture {FIXTURE} not available")
    with np.load(FIXTURE, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def test_writer_reproduces_the_fixture_file(tmp_path, fixture_arrays):
    z = fixture_arrays
    out = tmp_path / "predictions.npz"
    write_predictions(out, z["token"], z["poses"], candidate_name=z["candidate_name"],
                      scene_name=z["scene_name"])  # fmt: skip
    want, got = zipfile.ZipFile(FIXTURE), zipfile.ZipFile(out)
    assert [(i.filename, i.compress_type) for i in got.infolist()] == [
        (i.filename, i.compress_type) for i in want.infolist()
    ]
    for name in want.namelist():  # the same .npy bytes: dtype, shape, order and values
        assert got.read(name) == want.read(name), name
    back = read_predictions(FIXTURE, expected_tokens=z["token"])
    assert back["meta"] == {} and back["poses"].dtype == np.float32
    np.testing.assert_array_equal(back["scene_name"], z["scene_name"])


def test_meta_round_trip_and_float64_input(tmp_path):
    tok = np.array([f"{i:016x}" for i in range(3)])
    poses = np.random.default_rng(0).normal(size=(3, 8, 3))
    meta = {"commit": "abc", "ddim_steps": 10, "seed": 3}
    write_predictions(tmp_path / "p.npz", tok, poses, meta=meta)
    back = read_predictions(tmp_path / "p.npz")
    assert back["meta"] == meta
    np.testing.assert_array_equal(back["poses"], poses.astype(np.float32))
    with np.load(tmp_path / "p.npz", allow_pickle=False) as z:
        assert json.loads(str(z["meta"])) == meta and z["token"].dtype == np.dtype("<U16")


def test_bad_predictions_are_refused_with_the_tokens(tmp_path):
    tok = np.array([f"{i:016x}" for i in range(3)])
    poses = np.zeros((3, 8, 3), np.float32)
    out = tmp_path / "p.npz"
    with pytest.raises(PredictionsError, match="duplicate tokens.*0000000000000001"):
        write_predictions(out, tok[[0, 1, 1]], poses)
    with pytest.raises(PredictionsError, match=r"poses must be float \(3, 8, 3\)"):
        write_predictions(out, tok, poses[:, :6])
    bad = poses.copy()
    bad[2, 3, 1] = np.nan
    with pytest.raises(PredictionsError, match="non-finite poses for 1 tokens.*0000000000000002"):
        write_predictions(out, tok, bad)
    with pytest.raises(PredictionsError, match="not 16 lowercase hex"):
        write_predictions(out, np.array(["scene-1"]), poses[:1])
    with pytest.raises(PredictionsError, match=r"1 missing \['00000000000000ff'\], 1 extra"):
        write_predictions(out, tok, poses, expected_tokens=[*tok[:2], "00000000000000ff"])
    with pytest.raises(PredictionsError, match="column 'scene_name'"):
        write_predictions(out, tok, poses, scene_name=np.array(["a", "b"]))
    assert not out.exists()  # nothing written by a refused call
    np.savez(out, token=tok, poses=poses[:2])
    with pytest.raises(PredictionsError, match=str(out)):
        read_predictions(out)
    np.savez(out, token=tok)
    with pytest.raises(PredictionsError, match="no 'poses' array"):
        read_predictions(out)
