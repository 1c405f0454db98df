"""Losses against the official fixture (losses.npz), and their properties."""

from __future__ import annotations

import re

import jax
import numpy as np
import pytest
from conftest import load_fixture
from fixture_config import meta_config_at
from test_chain import fast_jit

from cfjax.models import losses as L
from cfjax.models.scorer import HEAD_NAMES

TOL = dict(rtol=1e-5, atol=1e-6)
LOSSES = "chainflow_official/losses.npz"


@pytest.fixture(scope="module")
def z():
    return load_fixture(LOSSES)


def _logits(z):
    return np.stack([z[f"input/logit/{h}"] for h in HEAD_NAMES], -1)


# The weight cases the fixture was made with (its own meta/config_json).
_CASES = meta_config_at(LOSSES) or {"prev_weight_cases": [0.0], "inter_weight_cases": [0.0]}


@pytest.mark.parametrize("prev_weight", _CASES["prev_weight_cases"])
@pytest.mark.parametrize("inter_weight", _CASES["inter_weight_cases"])
def test_trajectory_loss_parity(z, prev_weight, inter_weight):
    out = L.trajectory_loss(
        z["input/proposal_list"], z["input/target_trajectory"], None, prev_weight, inter_weight
    )
    key = f"output/traj_pw{prev_weight}_iw{inter_weight}/"
    np.testing.assert_allclose(out.loss, z[key + "trajectory_loss"], **TOL)
    for field in ("min_loss0", "inter_loss0", "min_loss", "inter_loss"):
        np.testing.assert_allclose(getattr(out, field), z[key + field], **TOL, err_msg=field)


def _long_target_cases(z) -> list[tuple[float, float, str]]:
    """(prev_weight, inter_weight, key prefix) of every long-target case in the fixture."""
    found = []
    for k in z:
        m = re.fullmatch(r"output/traj_long_pw([0-9.]+)_iw([0-9.]+)/trajectory_loss", k)
        if m:
            found.append((float(m[1]), float(m[2]), k.removesuffix("trajectory_loss")))
    assert found, "the losses fixture has no long-target case"
    return found


def test_long_target_and_diversity_parity(z):
    for prev_weight, inter_weight, key in _long_target_cases(z):
        out = L.trajectory_loss(
            z["input/proposal_list"], z["input/target_trajectory"],
            z["input/target_trajectory_long"], prev_weight, inter_weight,
        )  # fmt: skip
        np.testing.assert_allclose(out.loss, z[key + "trajectory_loss"], **TOL)
        for field in ("min_loss0", "inter_loss0", "min_loss", "inter_loss"):
            got = getattr(out, field)
            np.testing.assert_allclose(got, z[key + field], **TOL, err_msg=key + field)
    last = z["input/proposal_list"][-1]
    np.testing.assert_allclose(L.diversity(last), z["output/diversity_loss_last"], **TOL)
    dup = L.diversity(z["input/proposals_with_duplicate"])
    np.testing.assert_allclose(dup, z["output/diversity_loss_duplicate"], **TOL)


@pytest.mark.parametrize("variant", ["pdm", "pdm_dynamic"])
def test_scorer_loss_parity(z, variant):
    dynamic = L.DynamicWeighting() if variant == "pdm_dynamic" else None
    out = L.scorer_loss(_logits(z), z["input/target_scores"], dynamic)
    for field in out.__dataclass_fields__:
        want = z[f"output/{variant}/{field}"]
        np.testing.assert_allclose(getattr(out, field), want, **TOL, err_msg=field)


def test_diffusion_and_total_parity(z):
    target = z["input/target_trajectory"]
    winner = L.winner_mode(z["input/diff_ar_proposals"], target)
    np.testing.assert_array_equal(winner, z["output/diff_winner_idx"])
    eps_hat, eps = z["input/diff_pred_eps"], z["input/diff_target_eps"]
    np.testing.assert_allclose(
        L.diffusion_loss(eps_hat, eps, winner), z["output/diffusion_stage_loss"], **TOL
    )
    np.testing.assert_allclose(
        L.diffusion_loss(eps_hat, eps), z["output/diffusion_stage_loss_no_winner"], **TOL
    )
    proposal_list = z["input/proposal_list"]
    np.testing.assert_allclose(
        L.min_l1(proposal_list[-1], target), z["output/diffusion_trajectory_loss"], **TOL
    )
    total = L.total_loss(
        L.LossWeights.release_stage_two(), proposal_list, target, _logits(z),
        z["input/target_scores"], pred_eps=eps_hat, target_eps=eps,
        refined_proposals=proposal_list[-1], winner=winner,
    )  # fmt: skip
    np.testing.assert_allclose(total.loss, z["output/total/loss"], **TOL)
    np.testing.assert_allclose(total.trajectory.loss, z["output/total/trajectory_loss"], **TOL)
    np.testing.assert_allclose(total.diffusion, z["output/total/diffusion_loss"], **TOL)
    np.testing.assert_allclose(
        total.scorer.final_score_loss, z["output/total/final_score_loss"], **TOL
    )
    score, best = L.selection_metrics(
        z["input/total/final_scores"], z["input/total/pdm_score_pred"]
    )
    np.testing.assert_allclose(score, z["output/total/score"], **TOL)
    np.testing.assert_allclose(best, z["output/total/best_score"], **TOL)


def _normal(seed, shape):
    return np.random.default_rng(seed).standard_normal(shape).astype(np.float32)


def test_wta_and_diversity_properties():
    proposals, target = _normal(0, (2, 4, 8, 3)), _normal(1, (2, 8, 3))

    @fast_jit
    def run(proposals, target):
        return dict(
            exact=L.min_l1(proposals.at[:, 2].set(target), target),
            grad=jax.grad(L.min_l1)(proposals, target),
            per_mode=L.per_mode_l1(proposals, target),
            far=L.diversity(proposals * 10.0),
            near=L.diversity(proposals * 1e-3),
        )

    out = run(proposals, target)
    assert out["exact"] == 0.0
    # The winner is the closest mode; only it receives the trajectory gradient.
    per_mode = np.abs(np.asarray(out["grad"])).sum(axis=(-2, -1))
    np.testing.assert_array_equal(np.argmax(per_mode, -1), np.argmin(out["per_mode"], -1))
    assert np.count_nonzero(per_mode) == 2
    assert out["far"] == -1.0  # far-apart modes saturate at the cap of 1
    assert -1.0 <= out["near"] < 0.0


def test_stage_accumulation_with_prev_weight_zero_is_the_last_stage():
    stages, target = _normal(2, (3, 2, 4, 8, 3)), _normal(3, (2, 8, 3))
    run = fast_jit(lambda s, t: (L.trajectory_loss(s, t).loss, L.min_l1(s[-1], t)))
    got, want = run(stages, target)
    np.testing.assert_allclose(got, want, rtol=1e-6)


def test_scorer_target_mapping():
    logits = _normal(4, (2, 3, 6))
    targets = np.ones((2, 3, 7), np.float32)
    half, zero, masked, none_valid = (targets.copy() for _ in range(4))
    half[..., [L.TARGET_NOC, L.TARGET_DDC]] = 0.5
    zero[..., [L.TARGET_NOC, L.TARGET_DDC]] = 0.0
    masked[:, 0, L.TARGET_TTC] = L.TTC_INVALID
    none_valid[..., L.TARGET_TTC] = L.TTC_INVALID
    loss = fast_jit(L.scorer_loss)
    a, b = loss(logits, half), loss(logits, zero)
    np.testing.assert_allclose(a.noc_loss, b.noc_loss)
    np.testing.assert_allclose(a.ddc_loss, b.ddc_loss)
    # Masked TTC entries do not count; all masked gives 0, not NaN.
    want = L.bce_with_logits(logits[:, 1:, 2], 1.0).mean()
    np.testing.assert_allclose(loss(logits, masked).ttc_loss, want, rtol=1e-6)
    assert loss(logits, none_valid).ttc_loss == 0.0
    # BCE with logits equals the direct formula away from saturation.
    x, y = np.linspace(-4, 4, 9), np.linspace(0, 1, 9)
    s = 1.0 / (1.0 + np.exp(-x))
    np.testing.assert_allclose(
        L.bce_with_logits(x, y), -(y * np.log(s) + (1 - y) * np.log(1 - s)), rtol=1e-5
    )


def test_diffusion_loss_trains_only_the_winner_mode():
    eps_hat, eps = _normal(5, (2, 4, 8, 3)), _normal(6, (2, 4, 8, 3))
    winner = np.array([3, 1])
    grad = fast_jit(jax.grad(L.diffusion_loss))(eps_hat, eps, winner)
    touched = np.abs(np.asarray(grad)).sum(axis=(-2, -1)) > 0
    np.testing.assert_array_equal(touched, np.eye(4, dtype=bool)[[3, 1]])


def test_stage_weights():
    assert L.LossWeights.stage_one() == L.LossWeights(trajectory=1.0, scorer=1.0)
    w2 = L.LossWeights.stage_two()
    assert (w2.diffusion, w2.diffusion_trajectory, w2.scorer) == (10.0, 20.0, 4.0)
    stages, target = _normal(7, (2, 2, 3, 8, 3)), _normal(8, (2, 8, 3))
    logits = _normal(9, (2, 3, 6))
    scores = np.random.default_rng(10).uniform(size=(2, 3, 7)).astype(np.float32)
    eps = _normal(11, (2, 3, 8, 3))

    @fast_jit
    def run(stages, target, logits, scores, eps):
        one = L.total_loss(L.LossWeights.stage_one(), stages, target, logits, scores)
        two = L.total_loss(
            w2, stages, target, logits, scores, pred_eps=eps, target_eps=0 * eps,
            refined_proposals=stages[0],
        )  # fmt: skip
        parts = dict(
            last=L.min_l1(stages[-1], target),
            score=L.scorer_loss(logits, scores).final_score_loss,
            diff=L.diffusion_loss(eps, 0 * eps, L.winner_mode(stages[-1], target)),
        )
        return one, two, parts

    one, two, parts = run(stages, target, logits, scores, eps)
    np.testing.assert_allclose(one.loss, parts["last"] + parts["score"], rtol=1e-6)
    assert one.diffusion == 0.0 and one.diffusion_trajectory == 0.0
    want2 = (
        two.trajectory.loss + 4.0 * two.scorer.final_score_loss
        + 10.0 * two.diffusion + 20.0 * two.diffusion_trajectory
    )  # fmt: skip
    np.testing.assert_allclose(two.loss, want2, rtol=1e-6)
    np.testing.assert_allclose(two.diffusion, parts["diff"], rtol=1e-6)
