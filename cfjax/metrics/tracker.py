"""NAVSIM v1.1's simulation of a submitted trajectory: interpolation, LQR tracker, bicycle.

Pipeline:
    8 rear-axle poses --compose_poses--> 9 knots (current state + 8 poses)
    --linear / angular interpolation--> 41 proposal states at 0.1 s
    --profile fit (once)--> velocity and curvature profiles (40 each)
    --lax.scan over 40 steps: LQR command, `bicycle_step`--> 41 simulated states.

Every function takes any number of leading batch dims (scene, candidate, ...).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Float

from cfjax.kinematics import (
    STATE_DIM,
    BicycleParams,
    bicycle_step,
    principal_value,
    wrap_angle,
)

NUM_POSES = 8  # submitted poses at 0.5 s
NUM_STATES = 41  # proposal / simulation states at 0.1 s, index 0 = current
DT = 0.1  # s
POSE_INTERVAL_US = 500_000
STATE_INTERVAL_US = 100_000
# Columns of the 11-d state that are interpolated linearly (x, y, vx, vy, ax, ay, steer).
_LINEAR_COLUMNS = (0, 1, 3, 4, 5, 6, 7)


@dataclasses.dataclass(frozen=True)
class TrackerParams:
    """LQR tracker constants; the defaults are NAVSIM v1.1's.

    `true_jerk_penalty` switches the velocity fit's regulariser from NAVSIM's ridge on the
    accelerations (the benchmark's behaviour) to nuPlan's first-difference operator.
    """

    q_longitudinal: float = 10.0
    r_longitudinal: float = 1.0
    q_lateral: tuple[float, float, float] = (1.0, 10.0, 0.0)
    r_lateral: float = 1.0
    horizon: int = 10
    jerk_penalty: float = 1e-4
    curvature_rate_penalty: float = 1e-2
    initial_curvature_penalty: float = 1e-10
    stop_gain: float = 0.5
    stop_velocity: float = 0.2  # m/s
    true_jerk_penalty: bool = False
    bicycle: BicycleParams = BicycleParams()


def ideal_times(dtype=jnp.float64) -> tuple[Float[Array, "9"], Float[Array, "41"]]:
    """Knot and query times [us] on the ideal grid: 0, 0.5, .. 4 s and 0, 0.1, .. 4 s."""
    knots = jnp.arange(NUM_POSES + 1) * POSE_INTERVAL_US
    queries = jnp.arange(NUM_STATES) * STATE_INTERVAL_US
    return knots.astype(dtype), queries.astype(dtype)


def _interp1d(
    knot_values: Float[Array, "... 9 D"],
    knot_times: Float[Array, "... 9"],
    query_times: Float[Array, "... Q"],
) -> Float[Array, "... Q D"]:
    """scipy `interp1d(kind='linear')` arithmetic: y_lo + (y_hi - y_lo) / (t_hi - t_lo) (t - t_lo).

    The bracketing knot is searchsorted(side='left') clipped to [1, n - 1], as scipy does, so a
    query on knot k > 0 interpolates from knot k - 1. Times may be integers (us): differences
    are taken before the cast, which keeps them exact for UTM-epoch timestamps.
    """
    n = knot_times.shape[-1]
    q = jnp.clip(query_times, knot_times[..., :1], knot_times[..., -1:])
    idx = jnp.sum(knot_times[..., None, :] < q[..., :, None], axis=-1)
    hi = jnp.clip(idx, 1, n - 1)
    lo = hi - 1
    t_lo = jnp.take_along_axis(knot_times, lo, axis=-1)
    t_hi = jnp.take_along_axis(knot_times, hi, axis=-1)
    dtype = knot_values.dtype
    span = (t_hi - t_lo).astype(dtype)
    offset = (q - t_lo).astype(dtype)
    y_lo = jnp.take_along_axis(knot_values, lo[..., None], axis=-2)
    y_hi = jnp.take_along_axis(knot_values, hi[..., None], axis=-2)
    slope = (y_hi - y_lo) / span[..., None]
    return slope * offset[..., None] + y_lo


def compose_poses(
    origin: Float[Array, "... 3"], relative: Float[Array, "... 3"]
) -> Float[Array, "... 3"]:
    """nuPlan's `relative_to_absolute_poses`: the pose of the product of SE(2) matrices.

    (x, y) are the translation column of M(origin) @ M(relative), summed in the matrix
    product's order, and the heading is atan2(M[1, 0], M[0, 0]) of the composed rotation,
    not wrap(h0 + rh): the two differ by rounding, and where a knot's heading differs from
    the previous knot's by exactly pi (a pose turned by pi) that rounding decides whether
    the heading unwrap turns through +pi or -pi.
    """
    x0, y0, h0 = origin[..., 0], origin[..., 1], origin[..., 2]
    rx, ry, rh = relative[..., 0], relative[..., 1], relative[..., 2]
    c0, s0, cr, sr = jnp.cos(h0), jnp.sin(h0), jnp.cos(rh), jnp.sin(rh)
    x = (c0 * rx - s0 * ry) + x0
    y = (s0 * rx + c0 * ry) + y0
    heading = jnp.arctan2(s0 * cr + c0 * sr, c0 * cr - s0 * sr)
    return jnp.stack([x, y, heading], -1)


def _unwrap(angles: Float[Array, "... N"]) -> Float[Array, "... N"]:
    """numpy's `unwrap` (period 2 pi, discontinuity pi), step for step."""
    dd = jnp.diff(angles, axis=-1)
    ddmod = jnp.mod(dd + jnp.pi, 2.0 * jnp.pi) - jnp.pi
    ddmod = jnp.where((ddmod == -jnp.pi) & (dd > 0), jnp.pi, ddmod)
    correction = jnp.where(jnp.abs(dd) < jnp.pi, 0.0, ddmod - dd)
    return jnp.concatenate(
        [angles[..., :1], angles[..., 1:] + jnp.cumsum(correction, axis=-1)], axis=-1
    )


@jax.named_scope("interpolate_proposal")
def interpolate_proposal(
    initial_state: Float[Array, "... 11"],
    relative_poses: Float[Array, "... 8 3"],
    knot_times: Float[Array, "... 9"] | None = None,
    query_times: Float[Array, "... 41"] | None = None,
) -> Float[Array, "... 41 11"]:
    """8 rear-axle-frame poses -> 41 proposal states in the global frame.

    Knot 0 is the full current state, knots 1..8 the global poses with velocity, acceleration
    and steering 0. x, y, vx, vy, ax, ay and the steering angle are linear in time; the
    heading is unwrapped over the 9 knots, interpolated and wrapped to [-pi, pi); columns
    8..10 are 0. `knot_times` / `query_times` [us] default to the ideal grid; NAVSIM's own
    truncated microsecond times (fixture arrays `knot_time_us`, `query_time_us`) give exact
    parity (the ideal grid moves poses by up to 3e-5 m).
    """
    dtype = initial_state.dtype
    relative_poses = jnp.asarray(relative_poses, dtype)
    if knot_times is None or query_times is None:
        k_ideal, q_ideal = ideal_times(dtype)
        knot_times = k_ideal if knot_times is None else knot_times
        query_times = q_ideal if query_times is None else query_times
    batch = jnp.broadcast_shapes(initial_state.shape[:-1], relative_poses.shape[:-2])
    initial_state = jnp.broadcast_to(initial_state, batch + (STATE_DIM,))
    relative_poses = jnp.broadcast_to(relative_poses, batch + (NUM_POSES, 3))
    knot_times = jnp.broadcast_to(knot_times, batch + (NUM_POSES + 1,))
    query_times = jnp.broadcast_to(query_times, batch + (NUM_STATES,))

    poses = compose_poses(initial_state[..., None, :3], relative_poses)
    linear_cols = jnp.asarray(_LINEAR_COLUMNS)
    first = initial_state[..., linear_cols]
    rest = jnp.zeros(batch + (NUM_POSES, len(_LINEAR_COLUMNS)), dtype)
    rest = rest.at[..., :2].set(poses[..., :2])
    linear_knots = jnp.concatenate([first[..., None, :], rest], axis=-2)
    heading_knots = jnp.concatenate([initial_state[..., None, 2], poses[..., 2]], axis=-1)

    linear = _interp1d(linear_knots, knot_times, query_times)
    heading = _interp1d(_unwrap(heading_knots)[..., None], knot_times, query_times)[..., 0]
    out = jnp.zeros(batch + (NUM_STATES, STATE_DIM), dtype)
    out = out.at[..., linear_cols].set(linear)
    return out.at[..., 2].set(principal_value(heading))


def _velocity_regulariser(params: TrackerParams) -> np.ndarray:
    """R^T R (40 x 40, float64) of the velocity fit over x = [v0, a_0 .. a_38].

    NAVSIM's batch code builds R (38 x 40) with R[r, 1 + r] = -1 and one +1 at R[37, 39]: a
    ridge on a_0 .. a_36 plus (a_38 - a_37)^2 (NAVSIM's off-by-one). The corrected variant is
    the first difference a_{r+1} - a_r for r = 0 .. 37.
    """
    n = NUM_STATES - 1
    rows = np.arange(n - 2)
    R = np.zeros((n - 2, n))
    R[rows, rows + 1] = -1.0
    if params.true_jerk_penalty:
        R[rows, rows + 2] = 1.0
    else:
        R[n - 3, n - 1] = 1.0
    return R.T @ R


def _integrator(n: int) -> np.ndarray:
    """Columns [1, dt * (j < i)]: row i maps [x0, rate_0 .. rate_{n-2}] to x0 + dt sum_{j<i}."""
    i = np.arange(n)[:, None]
    j = np.arange(n)[None, :]
    return np.where(j == 0, 1.0, np.where(j <= i, DT, 0.0))


@functools.cache
def _velocity_operator(params: TrackerParams) -> np.ndarray:
    """G (40 x 40, float64): velocity profile = G r, r_i = dt (cos psi_i dx_i + sin psi_i dy_i).

    The velocity fit's normal matrix A^T A + jerk_penalty R^T R with rows
    dt (cos psi_i, sin psi_i) integ[i] is dt^2 integ^T integ + jerk_penalty R^T R, since
    cos^2 + sin^2 = 1: the same for every proposal, so it is inverted once, in float64.
    """
    n = NUM_STATES - 1
    integ = _integrator(n)
    lhs = DT**2 * integ.T @ integ + params.jerk_penalty * _velocity_regulariser(params)
    return integ @ np.linalg.solve(lhs, integ.T)


@jax.named_scope("fit_profiles")
def fit_profiles(
    proposal_states: Float[Array, "... 41 11"], params: TrackerParams = TrackerParams()
) -> tuple[Float[Array, "... 40"], Float[Array, "... 40"]]:
    """Regularised least-squares velocity and curvature profiles.

    Velocity: d_i ~ dt (cos psi_i, sin psi_i) (v0 + dt sum_{j<i} a_j), solve
    (A^T A + jerk_penalty R^T R) x = A^T d; A^T A is constant (`_velocity_operator`).
    Curvature: dh_i ~ v_i dt (k0 + dt sum_{j<i} kdot_j), solve
    (A^T A + diag(1e-10, 1e-2, ..)) x = A^T dh, rewritten as a tridiagonal system in the
    profile itself (see the comment below). Returns (v, kappa), 40 values each.
    """
    dtype = proposal_states.dtype
    n = NUM_STATES - 1
    x, y, h = proposal_states[..., 0], proposal_states[..., 1], proposal_states[..., 2]
    dx, dy = jnp.diff(x, axis=-1), jnp.diff(y, axis=-1)
    dh = principal_value(jnp.diff(h, axis=-1))
    psi = h[..., :-1]

    r = DT * (jnp.cos(psi) * dx + jnp.sin(psi) * dy)
    velocity = jnp.einsum("ij,...j->...i", jnp.asarray(_velocity_operator(params), dtype), r)

    # Curvature, rewritten exactly: with u_i = kappa_i - k0 = dt sum_{j<i} kdot_j (u_0 = 0)
    # the objective is sum_i (a_i (k0 + u_i) - dh_i)^2 + q0 k0^2 + lam sum_i (u_i - u_{i-1})^2,
    # lam = q / dt^2. For fixed k0, u_1.. solves T u = a dh - a^2 k0 with the tridiagonal,
    # well-conditioned T = diag(a^2) + lam Laplacian (u_0 = 0 as boundary), so
    # u = p - k0 s with T p = a dh, T s = a^2; k0 then solves its scalar normal equation.
    # Why not the profile kappa as unknowns (one tridiagonal system): its constant mode is
    # held only by q0 = 1e-10 next to lam = 1, lost in float32 when the ego stands still.
    a = velocity * DT
    w, b = a * a, a * dh
    lam = params.curvature_rate_penalty / DT**2
    degree = jnp.full((n - 1,), 2.0, dtype).at[-1].set(1.0)
    diag = w[..., 1:] + jnp.broadcast_to(lam * degree, w[..., 1:].shape)
    off = jnp.full(diag.shape, -lam, dtype)
    lower, upper = off.at[..., 0].set(0.0), off.at[..., -1].set(0.0)
    rhs = jnp.stack([b[..., 1:], w[..., 1:]], axis=-1)
    sol = lax.linalg.tridiagonal_solve(lower, diag, upper, rhs)
    p_, s_ = sol[..., 0], sol[..., 1]
    num = jnp.sum(b, -1) - jnp.sum(w[..., 1:] * p_, -1)
    den = jnp.sum(w, -1) + params.initial_curvature_penalty - jnp.sum(w[..., 1:] * s_, -1)
    k0 = num / den
    curvature = jnp.concatenate([k0[..., None], k0[..., None] + p_ - k0[..., None] * s_], -1)
    return velocity, curvature


def lqr_command(
    state: Float[Array, "... 11"],
    reference_pose: Float[Array, "... 3"],
    velocity_ref: Float[Array, "..."],
    curvature_window: Float[Array, "... H"],
    params: TrackerParams = TrackerParams(),
) -> Float[Array, "... 2"]:
    """One tracker command (acceleration, steering rate) from the current simulated state.

    Stopping controller if v_ref <= 0.2 and v <= 0.2: a = -0.5 (v - v_ref), u = 0. Otherwise
    a = -B q (v - v_ref) / (B^2 q + r) with B = H dt, and the lateral LQR over the error
    e = [lateral, heading, steer]: propagate e along v_j = v + a dt j with
    e_lat+ = e_lat + v_j dt e_h, e_h+ = e_h + v_j dt / L steer - v_j kappa_j dt,
    steer+ = steer + dt u, giving eps (u = 0) and the input response b; wrap eps[1], eps[2];
    u = -(b^T Q eps) / (b^T Q b + R).
    """
    L = params.bicycle.wheelbase
    x, y, h = state[..., 0], state[..., 1], state[..., 2]
    v, steer = state[..., 3], state[..., 7]
    xr, yr, hr = reference_pose[..., 0], reference_pose[..., 1], reference_pose[..., 2]
    e_lat = -(x - xr) * jnp.sin(hr) + (y - yr) * jnp.cos(hr)
    e_head = wrap_angle(h - hr)

    b_long = params.horizon * DT
    q_long, r_long = params.q_longitudinal, params.r_longitudinal
    accel = -(b_long * q_long) * (v - velocity_ref) / (b_long * q_long * b_long + r_long)

    steps = jnp.arange(params.horizon, dtype=state.dtype).reshape((1,) * v.ndim + (-1,))
    v_lin = v[..., None] + accel[..., None] * DT * steps  # (..., H)

    def propagate(carry, inputs):
        eps, resp = carry  # zero-input error (..., 3) and unit-input response (..., 3)
        vj, kj = inputs
        a_j, b_j = vj * DT, vj * DT / L
        eps = jnp.stack(
            [
                eps[..., 0] + a_j * eps[..., 1],
                eps[..., 1] + b_j * eps[..., 2] - vj * kj * DT,
                eps[..., 2],
            ],
            -1,
        )
        resp = jnp.stack(
            [
                resp[..., 0] + a_j * resp[..., 1],
                resp[..., 1] + b_j * resp[..., 2],
                resp[..., 2] + DT,
            ],
            -1,
        )
        return (eps, resp), None

    eps0 = jnp.stack([e_lat, e_head, steer], -1)
    (eps, resp), _ = lax.scan(
        propagate,
        (eps0, jnp.zeros_like(eps0)),
        (jnp.moveaxis(v_lin, -1, 0), jnp.moveaxis(curvature_window, -1, 0)),
        unroll=True,
    )
    eps = jnp.concatenate([eps[..., :1], wrap_angle(eps[..., 1:])], -1)
    q_lat = jnp.asarray(params.q_lateral, state.dtype).reshape((1,) * (eps.ndim - 1) + (3,))
    steer_rate = -jnp.sum(resp * q_lat * eps, -1) / (
        jnp.sum(resp * q_lat * resp, -1) + params.r_lateral
    )

    stop = (velocity_ref <= params.stop_velocity) & (v <= params.stop_velocity)
    accel = jnp.where(stop, -params.stop_gain * (v - velocity_ref), accel)
    steer_rate = jnp.where(stop, 0.0, steer_rate)
    return jnp.stack([accel, steer_rate], -1)


@jax.named_scope("track_proposal")
def track_proposal(
    initial_state: Float[Array, "... 11"],
    proposal_states: Float[Array, "... 41 11"],
    params: TrackerParams = TrackerParams(),
) -> tuple[Float[Array, "... 41 11"], Float[Array, "... 40 2"]]:
    """LQR tracker + kinematic bicycle for 40 steps; returns (simulated states, commands).

    Step i tracks reference pose proposal_states[i] with v_ref = v[min(i + H, 39)] and the
    curvature window kappa[min(i + j, 39)], j = 0 .. H - 1. Row 0 is `initial_state` verbatim.
    """
    n = NUM_STATES - 1
    batch = jnp.broadcast_shapes(initial_state.shape[:-1], proposal_states.shape[:-2])
    initial_state = jnp.broadcast_to(initial_state, batch + (STATE_DIM,))
    proposal_states = jnp.broadcast_to(proposal_states, batch + (NUM_STATES, STATE_DIM))
    velocity, curvature = fit_profiles(proposal_states, params)
    steps = jnp.arange(n)
    v_ref = jnp.take(velocity, jnp.minimum(steps + params.horizon, n - 1), axis=-1)
    window_idx = jnp.minimum(steps[:, None] + jnp.arange(params.horizon)[None, :], n - 1)
    k_window = jnp.take(curvature, window_idx, axis=-1)  # (..., 40, H)
    ref_pose = proposal_states[..., :n, :3]

    def step(state, inputs):
        pose, vr, kw = inputs
        command = lqr_command(state, pose, vr, kw, params)
        nxt = bicycle_step(state, command, DT, params.bicycle)
        return nxt, (nxt, command)

    xs = (jnp.moveaxis(ref_pose, -2, 0), jnp.moveaxis(v_ref, -1, 0), jnp.moveaxis(k_window, -2, 0))
    _, (states, commands) = lax.scan(step, initial_state, xs)
    states = jnp.concatenate([initial_state[..., None, :], jnp.moveaxis(states, 0, -2)], axis=-2)
    return states, jnp.moveaxis(commands, 0, -2)


def simulate_trajectory(
    initial_state: Float[Array, "... 11"],
    relative_poses: Float[Array, "... 8 3"],
    knot_times: Float[Array, "... 9"] | None = None,
    query_times: Float[Array, "... 41"] | None = None,
    params: TrackerParams = TrackerParams(),
) -> Float[Array, "... 41 11"]:
    """Submitted 8 poses -> 41 simulated ego states (interpolate, then track)."""
    proposal = interpolate_proposal(initial_state, relative_poses, knot_times, query_times)
    states, _ = track_proposal(initial_state, proposal, params)
    return states
