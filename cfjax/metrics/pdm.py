"""The NAVSIM v1.1 PDM score, vectorised over (scene, candidate) and jit-able.

    PDMS = NC * DAC * (5 EP + 5 TTC + 2 C + 0 DDC) / 12        (REFERENCE.md section 7)

`pdm_score(scenes, candidates)` simulates every candidate (B, K, 8, 3) and the scene's
PDM-Closed reference with the LQR tracker, scores all of them on the 41 simulated states and
normalises each candidate's progress by the best of {reference, candidate}, exactly as NAVSIM
scores the pair (index 0 = PDM-Closed, index 1 = yours) for every submitted trajectory.
Behaviour follows the fixture README section 4.4 and its surprises (section 5): t = 0 scored,
strict containment for areas, touching counts for collisions, sticky and separate ignore lists,
angles from the rear axle, first-appearance speeds for stopped tracks.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
from flax import struct
from jax import lax
from jaxtyping import Array, Bool, Float, Int, Real

from cfjax.kinematics import (
    EGO_REAR_AXLE_TO_CENTER,
    box_corners,
    ego_box_corners,
    global_to_local,
    rotation,
)
from cfjax.metrics.comfort import comfort_score
from cfjax.metrics.geometry import (
    boxes_intersect,
    points_in_polygons,
    points_in_polygons_bits,
    polygon_edges,
    project_onto_polyline,
    segment_intersects_box,
)
from cfjax.metrics.scene import (
    AGENT_TYPES,
    DRIVABLE_LAYERS,
    LANE_LAYERS,
    NUM_OBSERVATION_STEPS,
    MapLayer,
    PDMScene,
)
from cfjax.metrics.tracker import TrackerParams, simulate_trajectory
from cfjax.validation import annotated_fields, check_arrays


@dataclasses.dataclass(frozen=True)
class PDMConfig:
    """Scorer constants; the defaults are NAVSIM v1.1's `PDMScorerConfig` (README 4.0)."""

    tracker: TrackerParams = TrackerParams()
    weight_progress: float = 5.0
    weight_ttc: float = 5.0
    weight_comfort: float = 2.0
    weight_ddc: float = 0.0
    collision_stopped_speed: float = 5e-2  # m/s, <= is stopped (ego and track)
    ttc_stopped_speed: float = 5e-3  # m/s, < skips TTC
    ttc_future_steps: tuple[int, ...] = (0, 3, 6, 9)
    progress_threshold: float = 5.0  # m, strict >
    ddc_horizon_steps: int = 10
    ddc_compliance: float = 2.0  # m
    ddc_violation: float = 6.0  # m
    ahead_deg: float = 30.0
    behind_deg: float = 150.0
    static_collision_score: float = 0.5
    # Performance only (results are exact either way, see `_ego_areas_batch`): per window of
    # 41 / cull_windows steps, the polygons tested after the bounding-box cull and the edges
    # tested after the edge cull (`_window_areas`); None tests every polygon / every edge of
    # those. Windows over budget (at most second_chance_fraction of them) are redone with the
    # second-chance budget.
    polygons_per_window: int | None = 8
    edges_per_window: int | None = None
    cull_windows: int = 4
    second_chance_polygons: int = 16
    second_chance_edges: int | None = None
    second_chance_fraction: float = 0.05
    # NC / TTC test only the agents that can meet a proposal of the scene, at most this many
    # per scene (None: every agent); see `_collisions_batch`.
    agents_per_scene: int | None = 8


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


def _isin(values, choices) -> Bool[Array, "..."]:
    choices = jnp.asarray([int(c) for c in choices])
    return jnp.any(values[..., None] == choices.reshape((1,) * values.ndim + (-1,)), axis=-1)


def _relative_angle_deg(
    pose: Float[Array, "... 3"], point: Float[Array, "... 2"]
) -> Float[Array, "..."]:
    """arccos(heading . (point - pose) / |point - pose|) in degrees, nuPlan's helper.

    NaN when the point is on the pose or the dot product rounds above 1 (README surprise 15):
    then it is neither ahead nor behind, as in the official code.
    """
    d = point - pose[..., :2]
    unit = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
    dot = jnp.cos(pose[..., 2]) * unit[..., 0] + jnp.sin(pose[..., 2]) * unit[..., 1]
    return jnp.degrees(jnp.arccos(dot))


def _ego_points(states: Float[Array, "... T 11"]) -> Float[Array, "... T 6 2"]:
    """4 box corners (FL, RL, RR, FR), the box centre and the rear axle per step."""
    corners = ego_box_corners(states[..., :3])
    h = states[..., 2]
    centre = states[..., :2] + EGO_REAR_AXLE_TO_CENTER * jnp.stack([jnp.cos(h), jnp.sin(h)], -1)
    return jnp.concatenate([corners, centre[..., None, :], states[..., None, :2]], axis=-2)


def _areas_from_containment(
    inside: Bool[Array, "T 6 P"], layer: Int[Array, "T P"], on_route: Bool[Array, "T P"]
) -> tuple[Bool[Array, "... T"], Bool[Array, "... T"], Bool[Array, "... T"], Bool[Array, "... T"]]:
    drivable = _isin(layer, DRIVABLE_LAYERS)
    lane = _isin(layer, LANE_LAYERS)
    corner_in = inside[:, :4, :]  # (T, 4, P)
    non_drivable = jnp.any(~jnp.any(corner_in & drivable[:, None], axis=-1), axis=-1)
    lanes_touched = jnp.sum(jnp.any(corner_in, axis=1) & lane, axis=-1)
    one_lane_holds_all = jnp.any(jnp.all(corner_in, axis=1) & lane, axis=-1)
    multiple_lanes = (lanes_touched > 1) & ~one_lane_holds_all
    oncoming = ~jnp.any(inside[:, 4, :] & lane & on_route, axis=-1)
    in_intersection = jnp.any(inside[:, 5, :] & (layer == MapLayer.INTERSECTION), axis=-1)
    return multiple_lanes, non_drivable, oncoming, in_intersection


def ego_areas(
    scene: PDMScene, states: Float[Array, "T 11"]
) -> tuple[Bool[Array, "... T"], Bool[Array, "... T"], Bool[Array, "... T"], Bool[Array, "... T"]]:
    """(multiple_lanes, non_drivable, oncoming, rear_axle_in_intersection) per step.

    Strict containment of the 4 corners, the box centre and the rear axle (README 4.4):
    non_drivable = some corner in no drivable polygon; multiple_lanes = more than one lane
    polygon holds a corner and none holds all four; oncoming = the centre in no on-route lane.
    """
    inside = points_in_polygons(
        _ego_points(states), scene.polygon_vertices, scene.polygon_vertex_mask
    )
    n = states.shape[0]
    layer = jnp.broadcast_to(scene.polygon_layer, (n,) + scene.polygon_layer.shape)
    on_route = jnp.broadcast_to(scene.polygon_on_route, layer.shape)
    return _areas_from_containment(inside, layer, on_route)


@dataclasses.dataclass(frozen=True)
class _Budget:
    """Per-window budgets of one exact tier: polygons tested (at most 32, one bit each), and
    edges after the edge cull (None: every edge of those polygons, no cull)."""

    polygons: int
    edges: int | None


def _window_boxes(
    states: Float[Array, "... T 11"], windows: int
) -> tuple[Float[Array, "... W S 6 2"], Float[Array, "... W 2"], Float[Array, "... W 2"]]:
    """The 6 test points per step, split into `windows` windows of S steps, and each window's
    bounding box (lo, hi). The last step is repeated to fill the last window."""
    n = states.shape[-2]
    per_window = -(-n // windows)
    points = _ego_points(states)  # (..., T, 6, 2)
    pad = jnp.repeat(points[..., -1:, :, :], per_window * windows - n, axis=-3)
    points = jnp.concatenate([points, pad], axis=-3)
    points = points.reshape(points.shape[:-3] + (windows, per_window, 6, 2))
    return points, points.min(axis=(-3, -2)), points.max(axis=(-3, -2))


def _near_polygons(
    scene: PDMScene, lo: Float[Array, "... W 2"], hi: Float[Array, "... W 2"]
) -> Bool[Array, "... W P"]:
    """Polygons whose bounding box meets the window's box (only those can hold a point)."""
    mask = scene.polygon_vertex_mask[..., None]
    p_lo = jnp.min(jnp.where(mask, scene.polygon_vertices, jnp.inf), axis=-2)[..., None, :, :]
    p_hi = jnp.max(jnp.where(mask, scene.polygon_vertices, -jnp.inf), axis=-2)[..., None, :, :]
    lo, hi = lo[..., None, :], hi[..., None, :]
    # Per coordinate rather than `all` over the last axis: XLA vectorises this 3x better.
    near = (hi[..., 0] >= p_lo[..., 0]) & (hi[..., 1] >= p_lo[..., 1])
    near = near & (lo[..., 0] <= p_hi[..., 0]) & (lo[..., 1] <= p_hi[..., 1])
    return near & (scene.polygon_layer[..., None, :] >= 0)


def _pick_polygons(tables: dict[str, Array], b: Int[Array, " W"], near: Bool[Array, "W P"], m: int):
    """The first m near polygons of each window, gathered from the scene tables (unused
    slots get the empty polygon P): edge rows (W, m, 9, V), layer, on_route (W, m), and the
    number of near polygons (W,).

    Why here, on all windows at once, and behind a barrier: gathered inside the per-window
    function, XLA fuses the gather into the (point, edge) loop, which then runs 1.5x slower.
    """
    pick, n_near = _first_true(near, m)
    rows = lax.optimization_barrier(tables["edges"][b[:, None], pick])
    return rows, tables["layer"][b[:, None], pick], tables["on_route"][b[:, None], pick], n_near


def _window_areas(
    rows: Float[Array, "M 9 V"],
    layer: Int[Array, " M"],
    on_route: Bool[Array, " M"],
    n_near: Int[Array, ""],
    points: Float[Array, "S 6 2"],
    lo: Float[Array, "2"],
    hi: Float[Array, "2"],
    budget: _Budget,
):
    """`ego_areas` flags of one window of S steps of scene b, testing only what can matter.

    A point outside a polygon's bounding box is not strictly inside it, so only the near
    polygons are tested (`rows`: at most `budget.polygons`, first in index order). With
    `budget.edges`, only the edges that can meet a point's crossing ray are tested: the ray
    runs along +x or -x, chosen per polygon as the side with fewer edges (both give the same
    parity off the boundary: the whole line crosses a ring an even number of times), and an
    edge counts if its y range meets the window's and it reaches the window on the ray's side
    (within `_EDGE_MARGIN`: with float rounding a point a few ulps past an edge's line could
    still count a crossing; the error is below 1e-4 m for float32 coordinates under 200 m).
    An edge a point lies on meets the window's box, so it is kept either way. Every other
    edge contributes no crossing and no boundary hit, so the flags are `ego_areas`' whenever
    nothing overflows.
    Returns ((multiple_lanes, non_drivable, oncoming, in_intersection) each (S,), overflow):
    overflow = the window met more polygons or edges than the budget.
    """
    # Why no masking of unused slots here: a `where` on the edge terms makes XLA fuse it into
    # the (point, edge) loop, which then runs 10x slower; the tables end in an empty polygon.
    e = {key: rows[:, i] for i, key in enumerate(_EDGE_KEYS)}  # (M, V) each
    overflow = n_near > budget.polygons
    n_vert = rows.shape[-1]
    slot = jnp.broadcast_to(jnp.arange(budget.polygons)[:, None], e["ax"].shape).reshape(-1)
    edges = {k: v.reshape(-1) for k, v in e.items()}
    if budget.edges is not None:
        in_band = (e["y_lo"] <= hi[1]) & (e["y_hi"] >= lo[1])
        plus = in_band & (e["x_hi"] >= lo[0] - _EDGE_MARGIN)
        minus = in_band & (e["x_lo"] <= hi[0] + _EDGE_MARGIN)
        use_minus = jnp.sum(minus, -1) < jnp.sum(plus, -1)  # (M,)
        relevant = jnp.where(use_minus[:, None], minus, plus).reshape(-1)
        # A -x ray crosses an upward edge when the point is right of it: flip the side sign.
        edges["up"] = jnp.where(use_minus[:, None], -e["up"], e["up"]).reshape(-1)
        max_edges = min(budget.edges, relevant.shape[0])
        edge_pick, n_edges = _first_true(relevant, max_edges)
        overflow = overflow | (n_edges > max_edges)
        # Unused edge slots point past the end: append one empty edge (y_lo = inf).
        empty = {
            k: jnp.full((1,), jnp.inf if k == "y_lo" else 0.0, v.dtype) for k, v in edges.items()
        }
        edges = {k: jnp.concatenate([v, empty[k]])[edge_pick] for k, v in edges.items()}
        slot = jnp.minimum(edge_pick // n_vert, budget.polygons - 1)
    # Why the barrier: without it XLA fuses the computation of the points and the slicing of
    # the rows into every chunk of the point test; compiling that takes 9 s at 8 polygons.
    points, edges = lax.optimization_barrier((points.reshape(-1, 2), edges))
    inside = points_in_polygons_bits(points, edges, slot)
    return _areas_from_bits(inside.reshape(-1, 6), layer, on_route), overflow


_EDGE_KEYS = ("ax", "ay", "dx", "dy", "x_lo", "x_hi", "y_lo", "y_hi", "up")


def _polygon_tables(scene: PDMScene) -> dict[str, Array]:
    """Per scene, computed once and gathered per window: "edges" (B, P + 1, 9, V), the
    `polygon_edges` terms stacked per polygon (`_EDGE_KEYS`, one contiguous row each), and
    "layer", "on_route" (B, P + 1). Padding edges have y_lo = inf (they match no y); row P is
    an empty polygon (layer -1) that fills unused slots."""
    e = polygon_edges(scene.polygon_vertices, scene.polygon_vertex_mask)
    e["y_lo"] = jnp.where(e["valid"], e["y_lo"], jnp.inf)
    edges = jnp.stack([e[k] for k in _EDGE_KEYS], axis=-2)  # (B, P, 9, V)
    empty = jnp.zeros_like(edges[..., :1, :, :]).at[..., _EDGE_KEYS.index("y_lo"), :].set(jnp.inf)
    layer, on_route = scene.polygon_layer, scene.polygon_on_route
    return {
        "edges": jnp.concatenate([edges, empty], axis=-3),
        "layer": jnp.concatenate([layer, -jnp.ones_like(layer[..., :1])], axis=-1),
        "on_route": jnp.concatenate([on_route, jnp.zeros_like(on_route[..., :1])], axis=-1),
    }


def _areas_from_bits(
    inside: Int[Array, "S 6"], layer: Int[Array, " M"], on_route: Bool[Array, " M"]
) -> tuple[Bool[Array, " S"], Bool[Array, " S"], Bool[Array, " S"], Bool[Array, " S"]]:
    """`_areas_from_containment` on packed containment words (bit m: inside polygon m)."""

    def bits(flags):  # (M,) bool -> the word with bit m set where flags[m]
        return jnp.sum(flags.astype(jnp.uint32) << jnp.arange(flags.shape[0], dtype=jnp.uint32))

    drivable, lane = bits(_isin(layer, DRIVABLE_LAYERS)), bits(_isin(layer, LANE_LAYERS))
    route = bits(_isin(layer, LANE_LAYERS) & on_route)
    intersection = bits(layer == MapLayer.INTERSECTION)
    corners = inside[:, :4]
    non_drivable = jnp.any((corners & drivable) == 0, axis=-1)
    touched = lax.population_count(jnp.bitwise_or.reduce(corners, axis=-1) & lane)
    holds_all = (jnp.bitwise_and.reduce(corners, axis=-1) & lane) != 0
    multiple_lanes = (touched > 1) & ~holds_all
    oncoming = (inside[:, 4] & route) == 0
    in_intersection = (inside[:, 5] & intersection) != 0
    return multiple_lanes, non_drivable, oncoming, in_intersection


_EDGE_MARGIN = 1e-2  # m, see `_window_areas`


def _first_true(
    flags: Bool[Array, "... N"], k: int
) -> tuple[Int[Array, "... k"], Int[Array, "..."]]:
    """Indices of the first k True entries per row (N where fewer), and the True count.

    top_k of (flag, then lowest index): keeps the original order, which keeps a polygon's
    edges together and is deterministic.
    """
    n = flags.shape[-1]
    order = jnp.arange(n, dtype=jnp.float32).reshape((1,) * (flags.ndim - 1) + (n,)) / n
    rank = flags.astype(jnp.float32) * 2.0 - order
    value, pick = lax.top_k(rank, k)
    return jnp.where(value > 0, pick, n), jnp.sum(flags, axis=-1)


def ego_areas_culled(
    scene: PDMScene,
    states: Float[Array, "T 11"],
    max_polygons: int,
    windows: int = 4,
    max_edges: int | None = None,
):
    """`ego_areas` of one proposal, testing per window only the polygons (and edges) that can
    matter (`_window_areas`). Returns (areas, overflow): overflow = some window met more
    polygons or edges than allowed; where it is False the areas equal `ego_areas`'."""
    n = states.shape[0]
    budget = _Budget(min(max_polygons, scene.polygon_layer.shape[-1], 32), max_edges)
    batched = jax.tree.map(lambda x: x[None], scene)
    points, lo, hi = _window_boxes(states, windows)
    near = _near_polygons(scene, lo, hi)  # (W, P)
    b = jnp.zeros(near.shape[:1], jnp.int32)
    picked = _pick_polygons(_polygon_tables(batched), b, near, budget.polygons)
    fn = jax.vmap(functools.partial(_window_areas, budget=budget))
    areas, overflow = fn(*picked, points, lo, hi)  # (W, S) each, (W,)
    return tuple(a.reshape(-1)[:n] for a in areas), jnp.any(overflow)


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
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """NC and the first at-fault step for one proposal.

    Types in order: stopped ego; stopped track (static class or first-seen speed <= 0.05);
    agent behind (> 150 deg from the rear axle); front bumper FL-FR meets the agent; lateral.
    At fault: stopped track, front, or lateral with `at_fault_lateral` (multiple lanes or
    off-road). Not-at-fault contacts are ignored at later steps, so an agent counts when its
    first contact is at fault (`_first_hits`).
    """
    n = states.shape[0]
    dtype = states.dtype
    corners = ego_box_corners(states[:, :3])  # (T, 4, 2)
    if agent_corners is None:
        agent_corners = _agent_corners(scene)
    agents = jnp.swapaxes(agent_corners[:, :n], 0, 1)  # (T, A, 4, 2)
    present = jnp.swapaxes(scene.agent_present[:, :n], 0, 1) & scene.agent_valid[None]  # (T, A)
    overlap = boxes_intersect(corners[:, None], agents) & present

    hit, t_hit = _first_hits(overlap)
    # The collision type is needed only at each agent's first contact.
    agent = jnp.arange(t_hit.shape[0])
    ego = states[t_hit]  # (A, 11)
    ego_speed = jnp.hypot(ego[:, 3], ego[:, 4])
    ego_stopped = ego_speed <= config.collision_stopped_speed
    track_stopped = (~scene.agent_is_dynamic) | (
        _first_seen_speed(scene) <= config.collision_stopped_speed
    )
    behind = _relative_angle_deg(ego[:, :3], scene.agent_box[agent, t_hit, :2]) > config.behind_deg
    bumper = corners[t_hit]  # (A, 4, 2)
    front = segment_intersects_box(bumper[:, 0], bumper[:, 3], agents[t_hit, agent])
    lateral = at_fault_lateral[t_hit]
    at_fault = ~ego_stopped & (track_stopped | (~behind & (front | lateral)))
    value = jnp.where(
        _isin(scene.agent_type, AGENT_TYPES), 0.0, config.static_collision_score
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
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """TTC in {0, 1} and the first violating step for one proposal.

    For step t and look-ahead f, the ego box translated by speed (cos h, sin h) 0.1 f meets
    the agent box of observation t + f. Skipped if speed < 5e-3 or the agent is on the TTC
    ignore list. Violation if the agent's centroid at t + f is ahead (< 30 deg from the rear
    axle at t) or, where `risky_area` (multiple lanes, off-road, rear axle in an
    intersection), not behind (<= 150 deg); otherwise the agent is ignored from then on.
    With the sticky list over the (t, f) pairs in the official order, an agent counts when
    its first contact violates (`_first_hits`).
    """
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
    overlap = boxes_intersect(ego[:, :, None], agents) & present  # (T, F, A)
    overlap = overlap & (speed >= config.ttc_stopped_speed)[:, None, None]

    n_f = future.shape[0]
    hit, event = _first_hits(overlap.reshape(n * n_f, -1))
    # Ahead / behind are needed only at each agent's first contact (t, f).
    t_hit, f_hit = event // n_f, event % n_f
    agent = jnp.arange(event.shape[0])
    centre = scene.agent_box[agent, obs_idx[t_hit, f_hit], :2]  # (A, 2)
    angle = _relative_angle_deg(states[t_hit, :3], centre)
    ahead = angle < config.ahead_deg
    behind = angle > config.behind_deg
    counted = hit & (ahead | (risky_area[t_hit] & ~behind))
    ttc = 1.0 - jnp.any(counted).astype(dtype)
    first = jnp.min(jnp.where(counted, t_hit.astype(dtype), jnp.inf))
    return ttc, first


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


def _collisions(
    scene: PDMScene, states: Float[Array, "41 11"], areas, config: PDMConfig, agent_corners=None
) -> dict[str, Float[Array, ""]]:
    """NC and TTC (with their first steps) of one proposal."""
    multiple_lanes, non_drivable, _, in_intersection = areas
    lateral = multiple_lanes | non_drivable
    nc, collision_time = no_at_fault_collision(scene, states, lateral, config, agent_corners)
    risky = multiple_lanes | non_drivable | in_intersection
    ttc, ttc_time = time_to_collision(scene, states, risky, config, agent_corners)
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


def _collisions_batch(scenes: PDMScene, states, areas, config: PDMConfig):
    """`_collisions` for every proposal, over only the agents of each scene that can meet
    one of its proposals (`_near_agents`; at most `config.agents_per_scene`); an agent left
    out meets no ego box, so it changes neither score. If some scene has more, every agent
    is tested (lax.cond). Why per scene and not per proposal: the agent-only terms (corners,
    normals, projections) are then computed once per scene, not once per proposal."""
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
    pick, n_near = _first_true(jnp.any(near, axis=1), k)  # (B, k), unused slots -> A
    safe = jnp.minimum(pick, n_agents - 1)

    def take(x):  # (B, A, ...) -> (B, k, ...)
        return jnp.take_along_axis(x, safe.reshape(safe.shape + (1,) * (x.ndim - 2)), axis=1)

    def culled():
        subset = {name: take(getattr(scenes, name)) for name in _AGENT_FIELDS}
        subset["agent_type"] = jnp.where(pick < n_agents, subset["agent_type"], -1)  # unused
        return over(scenes.replace(**subset), take(corners))

    return lax.cond(jnp.any(n_near > k), lambda: over(scenes, corners), culled)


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


def _per_proposal(fn):
    """vmap over proposals (scene shared), then over scenes."""
    return jax.vmap(jax.vmap(fn, in_axes=(None, 0)), in_axes=(0, 0))


def proposal_metrics(
    scenes: PDMScene, states: Float[Array, "B N 41 11"], config: PDMConfig = PDMConfig()
) -> dict[str, Float[Array, "B N"]]:
    """Per-proposal nc, dac, ddc, ttc, comfort, progress_raw, collision_time, ttc_time.

    The ego areas (`_ego_areas_batch`) and NC / TTC (`_collisions_batch`) test only the map
    polygons and agents that can matter, with exact fallbacks behind lax.cond: the result
    never depends on the performance settings of `PDMConfig`, only the time does.
    """
    areas = _ego_areas_batch(scenes, states, config)
    per_scene = jax.vmap(_proposal_metrics, in_axes=(None, 0, 0, None))
    metrics = jax.vmap(per_scene, in_axes=(0, 0, 0, None))(scenes, states, areas, config)
    return {**metrics, **_collisions_batch(scenes, states, areas, config)}


def _ego_areas_batch(scenes: PDMScene, states: Float[Array, "B N 41 11"], config: PDMConfig):
    """`ego_areas` for every proposal of every scene through exact tiers.

    Tier 1 tests every window with the small budget; the windows that overflow it (at most
    `second_chance_fraction` of them, compacted) are redone with the second-chance budget.
    Only if that does not suffice does a lax.cond redo every window with the second-chance
    budget and, if that overflows too, test every polygon: the result never depends on the
    settings, only the time does.
    """
    bsz, n, t = states.shape[:3]
    n_poly = scenes.polygon_layer.shape[-1]
    w = config.cull_windows

    def full():
        return _per_proposal(ego_areas)(scenes, states)

    if config.polygons_per_window is None or min(config.polygons_per_window, n_poly) == n_poly:
        return full()
    points, lo, hi = _window_boxes(states, w)  # (B, N, W, S, 6, 2), (B, N, W, 2)
    near = _near_polygons(scenes, lo.reshape(bsz, n * w, 2), hi.reshape(bsz, n * w, 2))
    s = points.shape[-3]
    n_windows = bsz * n * w
    flat = (
        jnp.arange(n_windows) // (n * w),  # the scene of each window
        near.reshape(n_windows, n_poly),
        points.reshape(n_windows, s, 6, 2),
        lo.reshape(n_windows, 2),
        hi.reshape(n_windows, 2),
    )

    tables = _polygon_tables(scenes)

    def run(budget, index=None):
        b, near, points, lo, hi = flat if index is None else (x[index] for x in flat)
        picked = _pick_polygons(tables, b, near, budget.polygons)
        return jax.vmap(functools.partial(_window_areas, budget=budget))(*picked, points, lo, hi)

    def finish(areas):  # (n_windows, S) each -> (B, N, T) each
        return tuple(a.reshape(bsz, n, w * s)[..., :t] for a in areas)

    def clamp(polygons, edges):
        return _Budget(min(polygons, n_poly, 32), edges)

    second = clamp(config.second_chance_polygons, config.second_chance_edges)

    def every_window_second():
        areas, overflow = run(second)
        return lax.cond(jnp.any(overflow), full, lambda: finish(areas))

    areas, overflow = run(clamp(config.polygons_per_window, config.edges_per_window))
    capacity = min(n_windows, max(1, math.ceil(config.second_chance_fraction * n_windows)))
    redo = jnp.nonzero(overflow, size=capacity, fill_value=n_windows)[0]
    redo_areas, redo_overflow = run(second, jnp.minimum(redo, n_windows - 1))
    areas = tuple(a.at[redo].set(r, mode="drop") for a, r in zip(areas, redo_areas))
    failed = (jnp.sum(overflow) > capacity) | jnp.any(redo_overflow & (redo < n_windows))
    return lax.cond(failed, every_window_second, lambda: finish(areas))


def combine_scores(
    candidate: dict[str, Float[Array, "B K"]],
    reference: dict[str, Float[Array, "... B"]],
    config: PDMConfig = PDMConfig(),
) -> dict[str, Float[Array, "B K"]]:
    """EP per (reference, candidate) pair and PDMS (README 4.4, EP).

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
) -> None:
    """`pdm_score`'s input checks: dtypes and shapes (B shared), then the scene's values.

    Candidates may hold NaN / inf (such a candidate scores 0 with valid = False); every other
    float must be finite. Value checks run only on concrete arrays (not under jit).
    """
    fields = {"candidates": (candidates, Float[Array, "B K 8 3"])}
    for name, ann in annotated_fields(PDMScene).items():  # one scene per row: batch (B,)
        fields[f"scenes.{name}"] = (getattr(scenes, name), _scene_row(ann))
    if knot_times is not None:
        fields["knot_times"] = (knot_times, Real[Array, "B 9"])
    if query_times is not None:
        fields["query_times"] = (query_times, Real[Array, "B 41"])
    check_arrays("pdm_score", fields, finite=[f"scenes.{n}" for n in _SCENE_FLOAT_FIELDS])
    scenes.validate()


def pdm_score(
    scenes: PDMScene,
    candidates: Float[Array, "B K 8 3"],
    knot_times: Real[Array, "B 9"] | None = None,
    query_times: Real[Array, "B 41"] | None = None,
    config: PDMConfig = PDMConfig(),
    check: bool = True,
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
    """
    if candidates.ndim != 4 or candidates.shape[-2:] != (8, 3):
        raise ValueError(f"pdm_score: candidates must be (B, K, 8, 3), got {candidates.shape}")
    if check:
        check_pdm_inputs(scenes, candidates, knot_times, query_times)
    valid = jnp.all(jnp.isfinite(candidates), axis=(-2, -1)) & _scene_finite(scenes)[:, None]
    candidates = jnp.where(valid[..., None, None], candidates, 0.0)
    poses = jnp.concatenate([scenes.reference_poses[:, None], candidates], axis=1)
    init = scenes.initial_state[:, None]
    kt = None if knot_times is None else knot_times[:, None]
    qt = None if query_times is None else query_times[:, None]
    all_states = simulate_trajectory(init, poses, kt, qt, config.tracker)
    return pdm_score_states(scenes, all_states[:, 1:], all_states[:, 0], valid, config)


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
