"""Map objects as rings (holes, MultiPolygon parts), the culling tiers on them, the PDMScene
builders, and nuPlan's rounding of the relative angle."""

from __future__ import annotations

import functools
from fractions import Fraction

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cfjax.kinematics import EGO_LENGTH, EGO_REAR_AXLE_TO_CENTER, EGO_WIDTH
from cfjax.metrics import (
    AgentSpec,
    MapLayer,
    PDMConfig,
    PDMScene,
    ego_areas,
    ego_areas_batch,
    ego_areas_culled,
    points_in_objects,
    relative_angle_deg,
    stack_scenes,
)


def _square(x0, y0, x1, y1):
    return [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]


_LINE = np.stack([np.linspace(-20, 40, 61), np.zeros(61)], -1)


def test_a_square_with_a_square_hole():
    rings = [_square(0, 0, 10, 10), _square(4, 4, 6, 6)]
    points = jnp.asarray(
        [(2, 2), (5, 5), (4, 5), (0, 5), (12, 5), (5, 3.9), (6, 6), (5, 6.1)], jnp.float32
    )
    want = [True, False, False, False, False, True, False, True]
    holed = PDMScene.from_polygons(rings, [17, 17], _LINE, objects=[7, 7])
    inside = np.asarray(points_in_objects(points, holed))
    np.testing.assert_array_equal(inside[:, 0], want)
    assert not inside[:, 1].any()  # the hole answers through its object's first ring
    # Without objects the hole is a polygon of its own: the centre is inside both.
    separate = PDMScene.from_polygons(rings, [17, 17], _LINE)
    inside = np.asarray(points_in_objects(points, separate))
    np.testing.assert_array_equal(inside[:, 0], [True, True, True, False, False, True, True, True])
    np.testing.assert_array_equal(
        inside[:, 1], [False, True, False, False, False, False, False, False]
    )


def _states(x, y, heading=0.0):
    """(T, 11) ego states at rest at the given rear-axle poses."""
    x, y = np.broadcast_arrays(np.asarray(x, np.float32), np.asarray(y, np.float32))
    s = np.zeros(x.shape + (11,), np.float32)
    s[..., 0], s[..., 1], s[..., 2] = x, y, heading
    return jnp.asarray(s)


def test_a_corner_in_a_hole_is_off_road_and_parts_are_one_lane():
    # Roadblock with a 1 x 1 m hole; the ego lane is a MultiPolygon cut by a 0.2 m gap
    # between the box centre and the front corners.
    gap = EGO_REAR_AXLE_TO_CENTER + 0.6
    rings = [
        _square(-30, -6, 60, 6),
        _square(20, -1.5 - 1.0, 21, -1.5),  # below the right corners at x = 20..21
        _square(-30, -2, gap, 2),
        _square(gap + 0.2, -2, 60, 2),
    ]
    layers = [MapLayer.ROADBLOCK] * 2 + [MapLayer.LANE] * 2
    on_route = [False, False, True, True]
    scene = PDMScene.from_polygons(rings, layers, _LINE, on_route=on_route, objects=[0, 0, 1, 1])
    # Rear axle at x = 0 (the box spans the gap), then with the rear-right corner at
    # (20.5, -2.0), inside the hole, then clear of it.
    y_hole = -1.5 - 0.5 + EGO_WIDTH / 2
    states = _states([0.0, 20.5 + EGO_LENGTH / 2 - EGO_REAR_AXLE_TO_CENTER, 30.0],
                     [0.0, y_hole, 0.0])  # fmt: skip
    multiple, non_drivable, oncoming, _ = (np.asarray(a) for a in ego_areas(scene, states))
    np.testing.assert_array_equal(non_drivable, [False, True, False])
    np.testing.assert_array_equal(multiple, [False, False, False])
    np.testing.assert_array_equal(oncoming, [False, False, False])
    # The same rings without objects: the hole counts as road and the two parts as two lanes.
    plain = scene.replace(polygon_object=None)
    multiple, non_drivable, _, _ = (np.asarray(a) for a in ego_areas(plain, states))
    np.testing.assert_array_equal(non_drivable, [False, False, False])
    np.testing.assert_array_equal(multiple, [True, False, False])


def _ring_world(rng, n_objects=6):
    """Objects of random layers, each a square exterior with 0-2 square holes, some in two
    parts, over a 60 x 30 m area; returned with 12 rear-axle paths of 41 steps through it."""
    rings, layers, objects, route = [], [], [], []
    for o in range(n_objects):
        layer = rng.choice([MapLayer.ROADBLOCK, MapLayer.LANE, MapLayer.INTERSECTION])
        for _ in range(rng.integers(1, 3)):
            x0, y0 = rng.uniform(-5, 45), rng.uniform(-15, 5)
            w, h = rng.uniform(8, 25), rng.uniform(6, 15)
            rings.append(_square(x0, y0, x0 + w, y0 + h))
            for _hole in range(rng.integers(0, 3)):
                hx, hy = rng.uniform(x0 + 1, x0 + w - 3), rng.uniform(y0 + 1, y0 + h - 3)
                rings.append(_square(hx, hy, hx + rng.uniform(0.5, 2), hy + rng.uniform(0.5, 2)))
            n_new = len(rings) - len(layers)
            layers += [int(layer)] * n_new
            objects += [o] * n_new
            route += [bool(o % 2)] * n_new
    t = np.linspace(0, 4, 41)
    paths = []
    for _ in range(12):
        v, y0, dy = rng.uniform(2, 12), rng.uniform(-10, 8), rng.uniform(-2, 2)
        x = rng.uniform(-3, 10) + v * t
        y = y0 + dy * t
        heading = np.full_like(t, np.arctan2(dy, v))
        paths.append(np.stack([x, y, heading], -1))
    return rings, layers, objects, route, np.stack(paths)


def test_culling_tiers_equal_testing_every_ring_on_objects_with_holes():
    rng = np.random.default_rng(3)
    scenes, all_states = [], []
    for _ in range(2):
        rings, layers, objects, route, paths = _ring_world(rng)
        scenes.append(
            PDMScene.from_polygons(
                rings,
                layers,
                _LINE,
                on_route=route,
                objects=objects,
                num_polygons=40,
                num_vertices=4,
            )
        )
        s = np.zeros(paths.shape[:2] + (11,), np.float32)
        s[..., :3] = paths
        all_states.append(s)
    scenes, states = stack_scenes(scenes), jnp.asarray(np.stack(all_states))
    per = jax.vmap(jax.vmap(ego_areas, in_axes=(None, 0)))
    want = [np.asarray(a) for a in jax.jit(per)(scenes, states)]
    assert want[1].any() and not want[1].all()  # some steps off road, some on
    batch = jax.jit(ego_areas_batch, static_argnums=2)
    for settings in (
        dict(polygons_per_window=3, edges_per_window=12, second_chance_fraction=1.0),
        dict(polygons_per_window=2, second_chance_polygons=3),  # too small: every ring
    ):
        got = batch(scenes, states, PDMConfig(**settings))
        for g, w in zip(got, want):
            np.testing.assert_array_equal(np.asarray(g), w, err_msg=str(settings))
    one = functools.partial(ego_areas_culled, max_polygons=3, max_edges=8)
    culled, overflow = jax.jit(jax.vmap(jax.vmap(one, in_axes=(None, 0))))(scenes, states)
    overflow = np.asarray(overflow)
    assert overflow.any() and not overflow.all()
    for c, w in zip(culled, want):
        np.testing.assert_array_equal(np.asarray(c)[~overflow], w[~overflow])


def _densify(ring, per_side):
    """The ring with each side cut into `per_side` edges (same polygon, more vertices)."""
    ring = np.asarray(ring, np.float64)
    nxt = np.roll(ring, -1, axis=0)
    f = np.arange(per_side)[:, None] / per_side
    return np.concatenate([a + f * (b - a) for a, b in zip(ring, nxt)])


def test_chunk_cull_of_long_rings_equals_testing_every_ring():
    # Rings of 4 x 19 = 76 edges (3 chunks of 32): the first tier tests only the chunks that
    # can meet a crossing ray (`areas._pick_chunks`); over its budget, windows are redone
    # by the next tiers. Every setting gives the flags of testing every ring.
    rng = np.random.default_rng(4)
    scenes, all_states = [], []
    for _ in range(2):
        rings, layers, objects, route, paths = _ring_world(rng)
        scenes.append(
            PDMScene.from_polygons(
                [_densify(r, 19) for r in rings],
                layers,
                _LINE,
                on_route=route,
                objects=objects,
                num_polygons=40,
                num_vertices=80,
            )
        )
        s = np.zeros(paths.shape[:2] + (11,), np.float32)
        s[..., :3] = paths
        all_states.append(s)
    scenes, states = stack_scenes(scenes), jnp.asarray(np.stack(all_states))
    per = jax.vmap(jax.vmap(ego_areas, in_axes=(None, 0)))
    want = [np.asarray(a) for a in jax.jit(per)(scenes, states)]
    assert want[1].any() and not want[1].all()
    batch = jax.jit(ego_areas_batch, static_argnums=2)
    for settings in (
        dict(),  # the defaults
        dict(polygons_per_window=4, chunks_per_window=3, second_chance_fraction=1.0),
        dict(polygons_per_window=4, chunks_per_window=2, second_chance_polygons=3),
    ):
        got = batch(scenes, states, PDMConfig(**settings))
        for g, w in zip(got, want):
            np.testing.assert_array_equal(np.asarray(g), w, err_msg=str(settings))


def test_rings_of_one_object_must_agree():
    with pytest.raises(ValueError, match="polygon_layer: the rings of object 3"):
        PDMScene.from_polygons(
            [_square(0, 0, 1, 1), _square(2, 0, 3, 1)], [17, 0], _LINE, objects=[3, 3]
        )


def test_builders_fill_the_padded_layout():
    scene = PDMScene.from_polygons(
        [_square(-10, -2, 50, 2), _square(-10, -6, 50, 2)], [0, 17], _LINE,
        on_route=[True, False], num_polygons=4, num_vertices=6, num_centerline=80, num_agents=3,
    )  # fmt: skip
    assert scene.polygon_vertices.shape == (4, 6, 2) and scene.agent_box.shape == (3, 51, 5)
    np.testing.assert_array_equal(scene.polygon_layer, [0, 17, -1, -1])
    np.testing.assert_array_equal(scene.polygon_vertex_mask.sum(-1), [4, 4, 0, 0])
    assert int(scene.centerline_mask.sum()) == 61 and not scene.agent_valid.any()
    np.testing.assert_allclose(scene.centerline[:61, 2], 0.0)
    scene = scene.with_agents([AgentSpec(0, 20.0, 0.0, vx=5.0), AgentSpec(4, 30.0, 1.0, 0.3)])
    np.testing.assert_array_equal(scene.agent_type, [0, 4, -1])
    np.testing.assert_array_equal(scene.agent_is_dynamic, [True, False, False])
    np.testing.assert_allclose(scene.agent_box[0, 50], [45.0, 0.0, 0.0, 4.6, 1.9], rtol=1e-6)
    np.testing.assert_allclose(scene.agent_box[1, 0], [30.0, 1.0, 0.3, 4.6, 1.9], rtol=1e-6)
    np.testing.assert_array_equal(scene.agent_present.sum(-1), [51, 51, 0])
    np.testing.assert_allclose(scene.agent_velocity[0, 7], [5.0, 0.0])
    assert stack_scenes([scene, scene]).agent_box.shape == (2, 3, 51, 5)
    with pytest.raises(ValueError, match="4 agents for 3 slots"):
        scene.with_agents([AgentSpec(0, 0.0, 0.0)] * 4)
    with pytest.raises(ValueError, match="num_polygons=1"):
        PDMScene.from_polygons([_square(0, 0, 1, 1)] * 2, [0, 0], _LINE, num_polygons=1)


def _fma(a: float, b: float, c: float) -> float:
    return float(Fraction(a) * Fraction(b) + Fraction(c))


@pytest.mark.usefixtures("x64")
def test_relative_angle_rounds_as_numpy_and_is_nan_for_points_dead_ahead():
    # Points exactly on the heading line at UTM-size coordinates: the dot product of the two
    # unit vectors rounds to 1 or just above it (NaN), as numpy's does on the same inputs
    # with OpenBLAS's fma kernel. Other hosts' kernels round the plain sum (`_numpy_dot2`):
    # there numpy's dot must be that sum, and cfjax still follows the fma.
    rng = np.random.default_rng(0)
    n = 400
    pose = np.stack([rng.uniform(3e5, 4.7e6, n), rng.uniform(1e5, 4.7e6, n),
                     rng.uniform(-np.pi, np.pi, n)], -1)  # fmt: skip
    r = rng.uniform(3.0, 60.0, n)
    point = pose[:, :2] + r[:, None] * np.stack([np.cos(pose[:, 2]), np.sin(pose[:, 2])], -1)
    got = np.asarray(jax.jit(relative_angle_deg)(jnp.asarray(pose), jnp.asarray(point)))
    want, host_fma, host_plain = [], [], []
    for (x, y, h), (px, py) in zip(pose, point):
        v0, v1 = px - x, py - y
        norm = np.sqrt(_fma(v1, v1, v0 * v0))
        u0, u1 = v0 / norm, v1 / norm
        e0, e1 = np.cos(h), np.sin(h)
        want.append(_fma(e1, u1, e0 * u0))  # fma(a1, b1, a0 b0): the fma kernel's 2-vector dot
        numpy_dot = np.dot(np.array([e0, e1]), np.array([v0, v1]) / np.linalg.norm([v0, v1]))
        host_fma.append(numpy_dot == want[-1])
        plain_norm = np.sqrt(v0 * v0 + v1 * v1)
        host_plain.append(numpy_dot == e0 * (v0 / plain_norm) + e1 * (v1 / plain_norm))
    assert all(host_fma) or all(host_plain), "numpy's 2-vector dot is neither rounding"
    want = np.asarray(want)
    np.testing.assert_array_equal(np.isnan(got), want > 1.0)
    assert 0 < np.sum(want > 1.0) < n
    robust = jax.jit(functools.partial(relative_angle_deg, nan_quirk=False))
    assert not np.isnan(np.asarray(robust(jnp.asarray(pose), jnp.asarray(point)))).any()
