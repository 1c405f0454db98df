"""Geometry predicates on padded arrays against shapely, plus the exact-boundary cases."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from shapely.geometry import LineString, Point, Polygon

from cfjax.kinematics import box_corners
from cfjax.metrics import geometry as G


def _random_polygon(rng, n):
    """A star-shaped (hence simple) polygon with n vertices."""
    ang = np.sort(rng.uniform(0, 2 * np.pi, n))
    rad = rng.uniform(2.0, 6.0, n)
    return np.stack([rad * np.cos(ang), rad * np.sin(ang)], -1) + rng.uniform(-2, 2, 2)


def test_points_in_padded_polygons_match_shapely_contains():
    rng = np.random.default_rng(0)
    n_poly, n_vert = 12, 20
    verts = np.zeros((n_poly, n_vert, 2))
    mask = np.zeros((n_poly, n_vert), bool)
    polys = []
    for p in range(n_poly):
        n = int(rng.integers(3, n_vert + 1))
        v = _random_polygon(rng, n)
        verts[p], verts[p, :n], mask[p, :n] = v[0], v, True
        polys.append(Polygon(v))
    pts = rng.uniform(-9, 9, (400, 2))
    # Put some points exactly on vertices: shapely `contains` says False there.
    pts[:12] = verts[np.arange(12), 0]
    got = np.asarray(jax.jit(G.points_in_polygons)(pts, verts, mask))
    want = np.array([[poly.contains(Point(*q)) for poly in polys] for q in pts])
    np.testing.assert_array_equal(got, want)
    assert want.any() and not want.all()


def test_point_on_an_axis_aligned_edge_is_outside():
    square = jnp.array([[[0.0, 0.0], [4.0, 0.0], [4.0, 2.0], [0.0, 2.0]]])
    mask = jnp.ones((1, 4), bool)
    pts = jnp.array([[2.0, 2.0], [2.0, 2.0 - 1e-6], [4.0, 1.0], [0.0, 0.0], [2.0, 1.0]])
    got = G.points_in_polygons(pts, square, mask)[:, 0]
    np.testing.assert_array_equal(got, [False, True, False, False, True])


def _boxes(rng, n, spread):
    xy = rng.uniform(-spread, spread, (n, 2))
    h = rng.uniform(-np.pi, np.pi, n)
    lw = rng.uniform(0.5, 5.0, (n, 2))
    return np.asarray(box_corners(xy[:, 0], xy[:, 1], h, lw[:, 0], lw[:, 1]))


def test_box_overlap_and_bumper_segment_match_shapely():
    rng = np.random.default_rng(1)
    a, b = _boxes(rng, 500, 4.0), _boxes(rng, 500, 4.0)
    got = np.asarray(jax.jit(G.boxes_intersect)(a, b))
    want = np.array([Polygon(p).intersects(Polygon(q)) for p, q in zip(a, b)])
    np.testing.assert_array_equal(got, want)
    assert 0.2 < want.mean() < 0.8
    seg = np.asarray(jax.jit(G.segment_intersects_box)(a[:, 0], a[:, 3], b))
    want_seg = np.array([LineString([p[0], p[3]]).intersects(Polygon(q)) for p, q in zip(a, b)])
    np.testing.assert_array_equal(seg, want_seg)
    assert want_seg.any() and not want_seg.all()


def test_touching_boxes_intersect():
    a = np.asarray(box_corners(0.0, 0.0, 0.0, 2.0, 2.0))
    touching = np.asarray(box_corners(2.0, 0.5, 0.0, 2.0, 2.0))  # shares the edge x = 1
    apart = np.asarray(box_corners(2.0 + 1e-5, 0.5, 0.0, 2.0, 2.0))
    assert bool(G.boxes_intersect(a, touching)) and not bool(G.boxes_intersect(a, apart))
    assert Polygon(a).intersects(Polygon(touching))
    # Bumper segment from (1, 1) to (1, -1) touches the box edge x = 1.
    assert bool(G.segment_intersects_box(a[0], a[3], touching))


def test_projection_matches_shapely_line_locate_point():
    rng = np.random.default_rng(2)
    t = np.linspace(0, 3 * np.pi, 60)
    line = np.stack([10 * t, 8 * np.sin(t)], -1)
    line[20] = line[19]  # a zero-length segment
    pad = 5
    padded = np.concatenate([line, np.repeat(line[-1:], pad, 0) + 50.0], 0)
    mask = np.arange(len(padded)) < len(line)
    pts = rng.uniform([-20, -15], [110, 15], (300, 2))
    got = np.asarray(jax.jit(G.project_onto_polyline)(pts, padded, mask))
    ls = LineString(line)
    want = np.array([ls.project(Point(*q)) for q in pts])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-4)
    assert got.min() == 0.0 and np.isclose(got.max(), ls.length, atol=1e-4)


def test_points_in_polygons_by_edges_equals_the_ring_version():
    # The flat edge list (every edge, each tagged with its polygon slot, in shuffled order)
    # gives the ring version's answer, boundary points included, for up to 32 polygons; so
    # does the ray along -x (the side sign flipped), which `_window_areas` uses per polygon.
    rng = np.random.default_rng(1)
    n_poly, n_vert = 32, 12
    verts = np.zeros((n_poly, n_vert, 2))
    mask = np.zeros((n_poly, n_vert), bool)
    for p in range(n_poly):
        n = int(rng.integers(3, n_vert + 1))
        v = _random_polygon(rng, n)
        verts[p], verts[p, :n], mask[p, :n] = v[0], v, True
    verts = verts.astype(np.float32)
    pts = rng.uniform(-9, 9, (300, 2)).astype(np.float32)
    pts[:16] = verts[np.arange(16), 0]  # on a vertex: outside
    pts[16:32] = 0.5 * (verts[np.arange(16), 0] + verts[np.arange(16), 1])  # near an edge
    edges = jax.jit(G.polygon_edges)(verts, mask)
    edges = {k: np.asarray(v).reshape(-1) for k, v in edges.items()}
    order = rng.permutation(n_poly * n_vert)
    edges = {k: v[order] for k, v in edges.items()}
    slot = (np.arange(n_poly * n_vert) // n_vert)[order]
    got = jax.jit(G.points_in_polygons_by_edges, static_argnums=3)(pts, edges, slot, n_poly)
    want = np.asarray(jax.jit(G.points_in_polygons)(pts, verts, mask))
    np.testing.assert_array_equal(got, want)
    assert want.any() and not want[np.arange(16), np.arange(16)].any()
    leftward = {**edges, "up": -edges["up"]}
    got = jax.jit(G.points_in_polygons_by_edges, static_argnums=3)(pts, leftward, slot, n_poly)
    np.testing.assert_array_equal(got, want)
    # float64 takes the scanned variant (`_bits_scanned`); an edge count that is not a
    # multiple of the chunk exercises its padding.
    with jax.enable_x64(True):
        pts64, verts64 = jnp.asarray(pts, jnp.float64), jnp.asarray(verts, jnp.float64)
        as64 = {k: v.reshape(-1)[order] for k, v in G.polygon_edges(verts64, mask).items()}
        real = np.asarray(as64["valid"])  # only the real edges: a count that is not a
        assert real.sum() % G._CHUNK != 0  # multiple of the chunk exercises the padding
        as64 = {k: v[real] for k, v in as64.items()}
        got = jax.jit(G.points_in_polygons_by_edges, static_argnums=3)(
            pts64, as64, slot[real], n_poly
        )
        want = jax.jit(G.points_in_polygons)(pts64, verts64, mask)
    np.testing.assert_array_equal(got, want)
    with pytest.raises(ValueError, match="at most 32"):
        G.points_in_polygons_by_edges(pts, edges, slot, 33)
