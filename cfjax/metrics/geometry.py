"""Planar predicates of the PDM score on padded arrays (shapely semantics, NAVSIM's choices).

- `points_in_polygons`: strict containment (a point on the boundary is outside), even-odd
  crossing rule on padded rings; shapely `contains` for simple polygons.
- `boxes_intersect`: convex quad vs quad by the separating-axis test; touching counts
  (shapely `intersects`).
- `segment_intersects_box`: segment vs convex quad, separating axes of both; touching counts.
- `project_onto_polyline`: arc length of the closest point (shapely `line_locate_point`,
  first segment on ties).
All take any number of leading batch dims and broadcast like numpy.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool, Float, Int


def _next_vertex(
    vertices: Float[Array, "... V 2"], mask: Bool[Array, "... V"]
) -> Float[Array, "... V 2"]:
    """Vertex k + 1 of each ring, wrapping to vertex 0 after the last real one (mask prefix)."""
    rolled = jnp.roll(vertices, -1, axis=-2)
    rolled_mask = jnp.roll(mask, -1, axis=-1)
    return jnp.where(rolled_mask[..., None], rolled, vertices[..., :1, :])


def polygon_edges(
    vertices: Float[Array, "... P V 2"], vertex_mask: Bool[Array, "... P V"]
) -> dict[str, Float[Array, "... P V"]]:
    """Per-edge terms of padded rings: edge k runs from vertex k to vertex k + 1 (wrapping).

    Keys: ax, ay (start), dx, dy (direction), x_lo, x_hi, y_lo, y_hi (bounding box), up
    (+1 if dy > 0 else -1), valid (a real vertex starts the edge).
    """
    b = _next_vertex(vertices, vertex_mask)
    ax, ay = vertices[..., 0], vertices[..., 1]
    dx, dy = b[..., 0] - ax, b[..., 1] - ay
    return {
        "ax": ax,
        "ay": ay,
        "dx": dx,
        "dy": dy,
        "x_lo": jnp.minimum(ax, b[..., 0]),
        "x_hi": jnp.maximum(ax, b[..., 0]),
        "y_lo": jnp.minimum(ay, b[..., 1]),
        "y_hi": jnp.maximum(ay, b[..., 1]),
        "up": jnp.where(dy > 0, 1.0, -1.0).astype(vertices.dtype),
        "valid": vertex_mask,
    }


def _lift(x, ndim: int):
    """x with leading size-1 axes up to `ndim` (numpy's broadcasting, made explicit)."""
    return x.reshape((1,) * (ndim - x.ndim) + x.shape)


def _crossings(px, py, e) -> tuple[Bool[Array, "..."], Bool[Array, "..."]]:
    """(the +x ray from p crosses edge e, p lies on e), broadcasting p against e."""
    ndim = max(px.ndim, py.ndim, *(v.ndim for v in e.values()))
    px, py = _lift(px, ndim), _lift(py, ndim)
    e = {k: _lift(v, ndim) for k, v in e.items()}
    cross = e["dx"] * (py - e["ay"]) - e["dy"] * (px - e["ax"])
    y_lo = e["y_lo"]
    if "valid" in e:  # else padding edges already have y_lo = inf
        y_lo = jnp.where(e["valid"], y_lo, jnp.inf)  # padding edges match no y
    in_y = py >= y_lo
    crossing = in_y & (py < e["y_hi"]) & (cross * e["up"] > 0)
    on_edge = (cross == 0) & in_y & (py <= e["y_hi"]) & (px >= e["x_lo"]) & (px <= e["x_hi"])
    return crossing, on_edge


def points_in_polygons(
    points: Float[Array, "... N 2"],
    vertices: Float[Array, "... P V 2"],
    vertex_mask: Bool[Array, "... P V"],
) -> Bool[Array, "... N P"]:
    """Strict point-in-polygon for every (point, polygon) pair.

    Inside = odd number of edges a -> b crossing the ray +x from the point p (half-open rule
    on y: min(a_y, b_y) <= p_y < max(a_y, b_y), and p left of the edge taken upwards, i.e.
    cross = (b - a) x (p - a) has the sign of b_y - a_y) AND p on no edge (cross = 0 inside
    the edge's bounding box). Padded vertices contribute no edges. Per-edge terms are
    computed once per polygon; the per-(point, edge) work is one fused integer reduction.
    """
    parity, boundary = points_in_rings(points, vertices, vertex_mask)
    return parity & ~boundary


def points_in_rings(
    points: Float[Array, "... N 2"],
    vertices: Float[Array, "... P V 2"],
    vertex_mask: Bool[Array, "... P V"],
) -> tuple[Bool[Array, "... N P"], Bool[Array, "... N P"]]:
    """(odd number of +x-ray crossings, the point lies on the ring) for every (point, ring).

    The two halves of `points_in_polygons`, kept apart so that rings can be combined into
    objects with holes and several parts: a point is strictly inside an object iff its
    crossing parities XOR to 1 over the object's rings and it lies on none of them.
    """
    e = {k: v[..., None, :, :] for k, v in polygon_edges(vertices, vertex_mask).items()}
    px, py = points[..., :, None, None, 0], points[..., :, None, None, 1]
    crossing, on_edge = _crossings(px, py, e)  # (..., N, P, V)
    # V < 2**16 edges per ring: the low bits count crossings, the high bits boundary hits.
    total = jnp.sum(crossing.astype(jnp.int32) + on_edge.astype(jnp.int32) * 65536, axis=-1)
    return total % 2 == 1, total >= 65536


def points_in_polygons_bits(
    points: Float[Array, "... N 2"],
    edges: dict[str, Float[Array, "... E"]],
    slot: Int[Array, "... E"],
) -> Int[Array, "... N"]:
    """Packed strict containment from a flat list of edges, each tagged with its polygon slot
    (0..31): bit m of the uint32 result says the point is inside polygon m.

    An edge of slot m contributes bit m: an XOR reduction over the list gives every
    polygon's crossing parity, an OR reduction whether the point lies on one of its edges.
    Equal to the ring version when the list holds every edge that can cross the points' rays
    or touch them.
    Why two plain reductions over chunks of 32 edges: XLA's CPU backend vectorises an XOR /
    OR reduction over up to 32 elements (0.4 ns per point and edge here) but not a longer
    one, nor one with a custom combiner (both flags in one word): those run 10-20x slower.
    """
    px, py = points[..., :, None, 0], points[..., :, None, 1]
    bits = jnp.left_shift(jnp.uint32(1), slot.astype(jnp.uint32))
    if points.dtype == jnp.float64:
        return _bits_scanned(px, py, edges, bits)
    parity = boundary = None
    for start in range(0, slot.shape[-1], _CHUNK):
        e = {k: v[..., None, start : start + _CHUNK] for k, v in edges.items()}
        p, b = _chunk_bits(px, py, e, bits[..., None, start : start + _CHUNK])
        parity = p if parity is None else parity ^ p
        boundary = b if boundary is None else boundary | b
    return parity & ~boundary  # odd crossings and no boundary hit


def _chunk_bits(px, py, e, bit) -> tuple[Int[Array, "... N"], Int[Array, "... N"]]:
    """(crossing parity, boundary) words of the points against one chunk of <= 32 edges."""
    zero = jnp.uint32(0)
    crossing, on_edge = _crossings(px, py, e)  # (..., N, chunk)
    parity = jnp.bitwise_xor.reduce(jnp.where(crossing, bit, zero), axis=-1)
    return parity, jnp.bitwise_or.reduce(jnp.where(on_edge, bit, zero), axis=-1)


def _bits_scanned(px, py, edges, bits):
    """`points_in_polygons_bits` with a lax.scan over the chunks: same result, 2x slower, but
    in float64 (the parity path) XLA takes ~10x longer to compile the unrolled chunks inside
    the windowed area test (55 s vs 4 s for `_ego_areas_batch` on the fixture scenes)."""
    bits = jnp.broadcast_to(bits, edges["ax"].shape)
    n_edges = bits.shape[-1]
    n_chunks = -(-n_edges // _CHUNK)
    pad = n_chunks * _CHUNK - n_edges

    def chunks(x, fill):  # (..., E) -> (n_chunks, ..., 1, chunk); padding edges match no y
        x = jnp.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, pad)], constant_values=fill)
        x = x.reshape(x.shape[:-1] + (n_chunks, _CHUNK))
        return jnp.moveaxis(x, -2, 0)[..., None, :]

    xs = {k: chunks(v, jnp.inf if k == "y_lo" else 0) for k, v in edges.items()}
    xs["bit"] = chunks(bits, 0)

    def step(carry, e):
        p, b = _chunk_bits(px, py, e, e["bit"])
        return (carry[0] ^ p, carry[1] | b), None

    init = jnp.zeros(jnp.broadcast_shapes(px.shape[:-1], bits.shape[:-1] + (1,)), jnp.uint32)
    (parity, boundary), _ = lax.scan(step, (init, init), xs)
    return parity & ~boundary


_CHUNK = 32  # edges per reduction, see `points_in_polygons_bits`


def points_in_polygons_by_edges(
    points: Float[Array, "... N 2"],
    edges: dict[str, Float[Array, "... E"]],
    slot: Int[Array, "... E"],
    num_polygons: int,
) -> Bool[Array, "... N M"]:
    """`points_in_polygons_bits` unpacked to (..., N, num_polygons) booleans (at most 32)."""
    if num_polygons > 32:
        raise ValueError(f"points_in_polygons_by_edges: at most 32 polygons, got {num_polygons}")
    inside = points_in_polygons_bits(points, edges, slot)
    shifts = jnp.arange(num_polygons, dtype=jnp.uint32).reshape((1,) * inside.ndim + (-1,))
    return (jnp.right_shift(inside[..., None], shifts) & 1) == 1


def _edge_normals(quad: Float[Array, "... 4 2"]) -> list[tuple[Array, Array]]:
    """The two distinct edge normals (x, y) of a rectangle-like convex quad (edges 0-1, 1-2)."""
    normals = []
    for i in (0, 1):
        ex = quad[..., i + 1, 0] - quad[..., i, 0]
        ey = quad[..., i + 1, 1] - quad[..., i, 1]
        normals.append((-ey, ex))
    return normals


def _separated(axes: list[tuple[Array, Array]], p: Array, q: Array) -> Bool[Array, "..."]:
    """Some axis on which the projections of the point sets p, q (..., n, 2) are strictly apart.

    Unrolled over the few axes and points (static sizes) so that XLA fuses the whole test into
    one elementwise kernel instead of materialising (..., axes, points) products.
    """
    apart = None
    for nx, ny in axes:
        proj_p = [nx * p[..., k, 0] + ny * p[..., k, 1] for k in range(p.shape[-2])]
        proj_q = [nx * q[..., k, 0] + ny * q[..., k, 1] for k in range(q.shape[-2])]
        p_lo, p_hi = functools.reduce(jnp.minimum, proj_p), functools.reduce(jnp.maximum, proj_p)
        q_lo, q_hi = functools.reduce(jnp.minimum, proj_q), functools.reduce(jnp.maximum, proj_q)
        gap = (p_hi < q_lo) | (q_hi < p_lo)
        apart = gap if apart is None else apart | gap
    return apart


def boxes_intersect(
    box_a: Float[Array, "... 4 2"], box_b: Float[Array, "... 4 2"]
) -> Bool[Array, "..."]:
    """Oriented boxes (corner order FL, RL, RR, FR) intersect, touching included."""
    return ~_separated(_edge_normals(box_a) + _edge_normals(box_b), box_a, box_b)


def segment_intersects_box(
    start: Float[Array, "... 2"], end: Float[Array, "... 2"], box: Float[Array, "... 4 2"]
) -> Bool[Array, "..."]:
    """Segment [start, end] meets the convex box (touching included).

    Separating axes: the box's two edge normals and the segment's normal.
    """
    seg_normal = (-(end[..., 1] - start[..., 1]), end[..., 0] - start[..., 0])
    seg_pts = jnp.stack([start, end], -2)
    return ~_separated(_edge_normals(box) + [seg_normal], seg_pts, box)


def project_onto_polyline(
    points: Float[Array, "... N 2"],
    polyline: Float[Array, "... C 2"],
    mask: Bool[Array, "... C"],
) -> Float[Array, "... N"]:
    """Arc length along the polyline of the closest point to each point.

    Per segment k: t = clip((p - a).(b - a) / |b - a|^2, 0, 1), distance |a + t (b - a) - p|;
    the first segment with the smallest distance wins; result = s_k + t |b - a|. Segments
    past the last real point (mask prefix) are ignored.

    Rounding, kept bit for bit from the earlier (..., N, C, 2) form of this function: every
    product is rounded before it is summed (no fused multiply-add), t multiplies by the
    rounded reciprocal 1 / |b - a|^2, and the result is the fma s_k + t |b - a|. Why the
    products are multiplied by `one` (1.0, computed from the mask so that XLA cannot fold
    it): XLA's CPU backend lets LLVM contract a product feeding an add into an fma; a product
    feeding another product is rounded, and (x y) 1 + z then rounds as x y + z without fma
    (an optimization_barrier does not help: XLA's CPU pipeline removes it before fusion).
    Why component-wise at all: the sums over a minor axis of 2 ran ~10x slower.
    """
    a = polyline[..., :-1, :]
    b = polyline[..., 1:, :]
    seg_ok = mask[..., 1:]
    one = 1.0 + (jnp.sum(mask, -1, dtype=jnp.int32) >> 30).astype(polyline.dtype)  # C < 2^30
    one = one[..., None]  # (..., 1)
    sx, sy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]  # (..., C-1)
    seg_len2 = (sx * sx) * one + (sy * sy) * one
    seg_len = jnp.sqrt(seg_len2)
    start = jnp.concatenate(
        [jnp.zeros_like(seg_len[..., :1]), jnp.cumsum(jnp.where(seg_ok, seg_len, 0.0), -1)], -1
    )[..., :-1]
    inv_len2 = (1.0 / jnp.where(seg_len2 > 0, seg_len2, 1.0))[..., None, :]
    one = one[..., None]  # (..., 1, 1)
    ax, ay = a[..., None, :, 0], a[..., None, :, 1]  # (..., 1, C-1)
    sx, sy = sx[..., None, :], sy[..., None, :]
    px, py = points[..., :, None, 0], points[..., :, None, 1]  # (..., N, 1)
    t = (((px - ax) * sx) * one + ((py - ay) * sy) * one) * inv_len2
    t = jnp.where(seg_len2[..., None, :] > 0, jnp.clip(t, 0.0, 1.0), 0.0)
    dx, dy = (ax + (t * sx) * one) - px, (ay + (t * sy) * one) - py
    dist2 = jnp.where(seg_ok[..., None, :], (dx * dx) * one + (dy * dy) * one, jnp.inf)
    k = jnp.argmin(dist2, axis=-1)  # (..., N)
    s_k = jnp.take_along_axis(start[..., None, :], k[..., None], axis=-1)[..., 0]
    t_k = jnp.take_along_axis(t, k[..., None], axis=-1)[..., 0]
    len_k = jnp.take_along_axis(seg_len[..., None, :], k[..., None], axis=-1)[..., 0]
    return s_k + t_k * len_k
