"""Training losses of ChainFlow-VLA: trajectory, diversity, scorer and diffusion terms.

B batch, K modes, P poses, S Chain stages; trajectories are (x [m], y [m], heading [rad]).

- Trajectory, winner-takes-all L1: m(Y, Y*) = mean_b min_k mean_p sum_c |Y_bkpc - Y*_bpc|,
  plus the same against the long target when given. Over the Chain's stages,
  L <- prev_weight L + m_i + inter_weight div_i (release: prev_weight 0, inter_weight 0, so
  only the last stage counts).
- Diversity: div = -mean_b min_{i,j} d_ij, d_ij = mean_p sum_c |Y_i - Y_j|, with every zero
  entry (the diagonal, exact duplicates) replaced by 1, so div >= -1.
- Scorer: BCE with logits per sub-score against the PDM targets (columns
  [noc, dac, ep, ttc, comfort, ddc, unused]); noc and ddc map 0.5 -> 0, ttc = 2 is masked,
  ep is a soft target; the sum of the six means (optionally with dynamic weights).
- Diffusion: MSE(eps_hat, eps) on the winner mode k* = argmin_k mean_pc |Y_AR,k - Y*| only
  (asymmetric WTA), mean over (B, P, 3).
- Totals: stage I = L_traj + 1 L_scorer; stage II = the paper's 10 L_diff, 20 L_traj on the
  refined proposals, 4 L_scorer, plus the AR trajectory term (`LossWeights`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct
from jax import lax
from jaxtyping import Array, Float, Int

from cfjax.models.scorer import COMFORT, DAC, DDC, EP, NC, TTC

# Columns of the PDM target array (release `compute_pdm_score_losses`).
TARGET_NOC, TARGET_DAC, TARGET_EP, TARGET_TTC, TARGET_COMFORT, TARGET_DDC = range(6)
TTC_INVALID = 2.0


def per_mode_l1(
    proposals: Float[Array, "B K P 3"], target: Float[Array, "B P 3"]
) -> Float[Array, "B K"]:
    """mean_p sum_c |Y_bkpc - Y*_bpc|."""
    return jnp.abs(proposals - target[:, None]).sum(-1).mean(-1)


def min_l1(proposals: Float[Array, "B K P 3"], target: Float[Array, "B P 3"]) -> Float[Array, ""]:
    """Winner-takes-all L1: mean_b min_k mean_p sum_c |Y - Y*|."""
    return per_mode_l1(proposals, target).min(-1).mean()


def diversity(proposals: Float[Array, "B K P 3"]) -> Float[Array, ""]:
    """-mean_b min_{i,j} d_ij with zeros (diagonal, duplicates) set to 1, so in [-1, 0]."""
    d = jnp.abs(proposals[:, :, None] - proposals[:, None, :]).sum(-1).mean(-1)
    d = jnp.where(d == 0, jnp.ones_like(d), d)
    return -d.min(axis=(-2, -1)).mean()


@struct.dataclass
class TrajectoryLoss:
    """loss: the accumulated trajectory loss; min_loss0 / inter_loss0: the first stage's
    min-L1 (both targets) and diversity; min_loss / inter_loss: the last stage's."""

    loss: Float[Array, ""]
    min_loss0: Float[Array, ""]
    inter_loss0: Float[Array, ""]
    min_loss: Float[Array, ""]
    inter_loss: Float[Array, ""]


def trajectory_loss(
    proposal_list: Float[Array, "S B K P 3"],
    target: Float[Array, "B P 3"],
    target_long: Float[Array, "B P 3"] | None = None,
    prev_weight: float = 0.0,
    inter_weight: float = 0.0,
) -> TrajectoryLoss:
    """WTA L1 over the Chain's stages: L_S with L_i = prev_weight L_{i-1} + m_i + iw div_i.

    Closed form: L = sum_i prev_weight^(S-1-i) (m_i + inter_weight div_i).
    """
    m = jax.vmap(min_l1, in_axes=(0, None))(proposal_list, target)
    if target_long is not None:
        m = m + jax.vmap(min_l1, in_axes=(0, None))(proposal_list, target_long)
    div = jax.vmap(diversity)(proposal_list)
    num_stages = proposal_list.shape[0]
    decay = jnp.asarray(prev_weight, m.dtype) ** jnp.arange(num_stages - 1, -1, -1)
    loss = jnp.sum(decay * (m + inter_weight * div))
    return TrajectoryLoss(loss, m[0], div[0], m[-1], div[-1])


def bce_with_logits(logits: Array, targets: Array) -> Array:
    """Elementwise max(x, 0) - x y + log(1 + exp(-|x|)) (torch's stable form)."""
    return jnp.maximum(logits, 0) - logits * targets + jnp.log1p(jnp.exp(-jnp.abs(logits)))


@dataclasses.dataclass(frozen=True)
class DynamicWeighting:
    """Release's optional scorer-loss reweighting (off by default and in the YAMLs):
    w = min(1 + gain relu((threshold - mean sigmoid(logit)) / threshold), maximum), computed
    on detached predictions, for noc, dac, ttc (0.95 / 2 / 4) and progress (0.85 / 1.5 / 3)."""

    threshold: float = 0.95
    gain: float = 2.0
    maximum: float = 4.0
    progress_threshold: float = 0.85
    progress_gain: float = 1.5
    progress_maximum: float = 3.0


@struct.dataclass
class ScorerLoss:
    """The six BCE terms, their dynamic multipliers and the total `final_score_loss`."""

    noc_loss: Float[Array, ""]
    da_loss: Float[Array, ""]
    ttc_loss: Float[Array, ""]
    progress_loss: Float[Array, ""]
    ddc_loss: Float[Array, ""]
    comfort_loss: Float[Array, ""]
    final_score_loss: Float[Array, ""]
    dynamic_weight_noc: Float[Array, ""]
    dynamic_weight_dac: Float[Array, ""]
    dynamic_weight_ttc: Float[Array, ""]
    dynamic_weight_progress: Float[Array, ""]


def _masked_mean(x: Array, valid: Array) -> Array:
    return jnp.sum(jnp.where(valid, x, 0.0)) / jnp.maximum(jnp.sum(valid), 1)


def scorer_loss(
    logits: Float[Array, "B K 6"],
    target_scores: Float[Array, "B K 7"],
    dynamic: DynamicWeighting | None = None,
) -> ScorerLoss:
    """Scorer BCE with the release's target mapping.

    Args:
      logits: (B, K, 6) in `scorer.HEAD_NAMES` order (nc, dac, ttc, ep, ddc, comfort).
      target_scores: (B, K, 7) PDM sub-scores, columns [noc in {0, .5, 1}, dac, ep in [0, 1],
        ttc in {0, 1, 2 = invalid}, comfort, ddc in {0, .5, 1}, unused].
      dynamic: reweighting of noc / dac / ttc / progress (None: all weights 1).
    """
    if logits.shape[-1] != 6 or target_scores.shape[-1] < 6:
        raise ValueError(
            f"scorer_loss: logits {logits.shape} must end in 6 heads and target_scores "
            f"{target_scores.shape} in 7 columns"
        )
    t = target_scores
    noc_t = jnp.where(t[..., TARGET_NOC] == 0.5, 0.0, t[..., TARGET_NOC])
    ddc_t = jnp.where(t[..., TARGET_DDC] == 0.5, 0.0, t[..., TARGET_DDC])
    ttc_t = t[..., TARGET_TTC]
    ttc_valid = ttc_t != TTC_INVALID
    noc = bce_with_logits(logits[..., NC], noc_t).mean()
    dac = bce_with_logits(logits[..., DAC], t[..., TARGET_DAC]).mean()
    ttc = _masked_mean(bce_with_logits(logits[..., TTC], ttc_t), ttc_valid)
    progress = bce_with_logits(logits[..., EP], t[..., TARGET_EP]).mean()
    ddc = bce_with_logits(logits[..., DDC], ddc_t).mean()
    comfort = bce_with_logits(logits[..., COMFORT], t[..., TARGET_COMFORT]).mean()

    one = jnp.ones((), logits.dtype)
    w_noc = w_dac = w_ttc = w_progress = one
    if dynamic is not None:
        prob = jax.nn.sigmoid(lax.stop_gradient(logits))

        def weight(mean_prob, threshold, gain, maximum):
            boost = gain * jax.nn.relu((threshold - mean_prob) / threshold)
            return jnp.minimum(1.0 + boost, maximum)

        d = dynamic
        w_noc = weight(prob[..., NC].mean(), d.threshold, d.gain, d.maximum)
        w_dac = weight(prob[..., DAC].mean(), d.threshold, d.gain, d.maximum)
        w_ttc = weight(_masked_mean(prob[..., TTC], ttc_valid), d.threshold, d.gain, d.maximum)
        w_progress = weight(
            prob[..., EP].mean(), d.progress_threshold, d.progress_gain, d.progress_maximum
        )
    total = w_noc * noc + w_dac * dac + w_ttc * ttc + w_progress * progress + ddc + comfort
    return ScorerLoss(noc, dac, ttc, progress, ddc, comfort, total, w_noc, w_dac, w_ttc, w_progress)


def winner_mode(
    ar_proposals: Float[Array, "B K P 3"], target: Float[Array, "B P 3"]
) -> Int[Array, " B"]:
    """k* = argmin_k mean_{p, c} |Y_AR,k - Y*| on detached proposals (ties: lowest k)."""
    err = jnp.abs(lax.stop_gradient(ar_proposals) - target[:, None]).mean(axis=(-2, -1))
    return jnp.argmin(err, axis=-1)


def diffusion_loss(
    pred_eps: Float[Array, "B K P 3"],
    target_eps: Float[Array, "B K P 3"],
    winner: Int[Array, " B"] | None = None,
) -> Float[Array, ""]:
    """Epsilon MSE on the winner mode only, mean over (B, P, 3); all modes if winner is None."""
    if winner is None:
        return jnp.mean((pred_eps - target_eps) ** 2)
    idx = winner[:, None, None, None]
    pred = jnp.take_along_axis(pred_eps, idx, axis=1)
    target = jnp.take_along_axis(target_eps, idx, axis=1)
    return jnp.mean((pred - target) ** 2)


@dataclasses.dataclass(frozen=True)
class LossWeights:
    """Weights of the total loss.

    trajectory: WTA L1 of the Chain's proposals (`trajectory_loss`).
    diffusion: winner-mode epsilon MSE.
    diffusion_trajectory: WTA L1 of the refined proposals (AR + x0_hat(eps_hat)).
    scorer: `final_score_loss`.
    prev_weight / inter_weight: stage accumulation inside `trajectory_loss`.
    """

    trajectory: float = 1.0
    diffusion: float = 0.0
    diffusion_trajectory: float = 0.0
    scorer: float = 1.0
    prev_weight: float = 0.0
    inter_weight: float = 0.0

    @classmethod
    def stage_one(cls) -> LossWeights:
        """Paper stage I: L_traj + lambda_1 L_scorer, lambda_1 = 1."""
        return cls(trajectory=1.0, scorer=1.0)

    @classmethod
    def stage_two(cls) -> LossWeights:
        """Paper stage II: lambda_2 = 10 (diffusion), lambda_3 = 20 (trajectory of the refined
        proposals), lambda_4 = 4 (scorer); the AR proposals keep their weight-1 WTA term, as
        in the release."""
        return cls(trajectory=1.0, diffusion=10.0, diffusion_trajectory=20.0, scorer=4.0)

    @classmethod
    def release_stage_two(cls) -> LossWeights:
        """The release's stage-2 YAML: trajectory 1, diffusion 10, diffusion trajectory 20,
        final score 1."""
        return cls(trajectory=1.0, diffusion=10.0, diffusion_trajectory=20.0, scorer=1.0)


@struct.dataclass
class TotalLoss:
    """The weighted total and its (unweighted) terms."""

    loss: Float[Array, ""]
    trajectory: TrajectoryLoss
    scorer: ScorerLoss
    diffusion: Float[Array, ""]
    diffusion_trajectory: Float[Array, ""]


def total_loss(
    weights: LossWeights,
    proposal_list: Float[Array, "S B K P 3"],
    target: Float[Array, "B P 3"],
    score_logits: Float[Array, "B K 6"],
    target_scores: Float[Array, "B K 7"],
    target_long: Float[Array, "B P 3"] | None = None,
    pred_eps: Float[Array, "B K P 3"] | None = None,
    target_eps: Float[Array, "B K P 3"] | None = None,
    refined_proposals: Float[Array, "B K P 3"] | None = None,
    winner: Int[Array, " B"] | None = None,
    dynamic: DynamicWeighting | None = None,
) -> TotalLoss:
    """weights.trajectory L_traj + weights.scorer L_scorer + weights.diffusion L_diff
    + weights.diffusion_trajectory m(refined_proposals, Y*).

    `winner` defaults to `winner_mode` of the last Chain stage (the proposals the Flow
    refines). Stage I passes no diffusion inputs; their terms are then 0.
    """
    traj = trajectory_loss(
        proposal_list, target, target_long, weights.prev_weight, weights.inter_weight
    )
    score = scorer_loss(score_logits, target_scores, dynamic)
    zero = jnp.zeros((), traj.loss.dtype)
    diff = zero
    if pred_eps is not None and target_eps is not None:
        if winner is None:
            winner = winner_mode(proposal_list[-1], target)
        diff = diffusion_loss(pred_eps, target_eps, winner)
    diff_traj = zero if refined_proposals is None else min_l1(refined_proposals, target)
    loss = (
        weights.trajectory * traj.loss
        + weights.scorer * score.final_score_loss
        + weights.diffusion * diff
        + weights.diffusion_trajectory * diff_traj
    )
    return TotalLoss(loss, traj, score, diff, diff_traj)


def selection_metrics(
    final_scores: Float[Array, "B K"], predicted_scores: Float[Array, "B K"]
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """(score, best_score): mean_b PDM of the chosen mode, mean_b max_k PDM (metrics only)."""
    chosen = jnp.argmax(predicted_scores, axis=-1)
    score = jnp.take_along_axis(final_scores, chosen[:, None], axis=1)[:, 0].mean()
    return score, final_scores.max(-1).mean()
