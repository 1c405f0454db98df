"""The NAVSIM v1.1 PDM score, vectorised over (scene, candidate) and jit-able.

    PDMS = NC * DAC * (5 EP + 5 TTC + 2 C + 0 DDC) / 12

`pdm_score(scenes, candidates)` simulates every candidate (B, K, 8, 3) and the scene's
PDM-Closed reference with the LQR tracker, scores all of them on the 41 simulated states and
normalises each candidate's progress by the best of {reference, candidate}, exactly as NAVSIM
scores the pair (index 0 = PDM-Closed, index 1 = yours) for every submitted trajectory.
NAVSIM's behaviour is reproduced, not corrected: t = 0 is scored; areas use strict
containment and collisions count touching; the ignore lists are sticky and separate for NC
and TTC; angles are taken from the rear axle; a stopped track's speed is its first-seen one;
an agent exactly on the heading line gets a NaN relative angle (`PDMConfig`).

The parts: `areas` (ego areas with their culling tiers), `collisions` (NC / TTC with agent
culling), `comfort`, `tracker`; this module holds the aggregate.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct
from jaxtyping import Array, Bool, Float, Int, Real

from cfjax.kinematics import EGO_REAR_AXLE_TO_CENTER, global_to_local, rotation
from cfjax.metrics.areas import (  # noqa: F401  (private names kept importable from here)
    _first_true,
    _near_polygons,
    _window_boxes,
    ego_areas,
    ego_areas_batch,
    ego_areas_culled,
    isin,
    per_proposal,
)
from cfjax.metrics.collisions import (  # noqa: F401
    _agent_corners,
    _agent_extent,
    _first_hits,
    _near_agents,
    collisions_batch,
    no_at_fault_collision,
    relative_angle_deg,
    time_to_collision,
)
from cfjax.metrics.comfort import comfort_score
from cfjax.metrics.config import PDMConfig
from cfjax.metrics.geometry import project_onto_polyline
from cfjax.metrics.scene import DRIVABLE_LAYERS, LANE_LAYERS, PDMScene  # noqa: F401
from cfjax.metrics.tracker import simulate_trajectory, track_proposal
from cfjax.validation import annotated_fields, check_arrays

# The names the single-module layout had, kept importable from here.
_isin = isin
_per_proposal = per_proposal
_ego_areas_batch = ego_areas_batch
_collisions_batch = collisions_batch
_relative_angle_deg = relative_angle_deg


@struct.dataclass
class PDMResult:
    """Sub-scores per (scene, candidate), all (B, K); invalid candidates score 0 everywhere.

    nc {0, 0.5, 1}, dac {0, 1}, ddc {0, 0.5, 1}, ttc {0, 1}, ep [0, 1], comfort {0, 1},
    pdms = nc * dac * (5 ep + 5 ttc + 2 comfort) / 12; progress_raw [m] along the route
    before weighting; collision_time / ttc_time: first step (0..40) of an at-fault collision /
    TTC violation, inf if none; valid: the candidate's poses were finite.
    """

    nc: Float[Array, "B K"]
    dac: Float[Array, "B K"]
    ddc: Float[Array, "B K"]
    ttc: Float[Array, "B K"]
    ep: Float[Array, "B K"]
    comfort: Float[Array, "B K"]
    pdms: Float[Array, "B K"]
    progress_raw: Float[Array, "B K"]
    collision_time: Float[Array, "B K"]
    ttc_time: Float[Array, "B K"]
    valid: Bool[Array, "B K"]


def driving_direction_compliance(
    states: Float[Array, "41 11"], oncoming: Bool[Array, "41"], config: PDMConfig = PDMConfig()
) -> Float[Array, ""]:
    """DDC: the largest distance the box centre travels against traffic in any 1 s window.

    s_t = |c_t - c_{t-1}| where oncoming at t (s_0 = 0); m = max_t sum_{t-10..t} s; DDC = 1 if
    m < 2 m, 0.5 if m < 6 m, else 0.
    """
    h = states[:, 2]
    centre = states[:, :2] + EGO_REAR_AXLE_TO_CENTER * jnp.stack([jnp.cos(h), jnp.sin(h)], -1)
    step = jnp.linalg.norm(jnp.diff(centre, axis=0), axis=-1)
    step = jnp.concatenate([jnp.zeros_like(step[:1]), step]) * oncoming
    n = states.shape[0]
    t = jnp.arange(n)
    window = (t[None, :] <= t[:, None]) & (t[None, :] >= t[:, None] - config.ddc_horizon_steps)
    m = jnp.max(window.astype(step.dtype) @ step)
    return jnp.where(m < config.ddc_compliance, 1.0, jnp.where(m < config.ddc_violation, 0.5, 0.0))


def _proposal_metrics(scene: PDMScene, states: Float[Array, "41 11"], areas, config: PDMConfig):
    """The per-proposal quantities of one scene other than NC / TTC (`_collisions`)."""
    _, non_drivable, oncoming, _ = areas
    dac = 1.0 - jnp.any(non_drivable).astype(states.dtype)
    h = states[:, 2]
    centre = states[:, :2] + EGO_REAR_AXLE_TO_CENTER * jnp.stack([jnp.cos(h), jnp.sin(h)], -1)
    proj = project_onto_polyline(
        centre[jnp.asarray([0, -1])], scene.centerline[:, :2], scene.centerline_mask
    )
    return {
        "dac": dac,
        "ddc": driving_direction_compliance(states, oncoming, config).astype(states.dtype),
        "comfort": comfort_score(states),
        "progress_raw": jnp.maximum(proj[1] - proj[0], 0.0),
    }


def proposal_metrics(
    scenes: PDMScene, states: Float[Array, "B N 41 11"], config: PDMConfig = PDMConfig()
) -> dict[str, Float[Array, "B N"]]:
    """Per-proposal nc, dac, ddc, ttc, comfort, progress_raw, collision_time, ttc_time.

    The ego areas (`areas.ego_areas_batch`) and NC / TTC (`collisions.collisions_batch`)
    test only the map rings and agents that can matter, with exact fallbacks behind
    lax.cond: the result never depends on the performance settings of `PDMConfig`, only the
    time does.
    """
    areas = ego_areas_batch(scenes, states, config)
    per_scene = jax.vmap(_proposal_metrics, in_axes=(None, 0, 0, None))
    metrics = jax.vmap(per_scene, in_axes=(0, 0, 0, None))(scenes, states, areas, config)
    return {**metrics, **collisions_batch(scenes, states, areas, config)}


def combine_scores(
    candidate: dict[str, Float[Array, "B K"]],
    reference: dict[str, Float[Array, "... B"]],
    config: PDMConfig = PDMConfig(),
) -> dict[str, Float[Array, "B K"]]:
    """EP per (reference, candidate) pair and PDMS.

    w = raw * NC * DAC; m = max(w_ref, w_cand); EP = w / m if m > 5 m, else 1 (0 where
    NC * DAC = 0). PDMS = NC * DAC * (5 EP + 5 TTC + 2 C + 0 DDC) / 12.
    """
    mult = candidate["nc"] * candidate["dac"]
    weighted = candidate["progress_raw"] * mult
    ref_weighted = reference["progress_raw"] * reference["nc"] * reference["dac"]
    best = jnp.maximum(weighted, ref_weighted[:, None])
    above = best > config.progress_threshold
    ep = jnp.where(above, weighted / jnp.where(above, best, 1.0), jnp.where(mult == 0, 0.0, 1.0))
    weights = (config.weight_progress, config.weight_ttc, config.weight_comfort)
    weights += (config.weight_ddc,)
    total = (
        weights[0] * ep
        + weights[1] * candidate["ttc"]
        + weights[2] * candidate["comfort"]
        + weights[3] * candidate["ddc"]
    )
    return {**candidate, "ep": ep, "pdms": mult * total / sum(weights)}


def pdm_score_states(
    scenes: PDMScene,
    states: Float[Array, "B K 41 11"],
    reference_states: Float[Array, "B 41 11"],
    valid: Bool[Array, "B K"] | None = None,
    config: PDMConfig = PDMConfig(),
) -> PDMResult:
    """Score already simulated candidate states beside the simulated reference."""
    all_states = jnp.concatenate([reference_states[:, None], states], axis=1)
    metrics = proposal_metrics(scenes, all_states, config)
    reference = {k: v[:, 0] for k, v in metrics.items()}
    candidate = {k: v[:, 1:] for k, v in metrics.items()}
    scores = combine_scores(candidate, reference, config)
    if valid is None:
        valid = jnp.ones(states.shape[:2], bool)
    out = {}
    for name in ("nc", "dac", "ddc", "ttc", "ep", "comfort", "pdms", "progress_raw"):
        out[name] = jnp.where(valid, scores[name], 0.0)
    for name in ("collision_time", "ttc_time"):
        out[name] = jnp.where(valid, scores[name], jnp.inf)
    return PDMResult(valid=valid, **out)


def _scene_finite(scenes: PDMScene) -> Bool[Array, " B"]:
    """Per scene: every float field is finite (padding included, see `PDMScene.validate`)."""
    ok = jnp.ones(scenes.initial_state.shape[:1], bool)
    for name in _SCENE_FLOAT_FIELDS:
        value = getattr(scenes, name)
        ok &= jnp.all(jnp.isfinite(value.reshape(value.shape[0], -1)), axis=-1)
    return ok


_SCENE_FLOAT_FIELDS = (
    "initial_state",
    "polygon_vertices",
    "centerline",
    "agent_box",
    "agent_velocity",
    "reference_poses",
)


def _scene_row(annotation):
    """A `PDMScene` field's annotation with its batch "..." made the score's (B,)."""
    return annotation.dtype[Array, "B " + annotation.dim_str.removeprefix("...").strip()]


def check_pdm_inputs(
    scenes: PDMScene,
    candidates: Float[Array, "B K 8 3"],
    knot_times: Real[Array, "B 9"] | None = None,
    query_times: Real[Array, "B 41"] | None = None,
    reference_states: Float[Array, "B 41 11"] | None = None,
) -> None:
    """`pdm_score`'s input checks: dtypes and shapes (B shared), then the scene's values.

    Candidates may hold NaN / inf (such a candidate scores 0 with valid = False); every other
    float must be finite. Value checks run only on concrete arrays (not under jit).
    """
    fields = {"candidates": (candidates, Float[Array, "B K 8 3"])}
    for name, ann in annotated_fields(PDMScene).items():  # one scene per row: batch (B,)
        fields[f"scenes.{name}"] = (getattr(scenes, name), _scene_row(ann))
    if scenes.polygon_object is not None:
        fields["scenes.polygon_object"] = (scenes.polygon_object, Int[Array, "B P"])
    if knot_times is not None:
        fields["knot_times"] = (knot_times, Real[Array, "B 9"])
    if query_times is not None:
        fields["query_times"] = (query_times, Real[Array, "B 41"])
    finite = [f"scenes.{n}" for n in _SCENE_FLOAT_FIELDS]
    if reference_states is not None:
        fields["reference_states"] = (reference_states, Float[Array, "B 41 11"])
        finite.append("reference_states")
    check_arrays("pdm_score", fields, finite=finite)
    scenes.validate()


def pdm_score(
    scenes: PDMScene,
    candidates: Float[Array, "B K 8 3"],
    knot_times: Real[Array, "B 9"] | None = None,
    query_times: Real[Array, "B 41"] | None = None,
    config: PDMConfig = PDMConfig(),
    check: bool = True,
    reference_states: Float[Array, "B 41 11"] | None = None,
) -> PDMResult:
    """NAVSIM v1.1 PDM score of K candidates per scene, (B, K) everywhere.

    candidates: 8 poses (x, y, heading) at 0.5 .. 4 s in the rear-axle frame at t = 0, in the
    scene's frame convention, a float dtype. Each candidate and `scenes.reference_poses` are
    simulated (interpolation + LQR + bicycle) from `scenes.initial_state`, then scored; a
    candidate with any non-finite pose scores 0 everywhere and has valid = False, and so does
    every candidate of a scene with a non-finite float (padding included). knot_times /
    query_times [us] default to the ideal 0.5 s / 0.1 s grid (see `interpolate_proposal`).
    check: run `check_pdm_inputs` first (dtypes and shapes at trace time; the scene's values
    too when the inputs are concrete, i.e. outside jit); False skips it. Jit with
    `jax.jit(pdm_score, static_argnames=("config", "check"))`; all shapes are static.
    reference_states: PDM-Closed's own 41 states (0 .. 4 s at 0.1 s, the scene's frame), as
    a NAVSIM metric cache stores them; given, they are tracked as navsim tracks its proposal
    0, instead of simulating `scenes.reference_poses` (8 poses, which move the reference's
    progress, and so every candidate's EP, by up to 3.4e-3 on the bridge fixture).
    """
    if candidates.ndim != 4 or candidates.shape[-2:] != (8, 3):
        raise ValueError(f"pdm_score: candidates must be (B, K, 8, 3), got {candidates.shape}")
    if check:
        check_pdm_inputs(scenes, candidates, knot_times, query_times, reference_states)
    valid = jnp.all(jnp.isfinite(candidates), axis=(-2, -1)) & _scene_finite(scenes)[:, None]
    if reference_states is not None:
        valid &= jnp.all(jnp.isfinite(reference_states), axis=(-2, -1))[:, None]
    candidates = jnp.where(valid[..., None, None], candidates, 0.0)
    init = scenes.initial_state[:, None]
    kt = None if knot_times is None else knot_times[:, None]
    qt = None if query_times is None else query_times[:, None]
    if reference_states is None:
        poses = jnp.concatenate([scenes.reference_poses[:, None], candidates], axis=1)
        all_states = simulate_trajectory(init, poses, kt, qt, config.tracker)
        return pdm_score_states(scenes, all_states[:, 1:], all_states[:, 0], valid, config)
    states = simulate_trajectory(init, candidates, kt, qt, config.tracker)
    reference, _ = track_proposal(scenes.initial_state, reference_states, config.tracker)
    return pdm_score_states(scenes, states, reference, valid, config)


def recentre(scene: PDMScene) -> tuple[PDMScene, Float[Array, "... 3"]]:
    """Move a global-frame scene into the ego's rear-axle frame at t = 0.

    Returns (scene in the ego frame, origin = the global ego pose). Do it in float64 before a
    cast to float32: UTM-size coordinates have 0.06 m resolution in float32. Body-frame
    quantities (ego velocities, accelerations) and `reference_poses` are unchanged; agent
    velocities are rotated.
    """
    origin = scene.initial_state[..., :3]

    def to_local(poses, extra_dims):
        o = origin.reshape(origin.shape[:-1] + (1,) * extra_dims + (3,))
        return global_to_local(poses, o)

    def points_to_local(xy, extra_dims):
        padded = jnp.concatenate([xy, jnp.zeros_like(xy[..., :1])], -1)
        return to_local(padded, extra_dims)[..., :2]

    box = scene.agent_box
    box_local = jnp.concatenate([to_local(box[..., :3], 2), box[..., 3:]], -1)
    rot_t = jnp.swapaxes(rotation(origin[..., 2]), -1, -2)
    rot_t = rot_t.reshape(rot_t.shape[:-2] + (1, 1, 2, 2))
    velocity = jnp.einsum("...ij,...j->...i", rot_t, scene.agent_velocity)
    state = scene.initial_state.at[..., :3].set(0.0)
    local = scene.replace(
        initial_state=state,
        polygon_vertices=points_to_local(scene.polygon_vertices, 2),
        centerline=to_local(scene.centerline, 1),
        agent_box=box_local,
        agent_velocity=velocity,
    )
    return local, origin


__all__ = [
    "PDMConfig",
    "PDMResult",
    "combine_scores",
    "driving_direction_compliance",
    "ego_areas",
    "ego_areas_culled",
    "no_at_fault_collision",
    "check_pdm_inputs",
    "pdm_score",
    "pdm_score_states",
    "proposal_metrics",
    "recentre",
    "time_to_collision",
]
