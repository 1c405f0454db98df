"""The chunk cull of long rings (horizontal edges, points on them) and the rounding of the
centreline projection, both against what they must equal bit for bit."""

from __future__ import annotations

from fractions import Fraction

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cfjax.kinematics import ego_box_corners
from cfjax.metrics import (
    MapLayer,
    PDMConfig,
    PDMScene,
    ego_areas,
    ego_areas_batch,
    project_onto_polyline,
    stack_scenes,
)
from cfjax.metrics.geometry import points_in_rings

_LINE = np.stack([np.linspace(-20, 60, 81), np.zeros(81)], -1)


def _strip(x0, x1, y0, y1, n):
    """The rectangle x0..x1, y0..y1 as a ring of n vertices (long sides subdivided)."""
    half = n // 2
    xs = np.linspace(x0, x1, half)
    lower = np.stack([xs, np.full(half, y0)], -1)
    upper = np.stack([xs[::-1], np.full(n - half, y1)], -1)
    return np.concatenate([lower, upper])


def test_chunk_cull_with_points_on_horizontal_edges_equals_testing_every_ring():
    # Lanes of 60-vertex strips (horizontal long sides cut into 29 edges) whose boundaries
    # pass exactly through ego corners: a horizontal edge crosses no ray but can hold a
    # point, which the chunk cull (`areas._pick_chunks`) must keep.
    rng = np.random.default_rng(0)
    n_paths, steps = 12, 41
    states = np.zeros((n_paths, steps, 11), np.float32)
    states[..., 0] = np.linspace(-5, 35, steps)[None] * rng.uniform(0.5, 1.0, (n_paths, 1))
    states[..., 1] = rng.uniform(-4, 4, (n_paths, 1)) + rng.normal(0, 0.3, (n_paths, steps))
    states[..., 2] = rng.choice([0.0, 0.0, 0.05], (n_paths, steps))
    corners = np.asarray(ego_box_corners(jnp.asarray(states[..., :3])))  # float32
    rings, layers, route = [], [], []
    for x0 in (-30.0, 0.0, 30.0):
        # Boundaries at corner ordinates of some steps (exactly representable) and lanes.
        ys = sorted({float(corners[i, 3 * i % steps, 0, 1]) for i in range(4)} | {-1.75, 1.75})
        for lo, hi in zip(ys[:-1], ys[1:]):
            rings.append(_strip(x0, x0 + 30.0, lo, hi, 60))
            layers.append(MapLayer.LANE)
            route.append(True)
        rings.append(_strip(x0, x0 + 30.0, -3.0, 3.0, 60))
        layers.append(MapLayer.ROADBLOCK)
        route.append(False)
    scene = PDMScene.from_polygons(rings, layers, _LINE, on_route=route, num_vertices=64)
    scenes = stack_scenes([scene])
    states = jnp.asarray(states[None])
    _, boundary = points_in_rings(
        jnp.asarray(corners.reshape(-1, 2)), scene.polygon_vertices, scene.polygon_vertex_mask
    )
    assert np.asarray(boundary).any()  # some corner lies on a ring
    per = jax.vmap(jax.vmap(ego_areas, in_axes=(None, 0)))
    want = [np.asarray(a) for a in jax.jit(per)(scenes, states)]
    assert want[1].any() and not want[1].all()  # some steps off road, some on
    batch = jax.jit(ego_areas_batch, static_argnums=2)
    for settings in (
        dict(),  # the defaults
        dict(chunk_edges=4, chunks_per_window=6, second_chance_chunks=12),
        dict(chunk_edges=16, chunks_per_window=3, second_chance_fraction=1.0),
        dict(chunk_edges=32, chunks_per_window=2, second_chance_chunks=2),  # to every ring
    ):
        got = batch(scenes, states, PDMConfig(**settings))
        for g, w in zip(got, want):
            np.testing.assert_array_equal(np.asarray(g), w, err_msg=str(settings))


def _fma(a, b, c, dtype):
    return dtype(float(Fraction(float(a)) * Fraction(float(b)) + Fraction(float(c))))


def _projection_reference(points, line, dtype):
    """`project_onto_polyline`'s rounding in numpy, one point at a time: products rounded
    before they are summed, t = dot * (1 / |b - a|^2), the first smallest distance, then
    s_k + t |b - a| both as one fma and rounded twice (the backend contracts that last
    multiply-add or not, by its code generation flags: the suite's fast-compile flags do
    not); the arc lengths s_k are those of the jitted cumsum."""
    a, b = line[:-1], line[1:]
    sx, sy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    len2 = sx * sx + sy * sy
    length = np.sqrt(len2)
    start = np.asarray(jax.jit(jnp.cumsum)(jnp.asarray(length)))
    start = np.concatenate([np.zeros(1, dtype), start[:-1]])
    inv = dtype(1) / np.where(len2 > 0, len2, dtype(1))
    out = []
    for px, py in points:
        t = ((px - a[:, 0]) * sx + (py - a[:, 1]) * sy) * inv
        t = np.where(len2 > 0, np.clip(t, dtype(0), dtype(1)), dtype(0))
        dx, dy = (a[:, 0] + t * sx) - px, (a[:, 1] + t * sy) - py
        k = int(np.argmin(dx * dx + dy * dy))
        out.append((_fma(t[k], length[k], start[k], dtype), start[k] + t[k] * length[k]))
    return np.asarray(out, dtype)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_centreline_projection_rounds_as_spelled_out(dtype, request):
    if dtype == np.float64:
        request.getfixturevalue("x64")
    rng = np.random.default_rng(1)
    theta = np.linspace(0, 5, 300)
    curvy = np.stack([30 * np.cos(theta), 30 * np.sin(theta)], -1)
    walk = np.cumsum(rng.normal(size=(300, 2)) * 0.5, 0) + np.stack([np.linspace(0, 200, 300),
                                                                    np.zeros(300)], -1)  # fmt: skip
    for line in (curvy, walk):
        line = line.astype(dtype)
        points = (line[rng.integers(0, 300, 150)] + rng.normal(size=(150, 2)) * 8).astype(dtype)
        got = np.asarray(jax.jit(project_onto_polyline)(points, line, jnp.ones(300, bool)), dtype)
        want = _projection_reference(points, line, dtype)
        assert np.all((got == want[:, 0]) | (got == want[:, 1])), (got, want)
