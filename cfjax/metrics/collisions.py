"""Collisions of the PDM score: no at-fault collision (NC) and time to collision (TTC).

Per proposal, the ego box of each of the 41 simulated steps is tested against every agent box
of the matching observation step (separating axes; touching counts, shapely `intersects`).
NAVSIM walks the contacts in time order with sticky ignore lists; here an agent counts
exactly when its first contact counts (`_first_hits`), so each score is one first-hit
reduction per agent. `collisions_batch` (the one `pdm_score` uses) tests only the agents of a
scene that can meet one of its proposals, with an exact fallback behind `lax.cond`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool, Float, Int

from cfjax.kinematics import box_corners, ego_box_corners
from cfjax.metrics.areas import first_true, isin
from cfjax.metrics.config import PDMConfig
from cfjax.metrics.geometry import boxes_intersect, segment_intersects_box
from cfjax.metrics.scene import AGENT_TYPES, NUM_OBSERVATION_STEPS, PDMScene


def relative_angle_deg(
    pose: Float[Array, "... 3"], point: Float[Array, "... 2"], nan_quirk: bool = True
) -> Float[Array, "..."]:
    """arccos(heading . (point - pose) / |point - pose|) in degrees, nuPlan's helper.

    With `nan_quirk` (NAVSIM's behaviour) the dot products are rounded as numpy rounds them
    (`_numpy_dot2`), and the angle is NaN when the point is on the pose or the dot product
    rounds above 1, as it can for a point exactly on the heading line: such a point is
    neither ahead nor behind. Without, the dot product is clipped to [-1, 1].
    """
    d = point - pose[..., :2]
    if nan_quirk:
        # The barrier hides that the norm is one value per row: XLA rewrites division by a
        # broadcast (or a square root) as multiplication by a reciprocal, which rounds
        # differently from numpy's division.
        norm = jnp.sqrt(_numpy_dot2(d, d))
        unit = d / lax.optimization_barrier(jnp.stack([norm, norm], -1))
    else:
        unit = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
    heading = jnp.stack([jnp.cos(pose[..., 2]), jnp.sin(pose[..., 2])], -1)
    if nan_quirk:
        dot = _numpy_dot2(heading, unit)
    else:
        dot = jnp.clip(heading[..., 0] * unit[..., 0] + heading[..., 1] * unit[..., 1], -1, 1)
    return jnp.degrees(jnp.arccos(dot))


def _numpy_dot2(a: Float[Array, "... 2"], b: Float[Array, "... 2"]) -> Float[Array, "..."]:
    """a . b rounded as numpy's `dot` / `linalg.norm` of 2-vectors round it with OpenBLAS's
    Haswell-class x86-64 kernel: fma(a1, b1, a0 b0). The barrier keeps a0 b0 a rounded
    product, and XLA's CPU and GPU backends contract the remaining multiply-add into that fma.
    The rounding is the BLAS kernel's, so it depends on the host numpy runs on: on an AMD EPYC
    host OpenBLAS picks a kernel that rounds the plain sum a0 b0 + a1 b1 (seen for 4,000 of
    4,000 UTM-size dot products, 11 % of which differ from the fma in the last bit). cfjax
    keeps one rounding everywhere, the fma; NAVSIM run on such a host can differ from it, and
    from itself elsewhere, for agents exactly on the ego's heading line."""
    first = lax.optimization_barrier(a[..., 0] * b[..., 0])
    return a[..., 1] * b[..., 1] + first


def _agent_corners(scene: PDMScene) -> Float[Array, "A 51 4 2"]:
    box = scene.agent_box
    return box_corners(box[..., 0], box[..., 1], box[..., 2], box[..., 3], box[..., 4])


def _first_seen_speed(scene: PDMScene) -> Float[Array, "... A"]:
    """|v| at each agent's first present step (nuPlan keeps the first-seen object)."""
    first = jnp.argmax(scene.agent_present, axis=-1)
    vel = jnp.take_along_axis(scene.agent_velocity, first[:, None, None], axis=-2)[:, 0]
    return jnp.hypot(vel[..., 0], vel[..., 1])


def _first_hits(hits: Bool[Array, "E A"]) -> tuple[Bool[Array, "... A"], Int[Array, "... A"]]:
    """(any hit, index of the first hit) per agent over events in the official order.

    Why no scan over events: the official sticky ignore list adds an agent after its first
    not-at-fault (not-violating) contact, and an at-fault contact already set the score, so an
    agent counts exactly when its first contact counts, at that contact's time.
    """
    n = hits.shape[0]
    # A min over indices: XLA's CPU argmax (a variadic reduce) is several times slower.
    first = jnp.min(jnp.where(hits, jnp.arange(n)[:, None], n), axis=0)
    return first < n, jnp.minimum(first, n - 1)


def no_at_fault_collision(
    scene: PDMScene,
    states: Float[Array, "41 11"],
    at_fault_lateral: Bool[Array, "41"],
    config: PDMConfig = PDMConfig(),
    agent_corners: Float[Array, "A 51 4 2"] | None = None,
    overlap: Bool[Array, "41 A"] | None = None,
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """NC and the first at-fault step for one proposal.

    Types in order: stopped ego; stopped track (static class or first-seen speed <= 0.05);
    agent behind (> 150 deg from the rear axle); front bumper FL-FR meets the agent; lateral.
    At fault: stopped track, front, or lateral with `at_fault_lateral` (multiple lanes or
    off-road). Not-at-fault contacts are ignored at later steps, so an agent counts when its
    first contact is at fault (`_first_hits`). `overlap` (T, A): the ego box of each step
    meets the present agent's box of that step, if already computed.
    """
    n = states.shape[0]
    dtype = states.dtype
    corners = ego_box_corners(states[:, :3])  # (T, 4, 2)
    if agent_corners is None:
        agent_corners = _agent_corners(scene)
    agents = jnp.swapaxes(agent_corners[:, :n], 0, 1)  # (T, A, 4, 2)
    if overlap is None:  # else given: TTC's at f = 0 (`_ttc_overlap`), the same boxes
        present = jnp.swapaxes(scene.agent_present[:, :n], 0, 1) & scene.agent_valid[None]
        overlap = boxes_intersect(corners[:, None], agents) & present  # (T, A)

    hit, t_hit = _first_hits(overlap)
    # The collision type is needed only at each agent's first contact.
    agent = jnp.arange(t_hit.shape[0])
    ego = states[t_hit]  # (A, 11)
    ego_speed = jnp.hypot(ego[:, 3], ego[:, 4])
    ego_stopped = ego_speed <= config.collision_stopped_speed
    track_stopped = (~scene.agent_is_dynamic) | (
        _first_seen_speed(scene) <= config.collision_stopped_speed
    )
    behind = (
        relative_angle_deg(ego[:, :3], scene.agent_box[agent, t_hit, :2], config.nan_relative_angle)
        > config.behind_deg
    )
    bumper = corners[t_hit]  # (A, 4, 2)
    front = segment_intersects_box(bumper[:, 0], bumper[:, 3], agents[t_hit, agent])
    lateral = at_fault_lateral[t_hit]
    at_fault = ~ego_stopped & (track_stopped | (~behind & (front | lateral)))
    value = jnp.where(
        isin(scene.agent_type, AGENT_TYPES), 0.0, config.static_collision_score
    ).astype(dtype)
    counted = hit & at_fault
    nc = jnp.min(jnp.where(counted, value, 1.0))
    first = jnp.min(jnp.where(counted, t_hit.astype(dtype), jnp.inf))
    return nc, first


def time_to_collision(
    scene: PDMScene,
    states: Float[Array, "41 11"],
    risky_area: Bool[Array, "41"],
    config: PDMConfig = PDMConfig(),
    agent_corners: Float[Array, "A 51 4 2"] | None = None,
    overlap: Bool[Array, "41 F A"] | None = None,
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """TTC in {0, 1} and the first violating step for one proposal.

    For step t and look-ahead f, the ego box translated by speed (cos h, sin h) 0.1 f meets
    the agent box of observation t + f. Skipped if speed < 5e-3 or the agent is on the TTC
    ignore list. Violation if the agent's centroid at t + f is ahead (< 30 deg from the rear
    axle at t) or, where `risky_area` (multiple lanes, off-road, rear axle in an
    intersection), not behind (<= 150 deg); otherwise the agent is ignored from then on.
    With the sticky list over the (t, f) pairs in the official order, an agent counts when
    its first contact violates (`_first_hits`). `overlap`: `_ttc_overlap`, if already computed.
    """
    n = states.shape[0]
    dtype = states.dtype
    future = jnp.asarray(config.ttc_future_steps)
    speed = jnp.hypot(states[:, 3], states[:, 4])
    obs_idx = jnp.minimum(jnp.arange(n)[:, None] + future[None, :], NUM_OBSERVATION_STEPS - 1)
    if overlap is None:
        overlap = _ttc_overlap(scene, states, config, agent_corners)
    overlap = overlap & (speed >= config.ttc_stopped_speed)[:, None, None]

    n_f = future.shape[0]
    hit, event = _first_hits(overlap.reshape(n * n_f, -1))
    # Ahead / behind are needed only at each agent's first contact (t, f).
    t_hit, f_hit = event // n_f, event % n_f
    agent = jnp.arange(event.shape[0])
    centre = scene.agent_box[agent, obs_idx[t_hit, f_hit], :2]  # (A, 2)
    angle = relative_angle_deg(states[t_hit, :3], centre, config.nan_relative_angle)
    ahead = angle < config.ahead_deg
    behind = angle > config.behind_deg
    counted = hit & (ahead | (risky_area[t_hit] & ~behind))
    ttc = 1.0 - jnp.any(counted).astype(dtype)
    first = jnp.min(jnp.where(counted, t_hit.astype(dtype), jnp.inf))
    return ttc, first


def _ttc_overlap(
    scene: PDMScene,
    states: Float[Array, "41 11"],
    config: PDMConfig,
    agent_corners: Float[Array, "A 51 4 2"] | None = None,
) -> Bool[Array, "41 F A"]:
    """TTC's contacts before its speed test: the ego box of step t shifted by its velocity
    x 0.1 f meets the present agent's box of observation t + f, per look-ahead f."""
    n = states.shape[0]
    dtype = states.dtype
    future = jnp.asarray(config.ttc_future_steps)
    corners = ego_box_corners(states[:, :3])  # (T, 4, 2)
    speed = jnp.hypot(states[:, 3], states[:, 4])
    h = states[:, 2]
    velocity = speed[:, None] * jnp.stack([jnp.cos(h), jnp.sin(h)], -1)  # (T, 2)
    shift = velocity[:, None, :] * (future.astype(dtype) * 0.1)[None, :, None]  # (T, F, 2)
    ego = corners[:, None] + shift[:, :, None, :]  # (T, F, 4, 2)
    obs_idx = jnp.minimum(jnp.arange(n)[:, None] + future[None, :], NUM_OBSERVATION_STEPS - 1)
    if agent_corners is None:
        agent_corners = _agent_corners(scene)
    agents = jnp.moveaxis(agent_corners[:, obs_idx], 0, 2)  # (T, F, A, 4, 2)
    present = jnp.moveaxis(scene.agent_present[:, obs_idx], 0, 2) & scene.agent_valid[None, None]
    return boxes_intersect(ego[:, :, None], agents) & present  # (T, F, A)


def _collisions(
    scene: PDMScene, states: Float[Array, "41 11"], areas, config: PDMConfig, agent_corners=None
) -> dict[str, Float[Array, ""]]:
    """NC and TTC (with their first steps) of one proposal.

    Why NC takes TTC's contacts at f = 0: the shift is then velocity x 0 = +-0, so the ego
    corners are NC's (x + 0 = x, up to the sign of a zero, which no comparison sees) and the
    agent boxes are those of step t: the same test, computed once.
    """
    multiple_lanes, non_drivable, _, in_intersection = areas
    # The barrier keeps the contacts one materialised array: fused into both consumers, the
    # separating-axis tests were computed twice (NC's f = 0 slice and TTC's first hits).
    overlap = lax.optimization_barrier(_ttc_overlap(scene, states, config, agent_corners))
    f0 = config.ttc_future_steps.index(0) if 0 in config.ttc_future_steps else None
    nc_overlap = None if f0 is None or states.shape[0] > NUM_OBSERVATION_STEPS else overlap[:, f0]
    lateral = multiple_lanes | non_drivable
    nc, collision_time = no_at_fault_collision(
        scene, states, lateral, config, agent_corners, nc_overlap
    )
    risky = multiple_lanes | non_drivable | in_intersection
    ttc, ttc_time = time_to_collision(scene, states, risky, config, agent_corners, overlap)
    return {"nc": nc, "collision_time": collision_time, "ttc": ttc, "ttc_time": ttc_time}


_AGENT_FIELDS = ("agent_box", "agent_velocity", "agent_present", "agent_type", "agent_is_dynamic")
_AGENT_MARGIN = 1e-2  # m, see `_near_agents`


def _agent_extent(
    scene: PDMScene, corners: Float[Array, "... A 51 4 2"]
) -> tuple[Float[Array, "... A 2"], Float[Array, "... A 2"]]:
    """Bounding box of each agent's box over every step it is present (inf if never)."""
    present = scene.agent_present[..., None, None]
    lo = jnp.min(jnp.where(present, corners, jnp.inf), axis=(-3, -2))
    hi = jnp.max(jnp.where(present, corners, -jnp.inf), axis=(-3, -2))
    return lo, hi


def _near_agents(
    extent, valid: Bool[Array, " A"], states: Float[Array, "41 11"], config: PDMConfig
) -> Bool[Array, " A"]:
    """Agents that can meet the proposal: their extent meets the ego's swept box, grown by
    the farthest TTC look-ahead shift (speed x 0.1 s x max f) and `_AGENT_MARGIN` (so that a
    box left out is apart by more than the rounding of the separating-axis test)."""
    corners = ego_box_corners(states[:, :3])  # (T, 4, 2)
    speed = jnp.hypot(states[:, 3], states[:, 4])
    reach = jnp.max(speed) * 0.1 * max(config.ttc_future_steps) + _AGENT_MARGIN
    lo = corners.min(axis=(0, 1))[None] - reach  # (1, 2) against the (A, 2) extents
    hi = corners.max(axis=(0, 1))[None] + reach
    near = jnp.all(hi >= extent[0], axis=-1) & jnp.all(lo <= extent[1], axis=-1)
    return near & valid


def collisions_batch(scenes: PDMScene, states, areas, config: PDMConfig):
    """`_collisions` for every proposal, over only the agents of each scene that can meet
    one of its proposals (`_near_agents`); an agent left out meets no ego box, so it changes
    neither score. The near agents are tested `config.agents_per_scene` at a time, in a loop
    of passes (one pass unless some scene has more), and the passes combined by `min`: every
    score is a min (NC, the first steps) or 1 - any (TTC) over agents.
    Why per scene and not per proposal: the agent-only terms (corners, normals, projections)
    are then computed once per scene, not once per proposal. Why a loop of passes and not a
    lax.cond to every agent: the collision tests are then traced and compiled once.
    """
    n_agents = scenes.agent_type.shape[-1]
    corners = _agent_corners(scenes)  # (B, A, 51, 4, 2)

    def over(scene, agent_corners):
        fn = jax.vmap(_collisions, in_axes=(None, 0, 0, None, None))
        fn = jax.vmap(fn, in_axes=(0, 0, 0, None, 0))
        return fn(scene, states, areas, config, agent_corners)

    k = config.agents_per_scene
    if k is None or k >= n_agents:
        return over(scenes, corners)
    extent = _agent_extent(scenes, corners)
    per_scene = jax.vmap(_near_agents, in_axes=(None, None, 0, None))
    near = jax.vmap(per_scene, in_axes=(0, 0, 0, None))(extent, scenes.agent_valid, states, config)
    near = jnp.any(near, axis=1)  # (B, A)
    n_passes = -(-n_agents // k)
    padded = jnp.pad(near, ((0, 0), (0, n_passes * k - n_agents)))  # never picked
    pick_all, n_near = first_true(padded, n_passes * k)  # (B, passes * k), unused -> >= A

    def one_pass(i, best):
        pick = lax.dynamic_slice_in_dim(pick_all, i * k, k, axis=1)  # (B, k)
        safe = jnp.minimum(pick, n_agents - 1)

        def take(x):  # (B, A, ...) -> (B, k, ...)
            return jnp.take_along_axis(x, safe.reshape(safe.shape + (1,) * (x.ndim - 2)), axis=1)

        subset = {name: take(getattr(scenes, name)) for name in _AGENT_FIELDS}
        subset["agent_type"] = jnp.where(pick < n_agents, subset["agent_type"], -1)  # unused
        scores = over(scenes.replace(**subset), take(corners))
        return {name: jnp.minimum(best[name], scores[name]) for name in best}

    # What every score is with no agent: nothing counted.
    ones = jnp.ones(states.shape[:2], states.dtype)
    none = {"nc": ones, "collision_time": ones * jnp.inf, "ttc": ones, "ttc_time": ones * jnp.inf}
    return lax.fori_loop(0, (jnp.max(n_near) + k - 1) // k, one_pass, none)


__all__ = [
    "collisions_batch",
    "no_at_fault_collision",
    "relative_angle_deg",
    "time_to_collision",
]
