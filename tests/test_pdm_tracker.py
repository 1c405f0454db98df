"""NAVSIM's interpolation + LQR tracker + bicycle: parity with the official code, properties."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import load_fixture
from pdm_oracle import navsim_times_us

from cfjax.metrics import tracker as T


@pytest.fixture(scope="module")
def cases():
    return load_fixture("navsim_pdm/tracker_cases.npz")


def _angle_err(a, b):
    return np.abs(np.angle(np.exp(1j * (np.asarray(a) - np.asarray(b)))))


def test_navsim_times_formula_matches_fixture(cases):
    knots, queries = navsim_times_us(cases["t0_us"])
    np.testing.assert_array_equal(knots, cases["knot_time_us"])
    np.testing.assert_array_equal(queries, cases["query_time_us"])


_interpolate = jax.jit(T.interpolate_proposal)
_track = jax.jit(T.track_proposal)
_simulate = jax.jit(T.simulate_trajectory)


def _ideal_times(n):
    knots, queries = T.ideal_times()
    return jnp.broadcast_to(knots, (n, 9)), jnp.broadcast_to(queries, (n, 41))


@pytest.mark.usefixtures("x64")
def test_interpolation_parity_microsecond_and_ideal_times(cases):
    init, rel = jnp.asarray(cases["initial_state"]), jnp.asarray(cases["relative_poses"])
    prop = _interpolate(
        init, rel, jnp.asarray(cases["knot_time_us"]), jnp.asarray(cases["query_time_us"])
    )
    want = cases["proposal_states"]
    err = np.abs(np.asarray(prop) - want)
    err[..., 2] = _angle_err(prop[..., 2], want[..., 2])
    # 5e-10 m: float64 rounding at UTM-size coordinates.
    assert err[..., :2].max() < 1e-9, err[..., :2].max()
    assert err[..., 2:].max() < 1e-12, err[..., 2:].max()
    ideal = _interpolate(init, rel, *_ideal_times(len(init)))
    err = np.abs(np.asarray(ideal)[..., :2] - want[..., :2]).max()
    assert err < 5e-5, err  # ideal times move poses by up to ~3e-5 m
    # The default (no times) is the ideal grid.
    default = T.interpolate_proposal(init[:2], rel[:2])
    np.testing.assert_allclose(default, ideal[:2], rtol=0, atol=1e-9)


@pytest.mark.usefixtures("x64")
def test_profiles_commands_and_states_parity(cases):
    prop = jnp.asarray(cases["proposal_states"])
    v, k = jax.jit(T.fit_profiles)(prop)
    np.testing.assert_allclose(v, cases["velocity_profile"], rtol=0, atol=1e-10)
    np.testing.assert_allclose(k, cases["curvature_profile"], rtol=0, atol=1e-10)
    states, commands = _track(jnp.asarray(cases["initial_state"]), prop)
    np.testing.assert_allclose(commands, cases["commands"], rtol=0, atol=1e-10)
    err = np.abs(np.asarray(states) - cases["simulated_states"])
    err[..., 2] = _angle_err(states[..., 2], cases["simulated_states"][..., 2])
    assert err.max() < 1e-9, err.max()


@pytest.mark.usefixtures("x64")
def test_full_chain_from_relative_poses(cases):
    init = jnp.asarray(cases["initial_state"])
    rel = jnp.asarray(cases["relative_poses"])
    want = cases["simulated_states"][..., :2]
    exact = _simulate(
        init, rel, jnp.asarray(cases["knot_time_us"]), jnp.asarray(cases["query_time_us"])
    )
    assert np.abs(np.asarray(exact)[..., :2] - want).max() < 1e-8
    ideal = _simulate(init, rel, *_ideal_times(len(init)))
    # Ideal times move simulated poses by up to 1.6e-4 m.
    assert np.abs(np.asarray(ideal)[..., :2] - want).max() < 1e-3


@pytest.mark.usefixtures("x64")
def test_true_jerk_penalty_is_a_different_fit(cases):
    prop = jnp.asarray(cases["proposal_states"])
    fit = jax.jit(T.fit_profiles, static_argnums=1)
    v_jerk, _ = fit(prop, T.TrackerParams(true_jerk_penalty=True))
    diff = np.abs(np.asarray(v_jerk) - cases["velocity_profile"]).max(-1)
    assert diff.max() > 1e-3  # several m/s on extreme cases (NAVSIM's ridge regulariser)


def test_batched_float32_straight_line_and_standstill():
    """(scene, candidate) rows are independent; constant speed is tracked; stopped stays put."""
    v = jnp.array([10.0, 0.0, 5.0])
    init = jnp.zeros((3, 1, 11)).at[..., 3].set(v[:, None])
    t = 0.5 * jnp.arange(1, 9)[None, None, :]
    speed = jnp.stack([v, v, v + 2.0, v - 2.0], -1)[..., None]  # (3, 4, 1)
    rel = jnp.stack([speed * t, 0.02 * speed * t**2, 0.01 * speed * t], -1)
    rel = rel.at[:, 0, :, 1:].set(0.0)  # candidate 0: straight at the current speed
    states = _simulate(init, rel)
    assert states.shape == (3, 4, 41, 11) and states.dtype == jnp.float32
    assert bool(jnp.all(jnp.isfinite(states)))
    np.testing.assert_array_equal(states[:, :, 0], jnp.broadcast_to(init, (3, 4, 11)))
    swapped = _simulate(init, rel[:, ::-1])
    np.testing.assert_array_equal(swapped[:, ::-1], states)
    straight = states[0, 0]
    np.testing.assert_allclose(straight[:, 0], 10.0 * 0.1 * jnp.arange(41), atol=2e-2)
    np.testing.assert_allclose(straight[:, 1:3], 0.0, atol=1e-4)
    np.testing.assert_allclose(straight[:, 3], 10.0, atol=1e-2)
    standstill = states[1, 0]  # v = 0 and all poses at the origin
    np.testing.assert_allclose(standstill[:, :4], 0.0, atol=1e-6)


def _dense_profiles(states, params=T.TrackerParams()):
    """The fit as written in NAVSIM: dense normal equations over [v0, a] and [k0, kdot]."""
    n, dt = 40, T.DT
    integ = T._integrator(n)
    x, y, h = states[:, 0], states[:, 1], states[:, 2]
    psi, dh = h[:-1], np.angle(np.exp(1j * np.diff(h)))
    a_v = np.concatenate([dt * np.cos(psi)[:, None] * integ, dt * np.sin(psi)[:, None] * integ])
    lhs = a_v.T @ a_v + params.jerk_penalty * T._velocity_regulariser(params)
    v = integ @ np.linalg.solve(lhs, a_v.T @ np.concatenate([np.diff(x), np.diff(y)]))
    a_k = (v * dt)[:, None] * integ
    q = np.full(n, params.curvature_rate_penalty)
    q[0] = params.initial_curvature_penalty
    kappa = integ @ np.linalg.solve(a_k.T @ a_k + np.diag(q), a_k.T @ dh)
    return v, kappa


@pytest.mark.usefixtures("x64")
def test_structured_fit_equals_the_dense_normal_equations(cases):
    # fit_profiles uses a constant velocity operator and a tridiagonal + Schur curvature solve;
    # the dense textbook solve must agree, on the fixture proposals and on a standstill.
    props = np.asarray(cases["proposal_states"])[:20]
    still = np.zeros((1, 41, 11))
    props = np.concatenate([props, still])
    v, k = T.fit_profiles(jnp.asarray(props))
    for i in range(len(props)):
        v_ref, k_ref = _dense_profiles(props[i])
        np.testing.assert_allclose(v[i], v_ref, rtol=0, atol=1e-9)
        np.testing.assert_allclose(k[i], k_ref, rtol=0, atol=1e-9)
    # float32 stays finite and close where the profile constant mode is held only by 1e-10.
    v32, k32 = T.fit_profiles(jnp.asarray(props, jnp.float32))
    assert bool(jnp.all(jnp.isfinite(v32)) & jnp.all(jnp.isfinite(k32)))
    np.testing.assert_allclose(k32[-1], 0.0, atol=1e-6)


def _official_knot_headings(initial_state, relative_poses):
    """nuPlan's `relative_to_absolute_poses` in float64 NumPy: the heading of
    M(origin) @ M(relative) as atan2 of its rotation entries."""
    h0 = initial_state[:, 2]
    c0, s0 = np.cos(h0)[:, None], np.sin(h0)[:, None]
    cr, sr = np.cos(relative_poses[..., 2]), np.sin(relative_poses[..., 2])
    rot_10, rot_00 = s0 * cr + c0 * sr, c0 * cr - s0 * sr
    return np.arctan2(rot_10, rot_00), (rot_10, rot_00)


@pytest.mark.usefixtures("x64")
def test_heading_turned_by_exactly_pi_unwraps_as_navsim():
    # A reversing proposal whose poses are turned by exactly pi: the knot heading differs
    # from the current one by ~pi, so one rounding step of it decides whether NAVSIM's unwrap
    # turns through +pi or -pi. The knot must be the composed rotation's heading, as
    # nuPlan computes it, not wrap(h0 + pi).
    n = 400
    h0 = np.linspace(-3.1, 3.1, n)
    init = np.zeros((n, 11))
    init[:, 2], init[:, 3] = h0, -1.0
    rel = np.zeros((n, 8, 3))
    rel[..., 0], rel[..., 2] = -0.5 * np.arange(1, 9), np.pi
    knots, (rot_10, rot_00) = _official_knot_headings(init, rel)
    unwrapped = np.unwrap(np.concatenate([h0[:, None], knots], 1), axis=-1)
    t_knots, t_query = 0.5 * np.arange(9), 0.1 * np.arange(41)
    want = np.stack([np.interp(t_query, t_knots, u) for u in unwrapped])
    want = np.mod(want + np.pi, 2 * np.pi) - np.pi
    got = np.asarray(T.interpolate_proposal(jnp.asarray(init), jnp.asarray(rel))[..., 2])
    err = _angle_err(got, want).max(-1)
    # The naive knot heading flips the unwrap in a good share of these cases (a test of
    # the composition, not of a lucky grid).
    naive = np.arctan2(np.sin(h0 + np.pi), np.cos(h0 + np.pi))
    naive_turn = np.unwrap(np.stack([h0, naive], 1), axis=-1)[:, 1] - h0
    assert np.sum(np.abs(naive_turn - (unwrapped[:, 1] - h0)) > 1.0) > 20
    # XLA's atan2 and the C library's (NumPy's) differ by one rounding step on some inputs,
    # which flips the turn there too: the official result depends on the machine's libm.
    # Everywhere the two agree on the composed rotation, cfjax follows NAVSIM exactly.
    same_libm = np.asarray(jnp.arctan2(rot_10[:, 0], rot_00[:, 0])) == np.arctan2(
        rot_10[:, 0], rot_00[:, 0]
    )
    assert same_libm.sum() > 0.8 * n
    assert err[same_libm].max() < 1e-12, np.nonzero(same_libm & (err > 1e-12))[0]
    # The 8 knots themselves are exactly the composed rotation's atan2 (same libm).
    poses = np.asarray(T.compose_poses(jnp.asarray(init[:, None, :3]), jnp.asarray(rel)))
    np.testing.assert_array_equal(poses[same_libm, :, 2], knots[same_libm])
