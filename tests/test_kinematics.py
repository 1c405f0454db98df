"""Kinematics: invariants, equivalences, gradients, and parity with the official code."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import load_fixture
from fixture_config import meta_config

from cfjax import kinematics as K


def _random_controls(key, shape, accel=2.0, yaw=0.3):
    ka, kw = jax.random.split(key)
    return jnp.stack([accel * jax.random.normal(ka, shape), yaw * jax.random.normal(kw, shape)], -1)


def test_zero_controls_straight_line_constant_speed():
    speed0 = jnp.array([0.0, 3.0, 12.5])
    poses, speeds = K.rollout_unicycle(speed0, jnp.zeros((3, 8, 2)), dt=0.5)
    v = jnp.maximum(speed0, K.MIN_SPEED0)
    t = 0.5 * jnp.arange(1, 9)
    np.testing.assert_allclose(poses[..., 0], v[:, None] * t[None, :], rtol=1e-6)
    np.testing.assert_allclose(poses[..., 1:], 0.0, atol=1e-7)
    np.testing.assert_allclose(speeds, jnp.broadcast_to(v[:, None], (3, 8)), rtol=1e-7)


@pytest.mark.usefixtures("x64")
@pytest.mark.parametrize("v,w", [(5.0, 0.2), (10.0, -0.5), (2.0, 1.0)])
def test_constant_yaw_rate_is_a_circle(v, w):
    # 8 steps at fine dt: the trapezoid's chord error shrinks as dt^2.
    dt = 0.005
    n = 800
    controls = jnp.tile(jnp.array([0.0, w]), (n, 1))
    poses, _ = K.rollout_unicycle(jnp.float64(v), controls, dt=dt)
    r = v / w
    center = jnp.array([[0.0, r]])
    dist = jnp.linalg.norm(poses[:, :2] - center, axis=-1)
    np.testing.assert_allclose(dist, abs(r), atol=1e-3)
    # Heading after t seconds is w t, wrapped.
    t = dt * jnp.arange(1, n + 1)
    np.testing.assert_allclose(jnp.cos(poses[:, 2]), jnp.cos(w * t), atol=1e-9)


def test_speed_never_negative_and_heading_wrapped():
    controls = _random_controls(jax.random.key(0), (256, 8), accel=6.0, yaw=3.0)
    speed0 = jax.random.uniform(jax.random.key(1), (256,), maxval=4.0)
    poses, speeds = K.rollout_unicycle(speed0, controls)
    assert jnp.all(speeds >= 0.0)
    assert jnp.any(speeds == 0.0), "test should exercise the clamp"
    assert jnp.all(poses[..., 2] <= jnp.pi) and jnp.all(poses[..., 2] > -jnp.pi)
    assert jnp.any(jnp.abs(controls[..., 1]).sum(-1) * 0.5 > jnp.pi), "should wrap"


@pytest.mark.usefixtures("x64")
def test_inverse_then_forward_reproduces_poses():
    key = jax.random.key(2)
    controls = _random_controls(key, (64, 8), accel=1.0, yaw=0.2).astype(jnp.float64)
    speed0 = jnp.linspace(2.0, 15.0, 64)
    poses, speeds = K.rollout_unicycle(speed0, controls)
    feasible = jnp.all(speeds > 0, axis=-1)  # no clamp engaged
    recovered = K.inverse_unicycle(poses, speed0)
    np.testing.assert_allclose(recovered[feasible], controls[feasible], atol=1e-8)
    # Forward of the inverse reproduces the poses for every sequence, clamped ones included.
    poses2, _ = K.rollout_unicycle(speed0, recovered)
    np.testing.assert_allclose(poses2, poses, atol=1e-8)
    need, across = K.unicycle_residual(poses, speed0)
    np.testing.assert_allclose(across, 0.0, atol=1e-9)
    assert jnp.all(need >= -1e-9)


@pytest.mark.usefixtures("x64")
def test_residual_flags_unreachable_sideways_step():
    # A pure sideways hop cannot be produced with heading kept at 0.
    poses = jnp.zeros((8, 3)).at[:, 1].set(jnp.arange(1, 9) * 1.0)
    _, across = K.unicycle_residual(poses, 5.0)
    assert jnp.all(jnp.abs(across) > 0.5)


def test_jit_and_vmap_equal_plain_call():
    controls = _random_controls(jax.random.key(3), (4, 6, 8))
    speed0 = jax.random.uniform(jax.random.key(4), (4, 6), maxval=10.0)
    plain = K.rollout_unicycle(speed0, controls)
    jitted = jax.jit(K.rollout_unicycle)(speed0, controls)
    vmapped = jax.vmap(jax.vmap(K.rollout_unicycle))(speed0, controls)
    for a, b, c in zip(plain, jitted, vmapped):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(a, c, rtol=1e-6, atol=1e-6)
    state0 = jnp.zeros((5, 11)).at[:, 3].set(jnp.arange(5.0))
    cmds = _random_controls(jax.random.key(5), (5, 40), accel=1.0, yaw=0.1)
    np.testing.assert_allclose(
        jax.jit(K.rollout_bicycle)(state0, cmds),
        jax.vmap(K.rollout_bicycle)(state0, cmds),
        rtol=1e-6,
        atol=1e-6,
    )


def _central_fd(f, x, eps=1e-6):
    flat = np.asarray(x, np.float64).ravel()
    grad = np.zeros_like(flat)
    for i in range(flat.size):
        d = np.zeros_like(flat)
        d[i] = eps
        grad[i] = (f((flat + d).reshape(x.shape)) - f((flat - d).reshape(x.shape))) / (2 * eps)
    return grad.reshape(x.shape)


@pytest.mark.usefixtures("x64")
def test_gradients_match_finite_differences():
    controls = _random_controls(jax.random.key(6), (8,), accel=0.5, yaw=0.1).astype(jnp.float64)

    def final_pose_loss(u):
        poses, speeds = K.rollout_unicycle(jnp.float64(6.0), u)
        return jnp.sum(poses[-1] * jnp.array([1.0, 2.0, 3.0])) + speeds[-1]

    np.testing.assert_allclose(
        jax.grad(final_pose_loss)(controls), _central_fd(final_pose_loss, controls), rtol=1e-6
    )

    state0 = jnp.array([1.0, 2.0, 0.3, 7.0, 0.0, 0.2, 0.0, 0.01, 0.0, 0.0, 0.0])
    cmds = _random_controls(jax.random.key(7), (10,), accel=0.5, yaw=0.05).astype(jnp.float64)

    def bicycle_loss(c):
        return jnp.sum(K.rollout_bicycle(state0, c)[-1, :3])

    np.testing.assert_allclose(
        jax.grad(bicycle_loss)(cmds), _central_fd(bicycle_loss, cmds), rtol=1e-5, atol=1e-9
    )


def test_bicycle_chain_variant_matches_unicycle_for_small_steer():
    accel = jnp.zeros((8,))
    steer = jnp.full((8,), 0.05)
    poses_b, speeds_b = K.rollout_bicycle_chain(8.0, jnp.stack([accel, steer], -1))
    yaw_rate = 8.0 * jnp.tan(0.05) / K.EGO_WHEELBASE
    poses_u, _ = K.rollout_unicycle(8.0, jnp.stack([accel, jnp.full((8,), yaw_rate)], -1))
    np.testing.assert_allclose(poses_b, poses_u, atol=1e-5)
    # The steering limit is honoured.
    poses_clip, _ = K.rollout_bicycle_chain(8.0, jnp.stack([accel, jnp.full((8,), 5.0)], -1))
    poses_lim, _ = K.rollout_bicycle_chain(8.0, jnp.stack([accel, jnp.full((8,), jnp.pi / 3)], -1))
    np.testing.assert_allclose(poses_clip, poses_lim, atol=1e-6)


# --- parity with the official code --------------------------------------------------------


def test_parity_official_chain_integrator():
    z = load_fixture("chainflow_official/ar_decoder.npz")
    dt = float(meta_config(z)["ar_bicycle_dt"])
    speed0 = np.linalg.norm(z["input/ego_status_last"][:, 3:5], axis=-1)
    poses, speeds = K.rollout_unicycle(speed0[:, None], z["output/controls"], dt)
    np.testing.assert_allclose(poses, z["output/poses"], atol=1e-5)
    np.testing.assert_allclose(speeds, z["inter/speed_after_step"], atol=1e-5)
    # v0 = 1e-4 without ego status.
    poses0, _ = K.rollout_unicycle(0.0, z["output/controls"], dt)
    assert poses0.shape == z["output/poses_no_ego_status"].shape
    # Standalone one-step check (rows 0-7 hit the v >= 0 clamp, rows 8-11 wrap).
    controls = np.stack([z["kin/input_a"], z["kin/input_yaw_rate"]], -1)
    pose, v = K.unicycle_step(z["kin/input_xyh"], z["kin/input_v"], controls, float(z["kin/dt"]))
    np.testing.assert_allclose(pose, z["kin/output_xyh"], atol=1e-5)
    np.testing.assert_allclose(v, z["kin/output_v"], atol=1e-5)


@pytest.mark.usefixtures("x64")
def test_parity_navsim_tracker_plant():
    z = load_fixture("navsim_pdm/tracker_cases.npz")
    states, commands = z["simulated_states"], z["commands"]
    one_step = K.bicycle_step(states[:, :-1], commands)
    np.testing.assert_allclose(one_step, states[:, 1:], atol=1e-9)
    rollout = K.rollout_bicycle(z["initial_state"], commands)
    np.testing.assert_allclose(rollout, states, atol=1e-9)


# --- geometry -----------------------------------------------------------------------------


def test_wrap_conventions():
    a = jnp.array([jnp.pi, -jnp.pi, 3 * jnp.pi, 0.5, -7.0])
    w = K.wrap_angle(a)
    assert jnp.all((w > -jnp.pi - 1e-6) & (w <= jnp.pi + 1e-6))
    np.testing.assert_allclose(jnp.cos(w), jnp.cos(a), atol=1e-6)
    p = K.principal_value(a)
    assert jnp.all((p >= -jnp.pi) & (p < jnp.pi))
    np.testing.assert_allclose(jnp.cos(p), jnp.cos(a), atol=1e-6)


@pytest.mark.usefixtures("x64")
def test_se2_round_trip_and_composition():
    key = jax.random.key(8)
    poses = jax.random.normal(key, (10, 8, 3)) * jnp.array([[[20.0, 20.0, 2.0]]])
    origin = jax.random.normal(jax.random.key(9), (10, 1, 3)) * jnp.array([[[1e5, 1e5, 3.0]]])
    back = K.global_to_local(K.local_to_global(poses, origin), origin)
    np.testing.assert_allclose(back[..., :2], poses[..., :2], atol=1e-8)
    np.testing.assert_allclose(back[..., 2], K.wrap_angle(poses[..., 2]), atol=1e-10)


def test_ego_box_corners():
    corners = K.ego_box_corners(jnp.array([0.0, 0.0, 0.0]))
    fl, rl, rr, fr = corners
    np.testing.assert_allclose(fl, [1.461 + 2.588, 1.1485], atol=1e-5)
    np.testing.assert_allclose(rl, [1.461 - 2.588, 1.1485], atol=1e-5)
    np.testing.assert_allclose(rr, [1.461 - 2.588, -1.1485], atol=1e-5)
    np.testing.assert_allclose(fr, [1.461 + 2.588, -1.1485], atol=1e-5)
    # Rotating the pose rotates the corners about the rear axle.
    rot = K.ego_box_corners(jnp.array([1.0, 2.0, jnp.pi / 2]))
    np.testing.assert_allclose(rot[0], [1.0 - 1.1485, 2.0 + 4.049], atol=1e-5)


@pytest.mark.usefixtures("x64")
def test_resample_matches_navsim_interpolation():
    z = load_fixture("navsim_pdm/tracker_cases.npz")
    init = z["initial_state"]
    absolute = K.local_to_global(z["relative_poses"], init[:, None, :3])
    out = K.resample_trajectory(absolute, init[:, :3])
    ref = z["proposal_states"][..., :3]
    # Ideal 0.1 s times differ from the official microsecond arithmetic by <= ~3e-5 m.
    np.testing.assert_allclose(out[..., :2], ref[..., :2], atol=1e-3)
    np.testing.assert_allclose(K.wrap_angle(out[..., 2] - ref[..., 2]), 0.0, atol=1e-4)
    assert out.shape == (len(init), 41, 3)


def test_resample_shortest_angle_through_pi():
    poses = jnp.zeros((8, 3)).at[:, 2].set(jnp.where(jnp.arange(8) % 2 == 0, 3.1, -3.1))
    out = K.resample_trajectory(poses, jnp.array([0.0, 0.0, 3.1]))
    # Between 3.1 and -3.1 the short way crosses +-pi, never passing through 0.
    assert jnp.all(jnp.abs(out[:, 2]) > 3.0)


# --- datatypes ----------------------------------------------------------------------------


def test_trajectory_validate_names_field_and_shapes():
    K.Trajectory(poses=np.zeros((2, 8, 3))).validate()
    with pytest.raises(ValueError, match=r"Trajectory.poses.*\(2, 8, 2\).*\.\.\. T 3"):
        K.Trajectory(poses=np.zeros((2, 8, 2))).validate()
    with pytest.raises(ValueError, match=r"Trajectory.poses.*\(6, 3\).*8 poses"):
        K.Trajectory(poses=np.zeros((6, 3))).validate()
    bad = np.zeros((8, 3))
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match=r"Trajectory.poses: 1 non-finite.*\(3, 1\)"):
        K.Trajectory(poses=bad).validate()


def test_ego_status_round_trip_and_validate():
    vec = np.arange(22.0).reshape(2, 11)
    ego = K.EgoStatus.from_vector(jnp.asarray(vec)).validate()
    np.testing.assert_array_equal(ego.to_vector(), vec)
    np.testing.assert_allclose(ego.speed, np.linalg.norm(vec[:, 3:5], axis=-1), rtol=1e-6)
    with pytest.raises(ValueError, match=r"EgoStatus.command.*\(2, 3\)"):
        K.EgoStatus(
            pose=np.zeros((2, 3)),
            velocity=np.zeros((2, 2)),
            acceleration=np.zeros((2, 2)),
            command=np.zeros((2, 3)),
        ).validate()
    with pytest.raises(
        ValueError, match=r"EgoStatus.velocity: got float64 shape \(3, 2\).*batch=\(2,\)"
    ):
        K.EgoStatus(
            pose=np.zeros((2, 3)),
            velocity=np.zeros((3, 2)),
            acceleration=np.zeros((2, 2)),
            command=np.zeros((2, 4)),
        ).validate()
    # Pytree: jit passes it through.
    out = jax.jit(lambda e: e.speed)(ego)
    assert out.shape == (2,)
