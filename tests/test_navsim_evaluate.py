"""`python -m cfjax.navsim.evaluate` on a packed NAVSIM fixture set: constant velocity against
navsim's own scores of the same trajectories, and a tiny planner through the same path."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import FIXTURES
from navsim_staging import write_staging

from cfjax.data import navsim as NP
from cfjax.data.schema import decode_token
from cfjax.navsim import evaluate as E
from cfjax.navsim.predictions import read_predictions

ROOT = FIXTURES / "navsim_bridge"
# Edge cases of the fixture: holes (2), a MultiPolygon lane, a car park, an off-route start,
# heading near pi, a single-frame track, a red light, a static object on the route.
TOKENS = [
    "3d681aeeab99f225",
    "ade5a924cec24c2e",
    "101c8efa367382aa",
    "bc9717180ae5c13d",
    "5b5c325650dc62b2",
    "8ad306de3a856ad2",
    "8e58ae95483fa564",
    "bed62b09053a7a40",
    "728010d2db6b8af6",  # shared_027_blocked: nuPlan's TTC arccos quirk (QUIRK)
]
QUIRK = "728010d2db6b8af6"
BROKEN = "77a1a945f2a4260f"  # packed without its occupancy boxes: fails the pack
# navsim PDMResults name -> cfjax field
NAMES = {"no_at_fault_collisions": "nc", "drivable_area_compliance": "dac",
         "driving_direction_compliance": "ddc", "time_to_collision_within_bound": "ttc",
         "comfort": "comfort", "ego_progress": "ep", "score": "pdms"}  # fmt: skip
BATCH = 8

pytestmark = pytest.mark.skipif(not (ROOT / "logs").is_dir(), reason=f"fixture {ROOT} absent")


@pytest.fixture(scope="module")
def packed(tmp_path_factory):
    base = tmp_path_factory.mktemp("navsim_eval")

    def edit(token, rec):
        if token == BROKEN:
            del rec["observation_box"]
        return rec

    write_staging(ROOT, base / "staging", tokens=TOKENS + [BROKEN], edit=edit)
    NP.pack(base / "staging", base / "packed", split="navtest", log=lambda *_: None)
    return base / "packed"


def _navsim(candidate: str) -> tuple[dict, np.ndarray, dict]:
    with np.load(ROOT / "navsim_scores.npz") as z:
        k = [str(c) for c in z["candidate_name"]].index(candidate)
        rows = {str(t): i for i, t in enumerate(z["token"])}
        scores = {v: z[n][:, k] for n, v in NAMES.items()}
        scores["progress_raw"] = z["progress_raw"][:, k]
        return rows, z["candidate_poses"][:, k], scores


def test_constant_velocity_matches_navsim(packed, tmp_path, capsys):
    out = tmp_path / "cv"
    rc = E.main(["--constant-velocity", "--data", str(packed), "--out", str(out),
                 "--batch-size", str(BATCH)])  # fmt: skip
    printed = capsys.readouterr().out
    # The broken scene is counted and listed, never silently dropped: exit status 1.
    assert rc == 1
    assert "N = 10 tokens, 9 scored" in printed and "0 failed, 1 skipped" in printed
    assert f"skipped: {BROKEN}" in printed
    pred = read_predictions(out / "predictions.npz", expected_tokens=TOKENS)
    assert pred["meta"]["method"] == "constant_velocity" and pred["meta"]["times"] == "navsim"
    with np.load(out / "cfjax_scores.npz") as z:
        got = {k: z[k] for k in z.files}
    assert list(got["token"]) == list(pred["token"]) and list(got["skipped_token"]) == [BROKEN]
    md = (out / "cfjax_scores.md").read_text()
    assert "N = 10 tokens" in md and BROKEN in md
    # navsim's PDMResults names, so compare_scores.py reads them without its alias note.
    assert set(NAMES) <= set(got) and not {"nc", "ttc", "pdms"} & set(got)
    got = {v: got[n] for n, v in NAMES.items()} | got
    rows, poses, want = _navsim("constant_velocity")
    idx = [rows[str(t)] for t in pred["token"]]
    # cfjax's constant velocity (speed x t in float32) vs the fixture's candidate (float64
    # then float32): 3.8e-6 m apart at most over all 43 scenes (measured).
    np.testing.assert_allclose(pred["poses"], poses[idx], rtol=0, atol=1e-5)
    for name in ("nc", "dac", "ddc", "ttc", "comfort"):
        np.testing.assert_array_equal(got[name], want[name][idx], err_msg=name)
    # float32 ego frame with navsim's us grid, vs navsim's float64 global run: over all 43
    # scenes max |dEP| 3.8e-7, |dPDMS| 1.9e-7, |d progress| 3.9e-5 m (measured).
    for name, tol in (("ep", 1e-6), ("pdms", 1e-6), ("progress_raw", 1e-4)):
        np.testing.assert_allclose(got[name], want[name][idx], rtol=0, atol=tol, err_msg=name)
    assert not got["near_reach"].any()
    # nuPlan's TTC arccos quirk on QUIRK (the module docstring's known difference). On the
    # fixture's constant-velocity candidate navsim's TTC is 0, and evaluate's too (above). On
    # evaluate's own constant-velocity poses (< 1e-5 m from it) navsim's scorer gave TTC 1
    # (measured: make_submission + run_pdm_score_from_submission, docs/navsim.md step 9): its
    # float64 global arccos of the blocking object exactly ahead is NaN, and the float64
    # global path of cfjax.navsim.crosscheck reproduces that. evaluate cannot (float32 ego
    # frame): its TTC there stays 0.
    from cfjax.navsim.crosscheck import score_caches
    from cfjax.navsim.metric_cache import load_metric_cache

    q = list(pred["token"]).index(QUIRK)
    assert got["ttc"][q] == want["ttc"][idx][q] == 0.0 and got["nc"][q] == 0.0
    mc = load_metric_cache(ROOT / "metric_cache" / f"{QUIRK}.npz", QUIRK)
    ours = pred["poses"][q].astype(np.float64)
    theirs = poses[idx][q].astype(np.float64)
    g = score_caches([mc], np.stack([ours, theirs])[None], batch=1)
    assert g["ttc"][0].tolist() == [1.0, 0.0]  # float64 global: quirk on ours only
    assert g["nc"][0].tolist() == [0.0, 0.0] and g["pdms"][0].tolist() == [0.0, 0.0]


def test_tiny_planner_through_the_same_path(packed, tmp_path):
    from flax import nnx

    from cfjax.data.navsim import read_packed_manifest
    from cfjax.models import chainflow as cf
    from cfjax.models.chain import ChainConfig
    from cfjax.models.encoder import EncoderConfig
    from cfjax.models.flow import FlowConfig
    from cfjax.models.layers import jit_init
    from cfjax.models.scorer import ScorerConfig
    from cfjax.training.config import for_dataset

    d = 32
    config = cf.ChainFlowConfig(
        encoder=EncoderConfig(
            image_size=(64, 64), patch_size=16, in_channels=8, width=32, depth=1, num_heads=2,
            num_registers=1, num_views=1, num_scene_tokens=4, d_model=d, lora_rank=2,
        ),
        chain=ChainConfig(d_model=d, d_ffn=64, num_heads=2, num_modes=4, num_refiner_layers=1,
                          dropout_rate=0.0),
        flow=FlowConfig(d_model=d, num_heads=2, d_ffn=64, num_blocks=1, vlm_dim=d),
        scorer=ScorerConfig(d_model=d, d_ffn=64, num_heads=1, num_layers=1),
        flow_context="bev+vlm", encoder_pretrained=False,
    )  # fmt: skip
    config = for_dataset(config, read_packed_manifest(packed))  # the packed set's shapes
    assert config.encoder.in_channels == 8 and config.scorer.vlm_dim == NP.DEFAULT_VLM_DIM
    graphdef, state = nnx.split(jit_init(lambda: cf.ChainFlow(config, rngs=nnx.Rngs(0))))
    result = E.evaluate_packed(packed, (graphdef, state), num_steps=2, batch_size=BATCH)
    assert sorted(result["token"]) == sorted(TOKENS) and not result["failed"]
    assert list(result["skipped"]) == [BROKEN]
    assert np.isfinite(result["poses"]).all() and result["poses"].shape == (9, 8, 3)
    for name in E.SUBSCORES:
        assert ((result[name] >= 0) & (result[name] <= 1)).all(), name
    # The scores are those of the planned poses: rescoring them gives the same numbers.
    from cfjax.data.loader import PadConfig, make_iterator

    nav = result["manifest"]["navsim"]
    batch = next(make_iterator(str(packed / "navtest"), BATCH, shuffle=False, num_epochs=1,
                               pad=PadConfig(**nav["padding"], vlm_length=1)))  # fmt: skip
    order = [list(result["token"]).index(decode_token(t)) for t in batch["token"]]
    again = E.score_batch(batch, result["poses"][order])
    for name in E.SUBSCORES:
        np.testing.assert_array_equal(again[name], result[name][order], err_msg=name)
    meta = {"method": "tiny", "ddim_steps": 2}
    E.write_outputs(result, tmp_path / "tiny", meta, "tiny planner")
    pred = read_predictions(tmp_path / "tiny" / "predictions.npz", expected_tokens=TOKENS)
    assert pred["meta"] == meta
    np.testing.assert_array_equal(pred["poses"], result["poses"])
    assert dataclasses.is_dataclass(config)


def test_cli_refuses_bad_options(packed, capsys):
    assert E.main(["--data", str(packed), "--out", "x"]) == 2  # neither run nor baseline
    assert "exactly one" in capsys.readouterr().err
    assert E.main(["--constant-velocity", "--data", str(packed)]) == 2  # no --out
    assert "needs --out" in capsys.readouterr().err
    assert E.main(["--constant-velocity", "--data", str(packed), "--out", "x",
                   "--split", "navtrain"]) == 2  # fmt: skip
    assert "no split 'navtrain'" in capsys.readouterr().err
