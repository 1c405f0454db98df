"""Ego areas of the PDM score: which map objects hold the ego's corners, centre and rear axle.

Per simulated step the 4 box corners, the box centre and the rear axle are tested for strict
containment (a point on a boundary is outside, shapely `contains`) in the scene's map
objects, and reduced to four flags:
    non_drivable     some corner in no drivable object (DAC, and NC's lateral fault);
    multiple_lanes   more than one lane object holds a corner and none holds all four;
    oncoming         the box centre in no on-route lane object (DDC);
    in_intersection  the rear axle in an INTERSECTION object (TTC's risky area).

Map objects are given as rings (`PDMScene.polygon_object`): a point is inside an object iff
its +x ray crosses the object's rings an odd number of times in all and it lies on none of
them, which covers holes and MultiPolygon parts alike.

`ego_areas` tests every ring; `ego_areas_batch` (the one `pdm_score` uses) gives the same
flags through culling tiers that test only the rings that can hold a point of a window of
steps, with exact fallbacks behind `lax.cond`. Rings of more than 32 edges (NAVSIM's) are
cut into chunks of `PDMConfig.chunk_edges` edges, and the tiers test only the chunks that
can meet a window point's crossing ray or hold one of its points (`_pick_chunks`).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool, Float, Int

from cfjax.kinematics import EGO_REAR_AXLE_TO_CENTER, ego_box_corners
from cfjax.metrics.config import PDMConfig
from cfjax.metrics.geometry import points_in_polygons_bits, points_in_rings, polygon_edges
from cfjax.metrics.scene import DRIVABLE_LAYERS, LANE_LAYERS, MapLayer, PDMScene

_Flags = Bool[Array, "... T"]
Areas = tuple[_Flags, _Flags, _Flags, _Flags]


def isin(values: Int[Array, "..."], choices) -> Bool[Array, "..."]:
    """values[...] is one of the static `choices`."""
    choices = jnp.asarray([int(c) for c in choices])
    return jnp.any(values[..., None] == choices.reshape((1,) * values.ndim + (-1,)), axis=-1)


def ego_points(states: Float[Array, "... T 11"]) -> Float[Array, "... T 6 2"]:
    """4 box corners (FL, RL, RR, FR), the box centre and the rear axle per step."""
    corners = ego_box_corners(states[..., :3])
    h = states[..., 2]
    centre = states[..., :2] + EGO_REAR_AXLE_TO_CENTER * jnp.stack([jnp.cos(h), jnp.sin(h)], -1)
    return jnp.concatenate([corners, centre[..., None, :], states[..., None, :2]], axis=-2)


def _areas_from_containment(
    inside: Bool[Array, "T 6 P"], layer: Int[Array, "T P"], on_route: Bool[Array, "T P"]
) -> Areas:
    """The four flags from per-object containment (one column per object)."""
    drivable = isin(layer, DRIVABLE_LAYERS)
    lane = isin(layer, LANE_LAYERS)
    corner_in = inside[:, :4, :]  # (T, 4, P)
    non_drivable = jnp.any(~jnp.any(corner_in & drivable[:, None], axis=-1), axis=-1)
    lanes_touched = jnp.sum(jnp.any(corner_in, axis=1) & lane, axis=-1)
    one_lane_holds_all = jnp.any(jnp.all(corner_in, axis=1) & lane, axis=-1)
    multiple_lanes = (lanes_touched > 1) & ~one_lane_holds_all
    oncoming = ~jnp.any(inside[:, 4, :] & lane & on_route, axis=-1)
    in_intersection = jnp.any(inside[:, 5, :] & (layer == MapLayer.INTERSECTION), axis=-1)
    return multiple_lanes, non_drivable, oncoming, in_intersection


def ring_representatives(scene: PDMScene) -> tuple[Bool[Array, "... P P"], Bool[Array, "... P"]]:
    """(same[r, r']: real rings r, r' belong to one object, first[r]: r is the first real
    ring of its object). Without `polygon_object` every real ring is its own object."""
    real = scene.polygon_layer >= 0
    n = real.shape[-1]
    if scene.polygon_object is None:
        same = jnp.eye(n, dtype=bool).reshape((1,) * (real.ndim - 1) + (n, n)) & real[..., None]
        return same, real
    obj = scene.polygon_object
    same = (obj[..., :, None] == obj[..., None, :]) & real[..., :, None] & real[..., None, :]
    first = jnp.argmax(same, axis=-1) == jnp.arange(n).reshape((1,) * (real.ndim - 1) + (n,))
    return same, first & real


def points_in_objects(points: Float[Array, "... N 2"], scene: PDMScene) -> Bool[Array, "... N P"]:
    """Strict containment of points in the map objects of one scene, one column per ring:
    column r answers for ring r's object if r is the object's first real ring, else False.

    Inside = odd crossing count over all the object's rings and on none of them (holes and
    MultiPolygon parts alike). Without `polygon_object`: `points_in_polygons`.
    """
    parity, boundary = points_in_rings(points, scene.polygon_vertices, scene.polygon_vertex_mask)
    if scene.polygon_object is None:
        return parity & ~boundary
    # Sums over the rings of each ring's object; counts <= P are exact in float32.
    same, first = ring_representatives(scene)
    same = same.astype(jnp.float32)
    odd = jnp.einsum("...p,pq->...q", parity.astype(jnp.float32), same) % 2 == 1
    on = jnp.einsum("...p,pq->...q", boundary.astype(jnp.float32), same) > 0
    return odd & ~on & first.reshape((1,) * (odd.ndim - 1) + first.shape)


def ego_areas(scene: PDMScene, states: Float[Array, "T 11"]) -> Areas:
    """(multiple_lanes, non_drivable, oncoming, rear_axle_in_intersection) per step, testing
    every ring of one scene (see the module docstring)."""
    inside = points_in_objects(ego_points(states), scene)  # (T, 6, P)
    n = states.shape[0]
    layer = jnp.broadcast_to(scene.polygon_layer, (n,) + scene.polygon_layer.shape)
    on_route = jnp.broadcast_to(scene.polygon_on_route, layer.shape)
    return _areas_from_containment(inside, layer, on_route)


@dataclasses.dataclass(frozen=True)
class _Budget:
    """Per-window budgets of one exact tier: rings tested (at most 32, one bit each), and
    edges after the edge cull (None: every edge of those rings, no cull)."""

    polygons: int
    edges: int | None
    chunks: int | None = None  # edge chunks after the chunk cull (`_pick_chunks`); None: off


def _window_boxes(
    states: Float[Array, "... T 11"], windows: int
) -> tuple[Float[Array, "... W S 6 2"], Float[Array, "... W 2"], Float[Array, "... W 2"]]:
    """The 6 test points per step, split into `windows` windows of S steps, and each window's
    bounding box (lo, hi). The last step is repeated to fill the last window."""
    n = states.shape[-2]
    per_window = -(-n // windows)
    points = ego_points(states)  # (..., T, 6, 2)
    pad = jnp.repeat(points[..., -1:, :, :], per_window * windows - n, axis=-3)
    points = jnp.concatenate([points, pad], axis=-3)
    points = points.reshape(points.shape[:-3] + (windows, per_window, 6, 2))
    return points, points.min(axis=(-3, -2)), points.max(axis=(-3, -2))


def _near_polygons(
    scene: PDMScene, lo: Float[Array, "... W 2"], hi: Float[Array, "... W 2"]
) -> Bool[Array, "... W P"]:
    """Rings whose bounding box meets the window's box. A point outside a ring's bounding box
    is outside the ring, so its ray crosses that ring an even number of times and does not
    touch it: every other ring leaves every object's answer unchanged."""
    mask = scene.polygon_vertex_mask[..., None]
    p_lo = jnp.min(jnp.where(mask, scene.polygon_vertices, jnp.inf), axis=-2)[..., None, :, :]
    p_hi = jnp.max(jnp.where(mask, scene.polygon_vertices, -jnp.inf), axis=-2)[..., None, :, :]
    lo, hi = lo[..., None, :], hi[..., None, :]
    # Per coordinate rather than `all` over the last axis: XLA vectorises this 3x better.
    near = (hi[..., 0] >= p_lo[..., 0]) & (hi[..., 1] >= p_lo[..., 1])
    near = near & (lo[..., 0] <= p_hi[..., 0]) & (lo[..., 1] <= p_hi[..., 1])
    return near & (scene.polygon_layer[..., None, :] >= 0)


def _pick_polygons(tables: dict[str, Array], b: Int[Array, " W"], near: Bool[Array, "W P"], m: int):
    """The first m near rings of each window, gathered from the scene tables (unused slots
    get the empty ring P): edge rows (W, m, 9, V), layer, on_route (W, m), the slot of each
    ring's object (W, m) or None without objects, and the number of near rings (W,).

    A ring's slot is the position of the first picked ring of its object, so that every
    ring of an object sets the same bit; other slots get layer -1.
    Why here, on all windows at once, and behind a barrier: gathered inside the per-window
    function, XLA fuses the gather into the (point, edge) loop, which then runs 1.5x slower.
    """
    pick, n_near = _first_true(near, m)
    rows = lax.optimization_barrier(tables["edges"][b[:, None], pick])
    layer, on_route = tables["layer"][b[:, None], pick], tables["on_route"][b[:, None], pick]
    slot = None
    if "object" in tables:
        obj = tables["object"][b[:, None], pick]  # (W, m)
        slot = jnp.argmax(obj[:, :, None] == obj[:, None, :], axis=-1).astype(jnp.int32)
        layer = jnp.where(slot == jnp.arange(m)[None], layer, -1)
    return rows, layer, on_route, slot, n_near


def _window_areas(
    rows: Float[Array, "M 9 V"],
    layer: Int[Array, " M"],
    on_route: Bool[Array, " M"],
    slot: Int[Array, " M"] | None,
    n_near: Int[Array, ""],
    points: Float[Array, "S 6 2"],
    lo: Float[Array, "2"],
    hi: Float[Array, "2"],
    n_kept: Int[Array, ""] | None = None,
    *,
    budget: _Budget,
):
    """`ego_areas` flags of one window of S steps of scene b, testing only what can matter.

    Only the near rings are tested (`rows`: at most `budget.polygons`, first in index
    order), each edge setting its object's bit (`slot`; ring m sets bit m without objects).
    With `budget.edges`, only the edges that can meet a point's crossing ray are tested: the
    ray runs along +x or -x, chosen per ring as the side with fewer edges (both give the
    same parity off the boundary: the whole line crosses a ring an even number of times), and
    an edge counts if its y range meets the window's and it reaches the window on the ray's
    side (within `_EDGE_MARGIN`: with float rounding a point a few ulps past an edge's line
    could still count a crossing; the error is below 1e-4 m for float32 coordinates under
    200 m). An edge a point lies on meets the window's box, so it is kept either way. Every
    other edge contributes no crossing and no boundary hit, so the flags are `ego_areas`'
    whenever nothing overflows.
    With `budget.chunks`, `rows` are the window's edge chunks (`_pick_chunks`), `slot` the
    slot of each chunk's object and `n_kept` the number of chunks that matter.
    Returns ((multiple_lanes, non_drivable, oncoming, in_intersection) each (S,), overflow):
    overflow = the window met more rings, edges or chunks than the budget.
    """
    # Why no masking of unused slots here: a `where` on the edge terms makes XLA fuse it into
    # the (point, edge) loop, which then runs 10x slower; the tables end in an empty ring.
    if budget.chunks is not None:  # (9, k, chunk_edges): each key contiguous over its edges
        e = {key: rows[i] for i, key in enumerate(_EDGE_KEYS)}  # (k, chunk_edges) each
    else:
        e = {key: rows[:, i] for i, key in enumerate(_EDGE_KEYS)}  # (M, V) each
    overflow = n_near > budget.polygons
    if n_kept is not None:
        overflow = overflow | (n_kept > rows.shape[1])  # rows (9, k, chunk_edges)
    n_vert = rows.shape[-1]
    if budget.chunks is not None:  # rows are edge chunks, `slot` their objects' slots
        ring_slot = slot
    else:
        ring_slot = jnp.arange(budget.polygons) if slot is None else slot
    edge_slot = jnp.broadcast_to(ring_slot[:, None], e["ax"].shape).reshape(-1)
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
        edge_slot = ring_slot[jnp.minimum(edge_pick // n_vert, budget.polygons - 1)]
    # Why the barrier: without it XLA fuses the computation of the points and the slicing of
    # the rows into every chunk of the point test; compiling that takes 9 s at 8 rings.
    points, edges = lax.optimization_barrier((points.reshape(-1, 2), edges))
    inside = points_in_polygons_bits(points, edges, edge_slot)
    return _areas_from_bits(inside.reshape(-1, 6), layer, on_route), overflow


_EDGE_KEYS = ("ax", "ay", "dx", "dy", "x_lo", "x_hi", "y_lo", "y_hi", "up")
_EDGE_MARGIN = 1e-2  # m, see `_window_areas`
# Rings of more edges are cut into chunks (`_pick_chunks`); shorter ones are tested whole:
# on the synthetic world's rings (<= 20 edges) the chunk cull's top_k and gathers cost more
# than the point tests they save (measured: 8 x 64 world scenes, 4-edge chunks, 1.4x slower).
_CHUNKED_ABOVE = 32


def _chunk_tables(tables: dict[str, Array], chunk_edges: int) -> dict[str, Array]:
    """The edge table cut into chunks of `chunk_edges` edges: "chunks" (B, (P + 1) C, 9,
    chunk_edges), chunk c of ring r at row r C + c (the ring's padding edges, y_lo = inf,
    fill the last chunk), and "chunk_box" (B, P + 1, 7, C), per chunk:
    - rows 0-2, what a crossing ray can meet: the lowest y_lo, highest y_hi and highest x_hi
      of its real edges that are not horizontal (inf, -inf, -inf if none). A horizontal
      edge (y_lo = y_hi) crosses no ray: the half-open test y_lo <= p_y < y_hi never holds;
    - rows 3-6, what a point can lie on: the bounding box (x_lo, x_hi, y_lo, y_hi) of its
      real edges (a point on an edge lies in the edge's box).
    """
    edges = tables["edges"]  # (B, P + 1, 9, V)
    bsz, n_rings, n_keys, n_vert = edges.shape
    n_chunks = -(-n_vert // chunk_edges)
    pad = n_chunks * chunk_edges - n_vert
    fill = jnp.zeros((n_keys,), edges.dtype).at[_EDGE_KEYS.index("y_lo")].set(jnp.inf)
    fill = jnp.broadcast_to(fill[None, None, :, None], (bsz, n_rings, n_keys, pad))
    edges = jnp.concatenate([edges, fill], axis=-1)
    chunks = edges.reshape(bsz, n_rings, n_keys, n_chunks, chunk_edges)
    chunks = jnp.moveaxis(chunks, 3, 2)  # (B, P + 1, C, 9, chunk_edges)
    key = {k: chunks[..., i, :] for i, k in enumerate(_EDGE_KEYS)}
    real = key["y_lo"] < jnp.inf
    slanted = real & (key["y_lo"] != key["y_hi"])

    def low(x, where):
        return jnp.min(jnp.where(where, x, jnp.inf), -1)

    def high(x, where):
        return jnp.max(jnp.where(where, x, -jnp.inf), -1)

    box = jnp.stack(
        [
            low(key["y_lo"], slanted),
            high(key["y_hi"], slanted),
            high(key["x_hi"], slanted),
            low(key["x_lo"], real),
            high(key["x_hi"], real),
            low(key["y_lo"], real),
            high(key["y_hi"], real),
        ],
        axis=-2,
    )  # (B, P + 1, 7, C)
    chunks = jnp.moveaxis(chunks, 3, 1)  # (B, 9, P + 1, C, chunk_edges)
    return {
        **tables,
        "chunks": chunks.reshape(bsz, n_keys, n_rings * n_chunks, chunk_edges),
        "chunk_box": box,
    }


def _pick_chunks(tables, b, near, lo, hi, budget: _Budget):
    """`_pick_polygons` for the chunk cull: of the first `budget.polygons` near rings of each
    window, the first `budget.chunks` edge chunks that can meet a crossing ray of a window
    point or hold one (`_chunk_tables`): the y range of its non-horizontal edges meets the
    window's and their highest x reaches the window's lowest x less `_EDGE_MARGIN` (the +x
    ray's side, see `_window_areas`), or the box of its edges meets the window's box. Every
    other chunk's edges contribute no crossing and no boundary hit to any point of the
    window, exactly: the parity over a ring is the XOR over its chunks.
    Returns the chunk rows (W, 9, k, chunk_edges), layer and on_route of the ring slots
    (W, m), the slot of each chunk's object (W, k), and the count (W,) of near rings and of
    kept chunks.
    """
    m, k = budget.polygons, budget.chunks
    pick, n_near = _first_true(near, m)  # (W, m), unused: the empty ring P
    n_rings = tables["layer"].shape[-1]
    box = tables["chunk_box"][b[:, None], pick]  # (W, m, 7, C)
    n_chunks = box.shape[-1]
    lo_, hi_ = lo[:, None, None, :], hi[:, None, None, :]
    ray = (box[..., 0, :] <= hi_[..., 1]) & (box[..., 1, :] >= lo_[..., 1])
    ray = ray & (box[..., 2, :] >= lo_[..., 0] - _EDGE_MARGIN)
    touch = (box[..., 3, :] <= hi_[..., 0]) & (box[..., 4, :] >= lo_[..., 0])
    touch = touch & (box[..., 5, :] <= hi_[..., 1]) & (box[..., 6, :] >= lo_[..., 1])
    keep = ray | touch  # (W, m, C)
    k = min(k, m * n_chunks)
    chunk, n_kept = _first_true(keep.reshape(keep.shape[0], m * n_chunks), k)  # unused: m C
    ring = chunk // n_chunks  # (W, k), m where unused
    ring_ext = jnp.concatenate([pick, jnp.full_like(pick[:, :1], n_rings - 1)], axis=-1)
    row = jnp.take_along_axis(ring_ext, ring, axis=-1) * n_chunks + chunk % n_chunks
    keys = jnp.arange(len(_EDGE_KEYS))[None, :, None]
    rows = lax.optimization_barrier(tables["chunks"][b[:, None, None], keys, row[:, None, :]])
    layer, on_route = tables["layer"][b[:, None], pick], tables["on_route"][b[:, None], pick]
    if "object" in tables:
        obj = tables["object"][b[:, None], pick]  # (W, m)
        slot = jnp.argmax(obj[:, :, None] == obj[:, None, :], axis=-1).astype(jnp.int32)
        layer = jnp.where(slot == jnp.arange(m)[None], layer, -1)
    else:
        slot = jnp.broadcast_to(jnp.arange(m, dtype=jnp.int32)[None], pick.shape)
    slot_ext = jnp.concatenate([slot, jnp.zeros_like(slot[:, :1])], axis=-1)
    chunk_slot = jnp.take_along_axis(slot_ext, ring, axis=-1)  # (W, k)
    return rows, layer, on_route, chunk_slot, n_near, n_kept


def _polygon_tables(scene: PDMScene) -> dict[str, Array]:
    """Per scene, computed once and gathered per window: "edges" (B, P + 1, 9, V), the
    `polygon_edges` terms stacked per ring (`_EDGE_KEYS`, one contiguous row each), and
    "layer", "on_route" (and "object" where the scene has objects), each (B, P + 1). Padding
    edges have y_lo = inf (they match no y); row P is an empty ring (layer -1) that fills
    unused slots."""
    e = polygon_edges(scene.polygon_vertices, scene.polygon_vertex_mask)
    e["y_lo"] = jnp.where(e["valid"], e["y_lo"], jnp.inf)
    edges = jnp.stack([e[k] for k in _EDGE_KEYS], axis=-2)  # (B, P, 9, V)
    empty = jnp.zeros_like(edges[..., :1, :, :]).at[..., _EDGE_KEYS.index("y_lo"), :].set(jnp.inf)
    layer, on_route = scene.polygon_layer, scene.polygon_on_route
    tables = {
        "edges": jnp.concatenate([edges, empty], axis=-3),
        "layer": jnp.concatenate([layer, -jnp.ones_like(layer[..., :1])], axis=-1),
        "on_route": jnp.concatenate([on_route, jnp.zeros_like(on_route[..., :1])], axis=-1),
    }
    if scene.polygon_object is not None:
        obj = scene.polygon_object.astype(jnp.int32)
        # The empty ring's object is one no real ring has.
        tables["object"] = jnp.concatenate([obj, jnp.min(obj, -1, keepdims=True) - 1], axis=-1)
    return tables


def _areas_from_bits(
    inside: Int[Array, "S 6"], layer: Int[Array, " M"], on_route: Bool[Array, " M"]
) -> tuple[Bool[Array, " S"], Bool[Array, " S"], Bool[Array, " S"], Bool[Array, " S"]]:
    """`_areas_from_containment` on packed containment words (bit m: inside object slot m)."""

    def bits(flags):  # (M,) bool -> the word with bit m set where flags[m]
        return jnp.sum(flags.astype(jnp.uint32) << jnp.arange(flags.shape[0], dtype=jnp.uint32))

    drivable, lane = bits(isin(layer, DRIVABLE_LAYERS)), bits(isin(layer, LANE_LAYERS))
    route = bits(isin(layer, LANE_LAYERS) & on_route)
    intersection = bits(layer == MapLayer.INTERSECTION)
    corners = inside[:, :4]
    non_drivable = jnp.any((corners & drivable) == 0, axis=-1)
    touched = lax.population_count(jnp.bitwise_or.reduce(corners, axis=-1) & lane)
    holds_all = (jnp.bitwise_and.reduce(corners, axis=-1) & lane) != 0
    multiple_lanes = (touched > 1) & ~holds_all
    oncoming = (inside[:, 4] & route) == 0
    in_intersection = (inside[:, 5] & intersection) != 0
    return multiple_lanes, non_drivable, oncoming, in_intersection


def first_true(
    flags: Bool[Array, "... N"], k: int
) -> tuple[Int[Array, "... k"], Int[Array, "..."]]:
    """Indices of the first k True entries per row (N where fewer), and the True count.

    top_k of (flag, then lowest index): keeps the original order, which keeps a ring's
    edges together and is deterministic.
    """
    n = flags.shape[-1]
    order = jnp.arange(n, dtype=jnp.float32).reshape((1,) * (flags.ndim - 1) + (n,)) / n
    rank = flags.astype(jnp.float32) * 2.0 - order
    value, pick = lax.top_k(rank, k)
    return jnp.where(value > 0, pick, n), jnp.sum(flags, axis=-1)


_first_true = first_true


def ego_areas_culled(
    scene: PDMScene,
    states: Float[Array, "T 11"],
    max_polygons: int,
    windows: int = 4,
    max_edges: int | None = None,
):
    """`ego_areas` of one proposal, testing per window only the rings (and edges) that can
    matter (`_window_areas`). Returns (areas, overflow): overflow = some window met more
    rings or edges than allowed; where it is False the areas equal `ego_areas`'."""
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


def per_proposal(fn):
    """vmap over proposals (scene shared), then over scenes."""
    return jax.vmap(jax.vmap(fn, in_axes=(None, 0)), in_axes=(0, 0))


def ego_areas_batch(scenes: PDMScene, states: Float[Array, "B N 41 11"], config: PDMConfig):
    """`ego_areas` for every proposal of every scene through exact tiers.

    Tier 1 tests every window with the small budget: of rings of at most 32 edges, the
    `edges_per_window` edges that can meet a crossing ray (`_window_areas`; tier 2:
    `second_chance_edges`); of longer rings, the `chunks_per_window` edge chunks that can
    matter (`_pick_chunks`; tier 2: `second_chance_chunks`). More rings, edges or chunks
    overflow. The windows that overflow tier 1 are redone with the second-chance budget,
    compacted, `second_chance_fraction` of the windows per pass of a loop (one pass in the
    common case). Only if some window overflows
    that too does a lax.cond test every ring: the result never depends on the settings, only
    the time does.
    Why a loop of passes and not one pass plus a fallback that redoes every window: each
    tier is then traced and compiled once (the second tier at two sizes was a third of the
    score's compile time).
    """
    bsz, n, t = states.shape[:3]
    n_poly = scenes.polygon_layer.shape[-1]
    w = config.cull_windows

    def full():
        return per_proposal(ego_areas)(scenes, states)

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

    n_vert = scenes.polygon_vertices.shape[-2]
    chunked = config.chunks_per_window is not None and n_vert > _CHUNKED_ABOVE
    if chunked:
        tables = _chunk_tables(tables, config.chunk_edges)

    def run(budget, index=None):
        b, near, points, lo, hi = flat if index is None else (x[index] for x in flat)
        fn = functools.partial(_window_areas, budget=budget)
        if budget.chunks is not None:
            *picked, n_kept = _pick_chunks(tables, b, near, lo, hi, budget)
            return jax.vmap(fn)(*picked, points, lo, hi, n_kept)
        picked = _pick_polygons(tables, b, near, budget.polygons)  # slot None: a leafless tree
        return jax.vmap(fn)(*picked, points, lo, hi)

    def clamp(polygons, edges, chunks=None):
        return _Budget(min(polygons, n_poly, 32), edges, chunks)

    if chunked:
        second = clamp(config.second_chance_polygons, None, config.second_chance_chunks)
        first = clamp(config.polygons_per_window, None, config.chunks_per_window)
    else:
        second = clamp(config.second_chance_polygons, config.second_chance_edges)
        first = clamp(config.polygons_per_window, config.edges_per_window)
    areas, overflow = run(first)
    capacity = min(n_windows, max(1, math.ceil(config.second_chance_fraction * n_windows)))
    # The overflowing windows in index order, padded to whole passes with n_windows.
    n_passes = -(-n_windows // capacity)
    redo_all = jnp.nonzero(overflow, size=n_passes * capacity, fill_value=n_windows)[0]
    n_redo = jnp.sum(overflow)

    def one_pass(i, carry):
        areas, failed = carry
        redo = lax.dynamic_slice(redo_all, (i * capacity,), (capacity,))
        redo_areas, redo_overflow = run(second, jnp.minimum(redo, n_windows - 1))
        areas = tuple(a.at[redo].set(r, mode="drop") for a, r in zip(areas, redo_areas))
        return areas, failed | jnp.any(redo_overflow & (redo < n_windows))

    areas, failed = lax.fori_loop(
        0, (n_redo + capacity - 1) // capacity, one_pass, (areas, jnp.zeros((), bool))
    )

    def finish():  # (n_windows, S) each -> (B, N, T) each
        return tuple(a.reshape(bsz, n, w * s)[..., :t] for a in areas)

    return lax.cond(failed, full, finish)


__all__ = [
    "ego_areas",
    "ego_areas_batch",
    "ego_areas_culled",
    "ego_points",
    "isin",
    "points_in_objects",
]
