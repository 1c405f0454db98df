"""The Chain's kinematic integrator (official release) and its inverse.

Forward model of the release, one step of length dt, controls u = (a, omega):

    v'     = max(v + a dt, 0)
    theta' = wrap(theta + omega dt)
    x'     = x + 0.5 (v cos theta + v' cos theta') dt
    y'     = y + 0.5 (v sin theta + v' sin theta') dt

starting from pose (0, 0, 0) and speed v0 = max(speed0, 1e-4). The release calls this a
bicycle model but integrates acceleration and yaw rate directly; `rollout_bicycle_chain`
offers the wheelbase / steering-angle variant with the same trapezoidal update.

Inverse (`inverse_unicycle`): with u' = (cos theta', sin theta') and d = p' - p,
    omega = wrap(theta' - theta) / dt,
    v'    = (2 d / dt - v u) . u'        (least-squares speed along the new heading),
    a     = (v' - v) / dt.
A pose sequence is reachable iff every v' >= 0 and the component of d across u' vanishes
(`unicycle_residual`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Float, Real

from cfjax.kinematics.geometry import EGO_WHEELBASE, wrap_angle
from cfjax.validation import check_arrays, check_scalar

MIN_SPEED0 = 1e-4  # m/s, the release's floor on the initial speed


def unicycle_step(
    pose: Float[Array, "... 3"],
    speed: Float[Array, "..."],
    controls: Float[Array, "... 2"],
    dt: float = 0.5,
) -> tuple[Float[Array, "... 3"], Float[Array, "..."]]:
    """One trapezoidal step of the Chain's integrator. Returns (pose', speed')."""
    x, y, theta = pose[..., 0], pose[..., 1], pose[..., 2]
    accel, yaw_rate = controls[..., 0], controls[..., 1]
    speed_next = jnp.maximum(speed + accel * dt, 0.0)
    theta_next = wrap_angle(theta + yaw_rate * dt)
    x_next = x + 0.5 * (speed * jnp.cos(theta) + speed_next * jnp.cos(theta_next)) * dt
    y_next = y + 0.5 * (speed * jnp.sin(theta) + speed_next * jnp.sin(theta_next)) * dt
    return jnp.stack([x_next, y_next, theta_next], -1), speed_next


def _check_inputs(owner: str, speed0, series, series_name: str, annotation, dt) -> None:
    """Shapes / dtypes always (trace time under jit), values when concrete; dt > 0.

    speed0 must broadcast against the leading dims of the series; a last axis of the wrong
    size (e.g. controls (..., T, 1), whose yaw rate would be read from the acceleration
    column) is an error rather than a silent reinterpretation.
    """
    check_scalar(owner, "dt", dt, positive=True)
    check_arrays(
        owner,
        {series_name: (series, annotation), "speed0": (speed0, Real[Array, "..."])},
    )


def _initial(speed0: Float[Array, "..."], batch_shape: tuple[int, ...], dtype):
    speed = jnp.broadcast_to(jnp.maximum(jnp.asarray(speed0, dtype), MIN_SPEED0), batch_shape)
    return jnp.zeros(batch_shape + (3,), dtype), speed


@jax.named_scope("rollout_unicycle")
def rollout_unicycle(
    speed0: Float[Array, "..."],
    controls: Float[Array, "... T 2"],
    dt: float = 0.5,
    check: bool = True,
) -> tuple[Float[Array, "... T 3"], Float[Array, "... T"]]:
    """Integrate controls (acceleration m/s^2, yaw rate rad/s) from pose (0, 0, 0).

    Args:
      speed0: initial speed [m/s], broadcast against the leading dims of `controls`
        (e.g. (B, 1) for K modes sharing one ego speed); floored at 1e-4.
      controls: (..., T, 2), a float dtype.
      dt: step length [s] (0.5 in the release), > 0.
      check: check dtypes and shapes (at trace time under jit) and, for concrete inputs,
        that they are finite and dt > 0; False skips the checks.
    Returns:
      poses (..., T, 3), the pose after each step, and speeds (..., T), the speed after it.
    """
    if check:
        _check_inputs("rollout_unicycle", speed0, controls, "controls", Float[Array, "... T 2"], dt)
    controls = jnp.asarray(controls)
    batch_shape = controls.shape[:-2]
    pose0, v0 = _initial(speed0, batch_shape, controls.dtype)

    def step(carry, u):
        pose, v = unicycle_step(*carry, u, dt)
        return (pose, v), (pose, v)

    _, (poses, speeds) = lax.scan(step, (pose0, v0), jnp.moveaxis(controls, -2, 0))
    return jnp.moveaxis(poses, 0, -2), jnp.moveaxis(speeds, 0, -1)


def _inverse_scan(poses, speed0, dt):
    batch_shape = poses.shape[:-2]
    pose0, v0 = _initial(speed0, batch_shape, poses.dtype)

    def step(carry, pose_next):
        pose, v = carry
        theta, theta_next = pose[..., 2], pose_next[..., 2]
        yaw_rate = wrap_angle(theta_next - theta) / dt
        d = pose_next[..., :2] - pose[..., :2]
        u = jnp.stack([jnp.cos(theta), jnp.sin(theta)], -1)
        u_next = jnp.stack([jnp.cos(theta_next), jnp.sin(theta_next)], -1)
        chord = 2.0 * d / dt - v[..., None] * u  # = v' u' for a reachable step
        v_next = jnp.sum(chord * u_next, -1)
        across = chord[..., 0] * u_next[..., 1] - chord[..., 1] * u_next[..., 0]
        accel = (v_next - v) / dt
        # Carry the clamped speed so that a forward rollout of the returned controls follows
        # the same recursion even when a step asks for a negative speed.
        v_carry = jnp.maximum(v_next, 0.0)
        out = (jnp.stack([accel, yaw_rate], -1), v_next, 0.5 * dt * across)
        return (pose_next, v_carry), out

    _, (controls, v_next, across) = lax.scan(step, (pose0, v0), jnp.moveaxis(poses, -2, 0))
    return (
        jnp.moveaxis(controls, 0, -2),
        jnp.moveaxis(v_next, 0, -1),
        jnp.moveaxis(across, 0, -1),
    )


@jax.named_scope("inverse_unicycle")
def inverse_unicycle(
    poses: Float[Array, "... T 3"],
    speed0: Float[Array, "..."],
    dt: float = 0.5,
    check: bool = True,
) -> Float[Array, "... T 2"]:
    """Controls (a, omega) that make `rollout_unicycle(speed0, controls, dt)` return `poses`.

    Exact for reachable sequences (see `unicycle_residual`); otherwise the least-squares
    speed along each new heading. poses: (..., T, 3) float; dt > 0; `check` as in
    `rollout_unicycle`.
    """
    if check:
        _check_inputs("inverse_unicycle", speed0, poses, "poses", Float[Array, "... T 3"], dt)
    return _inverse_scan(jnp.asarray(poses), speed0, dt)[0]


def unicycle_residual(
    poses: Float[Array, "... T 3"],
    speed0: Float[Array, "..."],
    dt: float = 0.5,
) -> tuple[Float[Array, "... T"], Float[Array, "... T"]]:
    """How far a pose sequence is from being reachable by the Chain's integrator.

    Returns (speeds, lateral_error): the speed v' each step needs (negative means the step
    goes backwards, which the clamp forbids) and the displacement [m] across the new heading
    that no control can produce (0 for a reachable step). Inputs are checked as in
    `inverse_unicycle`.
    """
    _check_inputs("unicycle_residual", speed0, poses, "poses", Float[Array, "... T 3"], dt)
    _, v_next, across = _inverse_scan(jnp.asarray(poses), speed0, dt)
    return v_next, across


@jax.named_scope("rollout_bicycle_chain")
def rollout_bicycle_chain(
    speed0: Float[Array, "..."],
    controls: Float[Array, "... T 2"],
    dt: float = 0.5,
    wheelbase: float = EGO_WHEELBASE,
    max_steer: float = jnp.pi / 3,
) -> tuple[Float[Array, "... T 3"], Float[Array, "... T"]]:
    """Wheelbase / steering variant of the Chain's step (an option; the release has none).

    Controls are (acceleration m/s^2, steering angle rad); the steering angle is clipped to
    +-max_steer and turned into a yaw rate at the step's mean speed,
    omega = 0.5 (v + v') tan(delta) / L, then integrated exactly like `rollout_unicycle`
    (inputs checked as there).
    """
    _check_inputs(
        "rollout_bicycle_chain", speed0, controls, "controls", Float[Array, "... T 2"], dt
    )
    controls = jnp.asarray(controls)
    batch_shape = controls.shape[:-2]
    pose0, v0 = _initial(speed0, batch_shape, controls.dtype)

    def step(carry, u):
        pose, v = carry
        accel, steer = u[..., 0], jnp.clip(u[..., 1], -max_steer, max_steer)
        v_next = jnp.maximum(v + accel * dt, 0.0)
        yaw_rate = 0.5 * (v + v_next) * jnp.tan(steer) / wheelbase
        pose, v = unicycle_step(pose, v, jnp.stack([accel, yaw_rate], -1), dt)
        return (pose, v), (pose, v)

    _, (poses, speeds) = lax.scan(step, (pose0, v0), jnp.moveaxis(controls, -2, 0))
    return jnp.moveaxis(poses, 0, -2), jnp.moveaxis(speeds, 0, -1)
