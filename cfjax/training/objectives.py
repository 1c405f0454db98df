"""The two training objectives of ChainFlow-VLA, with online PDM targets for the scorer.

Both are `loss_fn(model, batch, key) -> (loss, terms)` for `cfjax.training.state`.
The scorer's targets are the PDM sub-scores of every candidate of every sample, computed by
the JAX PDM score inside the jitted step (no host round trip; REFERENCE.md section 4):

    stage I : L = L_traj(Chain) + 1 L_scorer(proposals)
    stage II: L = 1 L_traj(Chain) + 10 L_diff(winner mode) + 20 L_traj(AR + x0_hat)
                  + 4 L_scorer(AR + x0_hat)

In stage II the scorer sees the proposals rebuilt from the one-step x0 estimate at the
sample's random t, as the release does, not full DDIM samples.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from cfjax import diffusion
from cfjax.data.loader import to_pdm_scene
from cfjax.metrics.pdm import pdm_score
from cfjax.models import losses as L
from cfjax.models.chainflow import ChainFlow


def pdm_targets(batch: dict, candidates: Float[Array, "B K P 3"]) -> Float[Array, "B K 7"]:
    """[nc, dac, ep, ttc, comfort, ddc, 0] of every candidate (the release's column order).

    A batch that carries PDM-Closed's 41 stored reference states (a packed NAVSIM set's
    `reference_states` (B, 41, 11)) scores EP against them, as navsim does; a synthetic-world
    batch has only the 8 reference poses, which are simulated like a candidate."""
    result = pdm_score(to_pdm_scene(batch), jax.lax.stop_gradient(candidates),
                       reference_states=batch.get("reference_states"))  # fmt: skip
    cols = [result.nc, result.dac, result.ep, result.ttc, result.comfort, result.ddc]
    return jnp.stack(cols + [jnp.zeros_like(result.nc)], -1)


def _fixed_targets(batch, candidates):
    # Without online targets (benchmarking their cost): all sub-scores 1.
    return jnp.ones(candidates.shape[:2] + (7,), candidates.dtype)


def _terms(total: L.TotalLoss, extra: dict[str, Array]) -> dict[str, Array]:
    return {
        "traj": total.trajectory.loss,
        "scorer": total.scorer.final_score_loss,
        "diffusion": total.diffusion,
        "refined_traj": total.diffusion_trajectory,
        **extra,
    }


def stage_one_loss(model: ChainFlow, batch: dict, key: jax.Array, online_targets: bool = True):
    """Chain WTA L1 (+ long target) and the scorer's BCE on the Chain's proposals."""
    scene, ego = model.encode(batch)
    chain = model.propose(batch, scene, ego, dropout_key=key)
    proposals = chain.proposals
    targets = (pdm_targets if online_targets else _fixed_targets)(batch, proposals)
    logits = model.score(proposals, scene, ego, *_vlm(batch)).logits
    total = L.total_loss(
        L.LossWeights.stage_one(), chain.proposal_list, batch["expert"], logits, targets,
        target_long=batch["expert_long"],
    )  # fmt: skip
    return total.loss, _terms(total, {"target_pdms_mean": _pdms(targets)})


def stage_two_loss(model: ChainFlow, batch: dict, key: jax.Array, online_targets: bool = True):
    """Everything trains: Chain, Flow (winner-mode eps (or y0) MSE, x0-hat L1), scorer."""
    k_drop, k_t, k_eps = jax.random.split(key, 3)
    scene, ego = model.encode(batch)
    chain = model.propose(batch, scene, ego, dropout_key=k_drop)
    proposals = chain.proposals
    flow = model.flow
    schedule = diffusion.scaled_linear_schedule(flow.config.num_train_timesteps)
    b = proposals.shape[0]
    t = diffusion.sample_timesteps(k_t, b, flow.config.num_train_timesteps)
    noise = jax.random.normal(k_eps, proposals.shape, proposals.dtype)
    out = flow.train_forward(
        batch["expert"], proposals, batch["ego_status"], model.context(batch, scene), noise, t,
        schedule,
    )  # fmt: skip
    refined = out.decoded
    targets = (pdm_targets if online_targets else _fixed_targets)(batch, refined)
    logits = model.score(refined, scene, ego, *_vlm(batch)).logits
    total = L.total_loss(
        L.LossWeights.stage_two(), chain.proposal_list, batch["expert"], logits, targets,
        target_long=batch["expert_long"], pred_eps=out.denoiser_pred,
        target_eps=out.denoiser_target, refined_proposals=refined,
    )  # fmt: skip
    return total.loss, _terms(total, {"target_pdms_mean": _pdms(targets)})


def _vlm(batch: dict) -> tuple:
    """(vlm_hidden, vlm_mask) of the batch, or Nones: the scorer reads them only with
    `serial_vlm_context`, and `ChainFlow.score` drops them otherwise."""
    return batch.get("vlm_hidden"), batch.get("vlm_mask")


def _pdms(targets: Float[Array, "B K 7"]) -> Float[Array, ""]:
    nc, dac, ep, ttc, comfort = (targets[..., i] for i in range(5))
    return jnp.mean(nc * dac * (5 * ep + 5 * ttc + 2 * comfort) / 12)
