"""Semantic facts the PDM score sees: twins, blind experts, decisions, the extended score."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cfjax.data import PadConfig, pad_scene, to_pdm_scene
from cfjax.metrics import pdm_score
from cfjax.metrics.extended import extended_scores
from cfjax.world import FACTS, WorldConfig, generate_scenes
from cfjax.world import semantics as sem
from cfjax.world.generate import GenerateArgs, check_args
from cfjax.world.generator import generate_twins, travelled
from cfjax.world.planner import box_corners

PAIRS_PER_FACT = 5
# Everything a model reads: the raster, the ego status (with the command) and the PDM
# score's initial state. The caption and the VLM states are what twins differ in.
MODEL_INPUTS = ("bev", "ego_status", "command", "initial_state", "scene_type")


@pytest.fixture(scope="module")
def cfg():
    return WorldConfig()


@pytest.fixture(scope="module")
def twins(cfg):
    """Twin-split records: pairs 0 .. 4 * PAIRS_PER_FACT - 1 (the facts in turn)."""
    return generate_scenes(0, "twin", range(2 * len(FACTS) * PAIRS_PER_FACT), cfg)


def _batch(records):
    padded = [pad_scene(r, PadConfig(), 64) for r in records]
    return {k: np.stack([p[k] for p in padded]) for k in padded[0]}


@pytest.fixture(scope="module")
def scored(twins):
    """PDMS (B, 2) of (expert, blind expert) on every twin scene, with the batch."""
    batch = _batch(twins)
    scene = to_pdm_scene({k: jnp.asarray(v) for k, v in batch.items()})
    cands = jnp.stack([jnp.asarray(batch["expert"]), jnp.asarray(batch["expert_blind"])], 1)
    res = jax.jit(pdm_score, static_argnames=("check",))(scene, cands, check=False)
    return batch, res


def test_twins_identical_in_every_model_input(twins, cfg):
    for on, off in zip(twins[0::2], twins[1::2]):
        assert int(on["twin_id"]) == int(off["twin_id"]) and on["twin_side"] == 1
        assert off["twin_side"] == 0
        for name in MODEL_INPUTS:
            assert on[name].dtype == off[name].dtype, name
            assert on[name].tobytes() == off[name].tobytes(), (int(on["twin_id"]), name)
        assert on["caption"].tobytes() != off["caption"].tobytes()
        assert on["vlm_hidden"].shape != off["vlm_hidden"].shape or not np.array_equal(
            on["vlm_hidden"], off["vlm_hidden"]
        )
        fact = FACTS[int(on["twin_fact"])]
        assert sem.fact_labels(on)[fact] and not sem.fact_labels(off)[fact]
        # Every agent the fact adds is outside the raster at t <= 0 (the BEV cannot show it).
        hist = on["agent_history_box"][on["agent_history_present"].any(-1)]
        x0, x1, y0, y1 = cfg.bev.extent
        for box in hist:
            c = box_corners(box.astype(np.float64))
            inside = (c[..., 0] > x0) & (c[..., 0] < x1) & (c[..., 1] > y0) & (c[..., 1] < y1)
            if inside.any():
                # A visible agent: the same box is in the other twin.
                assert any(np.allclose(box, b) for b in off["agent_history_box"]), fact


def test_same_seed_same_bytes_twins_included(twins, cfg):
    again = generate_scenes(0, "twin", [2 * len(FACTS) + 1, 2 * len(FACTS)], cfg)
    for a, b in zip(again, (twins[2 * len(FACTS) + 1], twins[2 * len(FACTS)])):
        assert a.keys() == b.keys()
        for k in a:
            assert a[k].tobytes() == b[k].tobytes(), k
    # The fact cycles over the pairs; pair i depends on (seed, i) alone.
    assert [int(r["twin_fact"]) for r in twins[: 2 * len(FACTS) : 2]] == list(range(len(FACTS)))
    assert generate_twins(1, 0, cfg)[0]["expert"].tobytes() != twins[0]["expert"].tobytes()


def test_each_blind_trajectory_fails_the_pdm_score_in_most_scenes(scored):
    batch, res = scored
    pdms = np.asarray(res.pdms)
    on = batch["twin_side"] == 1
    for i, fact in enumerate(FACTS):
        m = on & (batch["twin_fact"] == i)
        failed = np.asarray(
            (res.nc[:, 1] < 1) | (res.dac[:, 1] < 1) | (res.ttc[:, 1] < 1) | (res.ep[:, 1] < 0.7)
        )[m]
        assert failed.mean() > 0.5, (fact, failed)
        assert pdms[m, 1].mean() < pdms[m, 0].mean() - 0.2, fact
    # Where the fact is off the blind expert is the expert.
    off = batch["twin_side"] == 0
    np.testing.assert_array_equal(batch["expert"][off], batch["expert_blind"][off])


def test_decisions_expert_right_and_bev_only_at_most_half(twins):
    batch = _batch(twins)
    acc = sem.decision_accuracy(batch["expert"], batch)
    for fact in FACTS:
        assert acc[fact] >= 0.8, (fact, acc)
    # A plan that depends on the model inputs alone is the same on both twins.
    same = np.repeat(batch["expert"][0::2], 2, axis=0)
    blind = sem.decision_accuracy(same, batch)
    for fact in FACTS:
        assert blind[fact] <= 0.5, (fact, blind)
    assert sem.decision_accuracy(np.repeat(batch["expert"][1::2], 2, axis=0), batch)["all"] <= 0.5


def test_extended_score_multipliers_are_one_on_the_expert(scored):
    batch, res = scored
    plans = jnp.stack([jnp.asarray(batch["expert"]), jnp.asarray(batch["expert_blind"])], 1)
    ext = extended_scores(res.pdms, plans, {k: jnp.asarray(v) for k, v in batch.items()})
    assert np.all(np.asarray(ext["tlc"][:, 0]) == 1.0)
    assert np.all(np.asarray(ext["crc"][:, 0]) == 1.0)
    np.testing.assert_array_equal(np.asarray(ext["pdms"]), np.asarray(res.pdms))
    red = (batch["traffic_light"] == 2) & (batch["twin_side"] == 1)
    closed = batch["closed_exit"] >= 0
    assert red.any() and closed.any()
    # The blind expert runs most red lights and leaves the detour in most closed scenes.
    assert np.asarray(ext["tlc"][:, 1])[red].mean() < 0.5
    assert np.asarray(ext["crc"][:, 1])[closed].mean() < 0.5


def test_expert_obeys_its_zone_limit(cfg):
    seen = 0
    for pair in range(2, 60, len(FACTS)):  # hazard pairs
        on, _ = generate_twins(0, pair, cfg)
        if not on["construction"]:
            continue
        seen += 1
        poses = np.concatenate([np.zeros((1, 3)), on["expert"].astype(np.float64)])
        step = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=-1)
        where = np.cumsum(step)  # path length at the end of each 0.5 s step
        zone = float(on["hazard_distance"]) - 30.0
        speed = step / 0.5
        assert np.all(speed[where - step >= zone] <= float(on["speed_limit"]) + 0.5)
        if seen == 3:
            break
    assert seen == 3


def test_twin_options_are_checked(cfg):
    with pytest.raises(ValueError, match="twin_facts: 'construction' has no twin"):
        WorldConfig(twin_facts=("construction",))
    with pytest.raises(ValueError, match="twin_facts.*repeats"):
        WorldConfig(twin_facts=("hazard", "hazard"))
    with pytest.raises(ValueError, match="--twin-facts 'lane_change'"):
        check_args(GenerateArgs(out="x", twin_facts=("lane_change",)))
    with pytest.raises(ValueError, match="--twin -1"):
        check_args(GenerateArgs(out="x", twin=-1))
    ok = check_args(GenerateArgs(out="x", train=0, test=0, twin=3, twin_facts=("hazard",)))
    assert ok.twin_facts == ("hazard",)
    assert travelled(np.zeros((8, 3))) == 0.0
