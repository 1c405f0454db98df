"""Synthetic world: determinism, expert feasibility and semantics, BEV, text encoder."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from matplotlib.path import Path as MplPath
from shapely.geometry import Polygon

from cfjax.data import PadConfig, pad_scene, to_pdm_scene, validate_record
from cfjax.kinematics import inverse_unicycle, resample_trajectory, unicycle_residual
from cfjax.metrics.scene import MapLayer
from cfjax.world import SCENE_TYPES, FrozenTextEncoder, WorldConfig, generate_scenes, planner
from cfjax.world.bev import BevConfig
from cfjax.world.generator import generate_scene
from cfjax.world.scenes import LIGHT_RED

N_SCENES = 40


@pytest.fixture(scope="module")
def cfg():
    return WorldConfig()


@pytest.fixture(scope="module")
def scenes(cfg):
    return generate_scenes(0, "train", range(N_SCENES), cfg)


def _rings(rec):
    ends = np.cumsum(rec["polygon_num_vertices"])
    return np.split(rec["polygon_vertices"].astype(np.float64), ends[:-1])


def test_same_seed_same_data(cfg, scenes):
    again = generate_scenes(0, "train", range(5), cfg)
    for a, b in zip(scenes[:5], again):
        assert a.keys() == b.keys()
        for k in a:
            assert a[k].dtype == b[k].dtype and np.array_equal(
                np.atleast_1d(a[k]).view(np.uint8), np.atleast_1d(b[k]).view(np.uint8)
            ), k
    other = generate_scene(1, "train", 0, cfg)
    assert not np.array_equal(other["expert"], scenes[0]["expert"])
    # A scene depends on its own index only, not on what was generated before it.
    alone = generate_scene(0, "train", 7, cfg)
    assert np.array_equal(alone["agent_box"], scenes[7]["agent_box"])


def test_records_match_schema_and_cover_scene_types(scenes):
    for r in scenes:
        validate_record(r)
    kinds = {SCENE_TYPES[int(r["scene_type"])] for r in scenes}
    assert kinds == set(SCENE_TYPES)


def test_expert_is_feasible_for_the_chain_integrator(scenes):
    poses = jnp.asarray(np.stack([r["expert"] for r in scenes]))
    v0 = jnp.asarray(np.stack([r["ego_status"][3] for r in scenes]))
    controls = np.asarray(inverse_unicycle(poses, v0))
    speeds, lateral = (np.asarray(x) for x in unicycle_residual(poses, v0))
    lo, hi = planner.ACCEL_LIMITS
    assert controls[..., 0].min() >= lo - 1e-3 and controls[..., 0].max() <= hi + 1e-3
    assert np.abs(controls[..., 1]).max() <= planner.YAW_RATE_LIMIT + 1e-3
    assert speeds.min() >= -1e-3
    assert np.abs(lateral).max() < 5e-3  # float32 storage of the poses


def test_expert_collision_free_and_on_road(scenes):
    for r in scenes:
        drivable = [
            ring
            for ring, layer in zip(_rings(r), r["polygon_layer"])
            if layer in (MapLayer.ROADBLOCK, MapLayer.INTERSECTION)
        ]
        fine = planner.resample_poses(r["expert"][None].astype(np.float64), 41)
        speed = np.linalg.norm(np.diff(fine[..., :2], axis=-2), axis=-1) / 0.1
        speed = np.concatenate([speed[..., :1], speed], -1)
        box = r["agent_box"][:, :41].astype(np.float64)
        hit = planner.at_fault_collisions(fine, speed, box, r["agent_present"][:, :41])
        assert not hit[0], int(r["scene_id"])
        assert not planner.off_drivable(fine, drivable)[0], int(r["scene_id"])


def test_expert_obeys_red_light_and_closed_exit(cfg):
    red = closed = 0
    for i in range(200):
        r = generate_scene(3, "train", i, cfg)
        if SCENE_TYPES[int(r["scene_type"])] != "junction":
            continue
        if r["traffic_light"] == LIGHT_RED:
            red += 1
            boxes = [
                ring
                for ring, layer in zip(_rings(r), r["polygon_layer"])
                if layer == MapLayer.INTERSECTION
            ]
            front = r["expert"][:, :2] + 4.049 * np.stack(
                [np.cos(r["expert"][:, 2]), np.sin(r["expert"][:, 2])], -1
            )
            assert not MplPath(boxes[0]).contains_points(front).any(), int(r["scene_id"])
        if r["closed_exit"] >= 0:
            closed += 1
            h = float(r["centerline"][-1, 2])
            exit_dir = 0 if h > np.pi / 4 else (2 if h < -np.pi / 4 else 1)
            assert exit_dir != int(r["closed_exit"])
            assert exit_dir != int(r["command"])  # the detour differs from the command
            caption = r["caption"].tobytes().decode()
            assert "closed" in caption
        if red >= 3 and closed >= 2:
            break
    assert red >= 3 and closed >= 2


def test_long_target_and_resampling_match_definitions():
    # The release's long target: a cubic spline through the 10 poses, exact on a cubic in
    # time, sampled at t = 0.528, 1.083, 1.667, 2.278, 2.917, 3.583, 4.278, 5.000 s (not at
    # 0.625 s steps, and not linear).
    t = 0.5 * np.arange(1, 11)

    def f(t):
        return np.stack([8.0 * t + 0.3 * t**2, 0.1 * t**3, 0.02 * t**2], -1)

    long = planner.long_target(f(t))
    t8 = np.array([0.52778, 1.08333, 1.66667, 2.27778, 2.91667, 3.58333, 4.27778, 5.0])
    np.testing.assert_allclose(long, f(t8), atol=2e-4)
    k = np.arange(8)
    np.testing.assert_allclose(long, f(0.5 * (k + (k + 1) * (k + 2) / 36 + 1)), atol=1e-9)
    rng = np.random.default_rng(0)
    poses = np.cumsum(rng.uniform(-1, 3, (3, 8, 3)), axis=1)
    ours = planner.resample_poses(poses, 41)
    ref = np.asarray(resample_trajectory(jnp.asarray(poses, jnp.float32)))
    np.testing.assert_allclose(ours[..., :2], ref[..., :2], atol=1e-4)
    dh = np.angle(np.exp(1j * (ours[..., 2] - ref[..., 2])))
    assert np.abs(dh).max() < 1e-4


def test_boxes_overlap_matches_shapely():
    rng = np.random.default_rng(1)
    a = np.concatenate([rng.uniform(-4, 4, (300, 2)), rng.uniform(-3, 3, (300, 1)),
                        rng.uniform(0.5, 5, (300, 2))], -1)  # fmt: skip
    b = np.concatenate([rng.uniform(-4, 4, (300, 2)), rng.uniform(-3, 3, (300, 1)),
                        rng.uniform(0.5, 5, (300, 2))], -1)  # fmt: skip
    ca, cb = planner.box_corners(a), planner.box_corners(b)
    ours = planner.boxes_overlap(ca, cb)
    ref = np.array([Polygon(p).intersects(Polygon(q)) for p, q in zip(ca, cb)])
    assert np.array_equal(ours, ref)
    assert 20 < ours.sum() < 280  # both outcomes exercised


def test_bev_channels(scenes, cfg):
    size = cfg.bev.size
    for r in scenes[:10]:
        bev = np.unpackbits(r["bev"], axis=-1, count=size * size).reshape(-1, size, size)
        # The ego's rear axle sits on the drivable area and on the route.
        i = int(size - cfg.bev.behind / cfg.bev.resolution) - 1
        j = size // 2
        assert bev[0, i, j] and bev[2, i, j]
        assert bev[1].sum() > 0
        x0, x1, y0, y1 = cfg.bev.extent
        now = r["agent_history_box"][:, 3]
        seen = ((now[:, 0] > x0 + 1) & (now[:, 0] < x1 - 1) & (np.abs(now[:, 1]) < y1 - 1)) & r[
            "agent_history_present"
        ][:, 3]
        if seen.any():
            assert bev[3].sum() + bev[7].sum() > 0
    assert BevConfig(32, 2.0).pixel_centres().shape == (32, 32, 2)


def test_text_encoder_is_frozen_and_variable_length():
    enc = FrozenTextEncoder(dim=32, layers=1, heads=4, seed=5)
    a, b = enc.encode(["Red light ahead.", "The road left is closed; detour right."])
    assert a.shape == (4, 32) and b.shape == (8, 32)
    again = FrozenTextEncoder(dim=32, layers=1, heads=4, seed=5).encode(["Red light ahead."])[0]
    np.testing.assert_array_equal(a, again)
    green = enc.encode(["Green light ahead."])[0]
    assert not np.allclose(a, green)
    # A caption's states never depend on its batch-mates, to the bit.
    alone = enc.encode(["The road left is closed; detour right."])[0]
    np.testing.assert_array_equal(alone, b)
    wide = FrozenTextEncoder(dim=1536, layers=1, heads=8).encode(["Red light."])[0]
    assert wide.shape == (3, 1536) and np.isfinite(wide).all()


def test_pdm_scene_validates(scenes):
    pad = PadConfig()
    padded = [pad_scene(r, pad, 64) for r in scenes[:8]]
    batch = {k: np.stack([p[k] for p in padded]) for k in padded[0]}
    scene = to_pdm_scene(batch).validate()
    assert scene.agent_box.shape == (8, pad.agents, 51, 5)
    to_pdm_scene(padded[0]).validate()
    n_real = (batch["polygon_layer"] >= 0).sum(-1)
    assert np.array_equal(n_real, [len(r["polygon_layer"]) for r in scenes[:8]])


@pytest.mark.slow
def test_pdm_selector_never_worse_than_simple(scenes):
    """The PDM-Closed-style selector picks the candidate with the best PDM score."""
    from cfjax.world.generator import candidate_offsets
    from cfjax.world.reference import candidate_pdms, select_reference_pdm

    chunk = [dict(r) for r in scenes[:8]]
    simple = np.stack([r["reference"] for r in chunk])
    choice = select_reference_pdm(chunk, candidate_offsets(), 64, batch=8)
    padded = [pad_scene(r, PadConfig(), 64) for r in chunk]
    batch = {k: jnp.asarray(np.stack([p[k] for p in padded])) for k in padded[0]}
    cands = jnp.asarray(np.stack([r["reference_candidates"] for r in chunk]))
    pdms, _ = candidate_pdms(to_pdm_scene(batch), cands, jnp.asarray(candidate_offsets()))
    pdms = np.asarray(pdms)
    rows = np.arange(8)
    simple_idx = np.array(
        [np.argmin(np.abs(c - s).sum((-1, -2))) for c, s in zip(np.asarray(cands), simple)]
    )
    assert np.all(pdms[rows, choice] >= pdms[rows, simple_idx] - 1e-6)
    assert np.all(pdms[rows, choice] >= pdms.max(1) - 1e-5)
    for r, k in zip(chunk, choice):
        np.testing.assert_array_equal(r["reference"], r["reference_candidates"][k])


def test_draw_scene_stored_and_padded(scenes, tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cfjax.viz import bev_image, save_scene_png, scene_polygons

    rec = scenes[0]
    padded = pad_scene(rec, PadConfig(), 64)
    rings_a, layers_a, _ = scene_polygons(rec)
    rings_b, layers_b, _ = scene_polygons(padded)
    assert np.array_equal(layers_a, layers_b)
    assert all(np.array_equal(a.astype(np.float32), b) for a, b in zip(rings_a, rings_b))
    fig, ax = plt.subplots()
    from cfjax.viz import draw_scene

    props = rec["expert"][None] + np.linspace(-1, 1, 4)[:, None, None] * [0, 1, 0]
    draw_scene(ax, padded, proposals=props, candidates=props[:2], chosen=props[0])
    assert len(ax.patches) > len(rings_a)  # polygons, agents and the ego
    plt.close(fig)
    assert bev_image(padded["bev"]).shape == (64, 64, 3)
    path = tmp_path / "scene.png"
    save_scene_png(rec, str(path), bev=padded["bev"])
    assert path.stat().st_size > 1000
