"""PDM score: parity with NAVSIM v1.1 on the 66 fixture scenes, and behaviour properties."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import load_fixture
from pdm_oracle import _strip, fixture_scenes, navsim_times_us

from cfjax.metrics import (
    PDMConfig,
    PDMScene,
    ego_areas,
    ego_areas_culled,
    pdm_score,
    pdm_score_states,
    recentre,
)
from cfjax.metrics.pdm import _first_hits

SUB_SCORES = ("nc", "dac", "ddc", "ttc", "ep", "comfort", "pdms", "progress_raw")
_FIXTURE_NAME = {"pdms": "score", "collision_time": "collision_time_idx"}
_FIXTURE_NAME["ttc_time"] = "ttc_time_idx"
_score = jax.jit(pdm_score)
_score_states = jax.jit(pdm_score_states)


def _scene(fields: dict) -> PDMScene:
    return PDMScene(**{k: jnp.asarray(v) for k, v in fields.items() if not k.startswith("_")})


@pytest.fixture(scope="module")
def fixture():
    d = load_fixture("navsim_pdm/scorer_scenes.npz")
    with jax.enable_x64(True):
        scenes = _scene(fixture_scenes(d)).validate()
    return d, scenes


def _assert_matches(result, d, proposal=1, float_atol=1e-9, times=True):
    names = d["scene_name"]
    for key in SUB_SCORES + (("collision_time", "ttc_time") if times else ()):
        got = np.asarray(getattr(result, key))[:, 0]
        want = d[_FIXTURE_NAME.get(key, key)][:, proposal]
        tol = float_atol if key in ("ep", "pdms", "progress_raw") else 0.0
        with np.errstate(invalid="ignore"):  # inf - inf for "no collision"
            bad = ~((got == want) | (np.abs(got - want) <= tol))
        assert not bad.any(), f"{key}: {list(names[bad])} got {got[bad]} want {want[bad]}"


@pytest.mark.usefixtures("x64")
def test_all_sub_scores_from_simulated_states(fixture):
    d, scenes = fixture
    states = jnp.asarray(d["simulated_states"])
    result = _score_states(scenes, states[:, 1:], states[:, 0])
    _assert_matches(result, d, float_atol=1e-9)
    # The reference (PDM-Closed, index 0) scored as a candidate against itself.
    as_candidate = _score_states(scenes, states[:, :1], states[:, 0])
    for key in ("nc", "dac", "ddc", "ttc", "comfort", "progress_raw"):
        np.testing.assert_allclose(as_candidate.__getattribute__(key)[:, 0], d[key][:, 0],
                                   atol=1e-9, err_msg=key)  # fmt: skip


@pytest.mark.usefixtures("x64")
def test_ego_areas_every_step(fixture):
    d, scenes = fixture
    areas = jax.jit(jax.vmap(jax.vmap(ego_areas, in_axes=(None, 0))))(
        scenes, jnp.asarray(d["simulated_states"])
    )
    for i in range(3):  # multiple_lanes, non_drivable, oncoming
        np.testing.assert_array_equal(areas[i], d["ego_areas"][..., i])
    # The polygon and edge culls are exact where they do not overflow, and flag where they do.
    for polygons, edges in ((3, None), (4, 8), (16, 24)):
        culled, overflow = jax.jit(
            jax.vmap(
                jax.vmap(
                    lambda sc, st, m=polygons, e=edges: ego_areas_culled(sc, st, m, 4, e),
                    in_axes=(None, 0),
                )
            )
        )(scenes, jnp.asarray(d["simulated_states"]))
        overflow = np.asarray(overflow)
        assert overflow.any() and not overflow.all(), (polygons, edges)
        for i in range(4):
            np.testing.assert_array_equal(
                np.asarray(culled[i])[~overflow], np.asarray(areas[i])[~overflow]
            )


@pytest.mark.usefixtures("x64")
def test_cull_settings_never_change_the_scores(fixture):
    # Windows over the budget are redone with the second-chance budget, and if that does not
    # do, the whole batch falls back to the next exact test (lax.cond); likewise for agents.
    # The pieces are compared directly (one pdm_score compile per setting would cost ~1 min).
    from cfjax.metrics import pdm as P

    d, scenes = fixture
    states = jnp.asarray(d["simulated_states"])
    everything = PDMConfig(polygons_per_window=None, agents_per_scene=None)
    want_areas = jax.jit(P._ego_areas_batch, static_argnums=2)(scenes, states, everything)
    for settings in (
        # Most windows overflow (the fixture scenes have 15 polygons): with room for all of
        # them, they are redone with the second-chance budget (without / with an edge cull).
        dict(polygons_per_window=4, second_chance_fraction=1.0),
        dict(polygons_per_window=4, edges_per_window=8, second_chance_fraction=1.0),
        dict(polygons_per_window=2, second_chance_fraction=0.0),  # no room: every window
        dict(polygons_per_window=2, second_chance_polygons=3),  # budget too small: every polygon
    ):
        got = jax.jit(P._ego_areas_batch, static_argnums=2)(scenes, states, PDMConfig(**settings))
        for g, w in zip(got, want_areas):
            np.testing.assert_array_equal(g, w, err_msg=str(settings))
    want = jax.jit(P._collisions_batch, static_argnums=3)(scenes, states, want_areas, everything)
    for k in (2, 4):  # 2: more near agents than that in some scene, so every agent is tested
        config = PDMConfig(agents_per_scene=k)
        got = jax.jit(P._collisions_batch, static_argnums=3)(scenes, states, want_areas, config)
        for key in want:
            np.testing.assert_array_equal(got[key], want[key], err_msg=f"{key} k={k}")


def test_first_contact_rule_equals_the_sticky_ignore_list():
    # NAVSIM walks the contacts in order and ignores an agent after its first contact that
    # does not count; `_first_hits` replaces that loop by "the first contact decides".
    rng = np.random.default_rng(0)
    for _ in range(50):
        hits = rng.random((30, 5)) < 0.15
        counts = rng.random((30, 5)) < 0.5
        ignored, score, first = np.zeros(5, bool), 1.0, np.inf
        for t in range(30):
            active = hits[t] & ~ignored
            if np.any(active & counts[t]):
                score, first = 0.0, min(first, t)
            ignored |= active & ~counts[t]
        hit, t_hit = _first_hits(jnp.asarray(hits))
        counted = np.asarray(hit) & counts[np.asarray(t_hit), np.arange(5)]
        assert (0.0 if counted.any() else 1.0) == score
        assert np.min(np.where(counted, np.asarray(t_hit), np.inf)) == first


@pytest.mark.usefixtures("x64")
def test_all_sub_scores_from_relative_poses(fixture):
    d, scenes = fixture
    knots, queries = navsim_times_us(d["t0_us"])
    candidates = jnp.asarray(d["relative_poses"][:, 1:])
    exact = _score(scenes, candidates, jnp.asarray(knots), jnp.asarray(queries))
    _assert_matches(exact, d, float_atol=1e-8)
    # Ideal 0.1 s grid: the sub-scores still match; progress moves by up to the 1.6e-4 m
    # change of the simulated poses with ideal times, and one first-collision step moves by one
    # (scene agent_appears_late: the ego and a late agent touch by less than that).
    k0 = jnp.broadcast_to(jnp.arange(9) * 500_000, knots.shape)
    q0 = jnp.broadcast_to(jnp.arange(41) * 100_000, queries.shape)
    ideal = _score(scenes, candidates, k0, q0)
    _assert_matches(ideal, d, float_atol=1e-3, times=False)
    for key in ("collision_time", "ttc_time"):
        got, want = np.asarray(getattr(ideal, key))[:, 0], d[_FIXTURE_NAME[key]][:, 1]
        np.testing.assert_array_equal(np.isinf(got), np.isinf(want))
        finite = np.isfinite(want)
        assert np.abs(got[finite] - want[finite]).max() <= 1


@pytest.mark.usefixtures("x64")
def test_recentred_scene_scores_the_same(fixture):
    d, scenes = fixture
    states = jnp.asarray(d["simulated_states"])
    local, origin = recentre(scenes)
    np.testing.assert_allclose(origin, d["initial_state"][:, :3])
    assert np.abs(np.asarray(local.initial_state[:, :3])).max() == 0.0
    candidates = jnp.asarray(d["relative_poses"][:, 1:])
    k0 = jnp.broadcast_to(jnp.arange(9) * 500_000, (len(d["t0_us"]), 9))
    q0 = jnp.broadcast_to(jnp.arange(41) * 100_000, (len(d["t0_us"]), 41))
    a = _score(scenes, candidates, k0, q0)  # shares the compile of the test above
    b = _score(local, candidates, k0, q0)
    for key in SUB_SCORES:
        np.testing.assert_allclose(getattr(a, key), getattr(b, key), atol=1e-8, err_msg=key)
    del states


# ----------------------------------------------------------------------- properties
W = 3.5


def _road_scene(agents=(), v0=10.0, reference=None):
    """Straight road along +x: ego lane and right lane on route, an oncoming lane on the left.

    agents: (type, x, y, heading, vx, length, width) moving at constant velocity.
    """
    strips = [
        (_strip(0.0, -60, 160, -1.5 * W, 0.5 * W, 2), 17, False),
        (_strip(0.0, -60, 160, 0.5 * W, 1.5 * W, 2), 17, False),
        (_strip(0.0, -60, 160, -0.5 * W, 0.5 * W, 2), 0, True),
        (_strip(0.0, -60, 160, -1.5 * W, -0.5 * W, 2), 0, True),
        (_strip(0.0, -60, 160, 0.5 * W, 1.5 * W, 2), 0, False),
    ]
    n_a = max(len(agents), 1)
    t = 0.1 * np.arange(51)
    box = np.zeros((n_a, 51, 5))
    vel = np.zeros((n_a, 51, 2))
    types = -np.ones(n_a, np.int32)
    for i, (kind, x, y, h, vx, length, width) in enumerate(agents):
        box[i, :, 0], box[i, :, 1], box[i, :, 2] = x + vx * t, y, h
        box[i, :, 3], box[i, :, 4] = length, width
        vel[i, :, 0], types[i] = vx, kind
    init = np.zeros(11)
    init[3] = v0
    tt = 0.5 * np.arange(1, 9)
    if reference is None:
        reference = np.stack([v0 * tt, np.zeros(8), np.zeros(8)], -1)
    return PDMScene(
        initial_state=jnp.asarray(init)[None],
        polygon_vertices=jnp.asarray(np.stack([s[0] for s in strips]))[None],
        polygon_vertex_mask=jnp.ones((1, 5, 4), bool),
        polygon_layer=jnp.asarray([[s[1] for s in strips]], jnp.int32),
        polygon_on_route=jnp.asarray([[s[2] for s in strips]]),
        centerline=jnp.asarray(np.stack([np.linspace(-60, 160, 221)] + [np.zeros(221)] * 2, -1))[
            None
        ],
        centerline_mask=jnp.ones((1, 221), bool),
        agent_box=jnp.asarray(box)[None],
        agent_velocity=jnp.asarray(vel)[None],
        agent_present=jnp.asarray(types >= 0)[None, :, None] & jnp.ones((1, n_a, 51), bool),
        agent_type=jnp.asarray(types)[None],
        agent_is_dynamic=jnp.asarray((types >= 0) & (types <= 2))[None],
        reference_poses=jnp.asarray(reference)[None],
    ).validate()


def _straight(v, lateral=None):
    t = 0.5 * np.arange(1, 9)
    y = np.zeros(8) if lateral is None else lateral(t)
    return np.stack([v * t, y, np.zeros(8)], -1)


def _run(scene, *candidates):
    """Score up to 3 candidates in float32, padded to 3 so that every test shares one compile."""
    k = len(candidates)
    padded = list(candidates) + [candidates[-1]] * (3 - k)
    result = _score(scene, jnp.asarray(np.stack(padded), jnp.float32)[None])
    return jax.tree.map(lambda x: x[:, :k], result)


def test_straight_into_a_stopped_vehicle_is_nc_zero():
    scene = _road_scene([(0, 25.0, 0.0, 0.0, 0.0, 4.6, 1.9)])
    result = _run(scene, _straight(10.0))
    assert float(result.nc[0, 0]) == 0.0 and float(result.pdms[0, 0]) == 0.0
    assert float(result.ttc[0, 0]) == 0.0 and np.isfinite(float(result.collision_time[0, 0]))


@pytest.mark.parametrize("kind", [3, 4, 5, 6])
def test_static_object_collision_is_half(kind):
    scene = _road_scene([(kind, 25.0, 0.0, 0.0, 0.0, 1.0, 1.0)])
    result = _run(scene, _straight(10.0))
    assert float(result.nc[0, 0]) == 0.5
    # EP multiplies by NC: the reference hits the barrier too, so both progress ~40 m * 0.5.
    assert 0.0 < float(result.pdms[0, 0]) < 0.5


def test_rear_end_by_a_faster_follower_is_not_at_fault():
    follower = (0, -14.0, 0.0, 0.0, 14.0, 4.6, 1.9)
    scene = _road_scene([follower], v0=5.0)
    result = _run(scene, _straight(5.0))
    assert float(result.nc[0, 0]) == 1.0
    # Control: the same vehicle as a StaticObject (always "stopped") is an at-fault 0, so the
    # follower really reaches the ego.
    static = scene.replace(agent_is_dynamic=jnp.zeros_like(scene.agent_is_dynamic))
    assert float(_run(static, _straight(5.0)).nc[0, 0]) == 0.0


def test_a_corner_over_the_edge_gives_dac_zero():
    scene = _road_scene()
    edge = 1.5 * W  # right road edge at y = -5.25
    # Centre line of the box drifts to y = -(edge - 1.1485 + 0.3): only the right side is over.
    drift = _straight(10.0, lambda t: -(edge - 1.1485 + 0.3) * np.clip(t / 3.0, 0, 1))
    in_lane = _straight(10.0, lambda t: -W * np.clip(t / 3.0, 0, 1))  # into the right lane
    result = _run(scene, drift, in_lane)
    np.testing.assert_array_equal(result.dac[0], [0.0, 1.0])
    assert float(result.pdms[0, 0]) == 0.0


def test_standing_still_gets_ep_one_only_when_no_one_progresses():
    still = np.zeros((8, 3))
    nobody = _road_scene(v0=0.0, reference=still)
    moving_ref = _road_scene(v0=0.0, reference=_straight(8.0))
    a = _run(nobody, still)
    b = _run(moving_ref, still)
    assert float(a.ep[0, 0]) == 1.0 and float(a.progress_raw[0, 0]) < 5.0
    assert float(b.ep[0, 0]) == 0.0


def test_invalid_candidates_score_zero_and_do_not_touch_the_others():
    scene = _road_scene([(0, 60.0, -W, 0.0, 8.0, 4.6, 1.9)])
    good = _straight(10.0)
    bad_nan = good.copy()
    bad_nan[3, 1] = np.nan
    bad_inf = good.copy()
    bad_inf[7, 2] = np.inf
    result = _run(scene, good, bad_nan, bad_inf)
    alone = _run(scene, good)
    np.testing.assert_array_equal(result.valid[0], [True, False, False])
    for key in SUB_SCORES:
        values = np.asarray(getattr(result, key))[0]
        assert np.all(np.isfinite(values)), key
        np.testing.assert_array_equal(values[1:], 0.0, err_msg=key)
        np.testing.assert_allclose(values[0], np.asarray(getattr(alone, key))[0, 0], atol=1e-12)
    assert float(result.pdms[0, 0]) > 0.9


def test_pdm_score_rejects_bad_candidate_shapes():
    scene = _road_scene()
    with pytest.raises(ValueError, match="candidates must be"):
        pdm_score(scene, jnp.zeros((1, 8, 3)))


def test_culls_on_world_scenes_equal_testing_everything():
    # The in-training path (world scenes, loader padding: 96 polygons, 16 agents, float32):
    # the default culls give the scores of testing every polygon and every agent, and they
    # are really taken (agent cull without fallback, some windows redone).
    from cfjax.data import PadConfig, pad_scene, to_pdm_scene
    from cfjax.metrics import pdm as P
    from cfjax.world import WorldConfig, generate_scenes

    cfg = WorldConfig()
    padded = [
        pad_scene(r, PadConfig(), cfg.bev.size) for r in generate_scenes(5, "test", range(8), cfg)
    ]
    batch = {k: np.stack([p[k] for p in padded]) for k in padded[0]}
    scene = to_pdm_scene({k: jnp.asarray(v) for k, v in batch.items()})
    rng = np.random.default_rng(0)
    cands = np.repeat(batch["expert"][:, None].astype(np.float32), 24, axis=1)
    cands[..., 0] *= rng.uniform(0.5, 1.3, cands.shape[:2] + (1,))
    cands[..., 1] += rng.normal(0.0, 1.5, cands.shape[:2] + (1,)) * np.linspace(0, 1, 8)
    everything = PDMConfig(polygons_per_window=None, agents_per_scene=None)
    score = jax.jit(pdm_score, static_argnames="config")
    want = score(scene, jnp.asarray(cands), config=everything)
    got = score(scene, jnp.asarray(cands))
    for key in SUB_SCORES + ("collision_time", "ttc_time"):
        np.testing.assert_array_equal(getattr(got, key), getattr(want, key), err_msg=key)
    assert np.asarray(want.nc).min() < 1 and np.asarray(want.dac).min() < 1

    default = PDMConfig()
    states = jax.jit(P.simulate_trajectory)(scene.initial_state[:, None], jnp.asarray(cands))
    extent = P._agent_extent(scene, P._agent_corners(scene))
    near = jax.vmap(jax.vmap(P._near_agents, in_axes=(None, None, 0, None)), (0, 0, 0, None))(
        extent, scene.agent_valid, states, default
    )
    per_scene = np.asarray(near.any(axis=1).sum(-1))
    assert per_scene.max() <= default.agents_per_scene < scene.agent_type.shape[-1]
    assert np.asarray(scene.agent_valid).sum(-1).max() > per_scene.min()  # some agents culled
    _, lo, hi = P._window_boxes(states, default.cull_windows)
    n_near = np.asarray(P._near_polygons(scene, lo.reshape(8, -1, 2), hi.reshape(8, -1, 2)).sum(-1))
    over = np.mean(n_near > default.polygons_per_window)
    assert 0 < over <= default.second_chance_fraction, over


def test_score_trajectories_compiles_once_for_planner_and_baseline_outputs():
    # A planner's trajectories carry the mesh's sharding, the constant-velocity baseline's
    # none; the evaluation must not compile the PDM score once for each.
    from jax.sharding import NamedSharding, PartitionSpec

    from cfjax.training import evaluate as ev
    from cfjax.training.sharding import make_mesh

    scene = _road_scene([(0, 25.0, 0.0, 0.0, 0.0, 4.6, 1.9)])
    plain = jnp.asarray(_straight(10.0)[None], jnp.float32)
    sharded = jax.device_put(plain, NamedSharding(make_mesh(), PartitionSpec()))
    before = ev._score_one._cache_size()
    a = ev.score_trajectories(scene, sharded)
    b = ev.score_trajectories(scene, plain)
    assert ev._score_one._cache_size() - before <= 1
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    assert float(a["nc"][0]) == 0.0
