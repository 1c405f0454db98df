"""Kinematic bicycle with first-order actuator lags: the plant of NAVSIM's LQR tracker.

State (..., 11), NAVSIM's `StateIndex` (rear-axle reference, global frame):
    0 x [m], 1 y [m], 2 heading [rad], 3 vx [m/s], 4 vy [m/s], 5 ax [m/s^2], 6 ay [m/s^2],
    7 steering angle [rad], 8 steering rate [rad/s], 9 yaw rate [rad/s], 10 yaw accel [rad/s^2].
Command (..., 2): (acceleration [m/s^2], steering rate [rad/s]).

One explicit-Euler step of length dt (NAVSIM v1.1 `batch_kinematic_bicycle.py`), with
L the wheelbase, tau_a / tau_d the lag time constants:

    a'      = a + dt / (dt + tau_a) (a_cmd - a)
    ddelta' = dt / (dt + tau_d) u
    x+      = x + dt v cos h,     y+ = y + dt v sin h
    h+      = principal(h + dt v tan(delta) / L)        (old v and old delta)
    v+      = v + dt a',          vy+ = 0
    delta+  = clip(delta + dt ddelta', -max_steer, max_steer)
    omega+  = v+ tan(delta+) / L, ax+ = a', ay+ = 0, omega_dot+ = (omega+ - omega) / dt
"""

from __future__ import annotations

import dataclasses
import enum

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Float

from cfjax.kinematics.geometry import EGO_WHEELBASE, principal_value


class StateIndex(enum.IntEnum):
    """Columns of NAVSIM's 11-d ego state array."""

    X = 0
    Y = 1
    HEADING = 2
    VELOCITY_X = 3
    VELOCITY_Y = 4
    ACCELERATION_X = 5
    ACCELERATION_Y = 6
    STEERING_ANGLE = 7
    STEERING_RATE = 8
    ANGULAR_VELOCITY = 9
    ANGULAR_ACCELERATION = 10


STATE_DIM = 11


@dataclasses.dataclass(frozen=True)
class BicycleParams:
    """Plant constants; the defaults are NAVSIM's (nuPlan Pacifica)."""

    wheelbase: float = EGO_WHEELBASE  # m
    max_steer: float = float(jnp.pi / 3)  # rad
    tau_accel: float = 0.2  # s
    tau_steer: float = 0.05  # s


@jax.named_scope("bicycle_step")
def bicycle_step(
    state: Float[Array, "... 11"],
    command: Float[Array, "... 2"],
    dt: float = 0.1,
    params: BicycleParams = BicycleParams(),
) -> Float[Array, "... 11"]:
    """One Euler step of the lagged kinematic bicycle (equations in the module docstring)."""
    x, y, h = state[..., 0], state[..., 1], state[..., 2]
    v, a, steer, yaw_rate = state[..., 3], state[..., 5], state[..., 7], state[..., 9]
    a_cmd, steer_rate_cmd = command[..., 0], command[..., 1]
    L = params.wheelbase

    a_new = a + dt / (dt + params.tau_accel) * (a_cmd - a)
    steer_rate = dt / (dt + params.tau_steer) * steer_rate_cmd

    x_next = x + dt * v * jnp.cos(h)
    y_next = y + dt * v * jnp.sin(h)
    h_next = principal_value(h + dt * v * jnp.tan(steer) / L)
    v_next = v + dt * a_new
    steer_next = jnp.clip(steer + dt * steer_rate, -params.max_steer, params.max_steer)
    yaw_rate_next = v_next * jnp.tan(steer_next) / L
    zero = jnp.zeros_like(x)
    return jnp.stack(
        [
            x_next,
            y_next,
            h_next,
            v_next,
            zero,
            a_new,
            zero,
            steer_next,
            steer_rate,
            yaw_rate_next,
            (yaw_rate_next - yaw_rate) / dt,
        ],
        -1,
    )


@jax.named_scope("rollout_bicycle")
def rollout_bicycle(
    state0: Float[Array, "... 11"],
    commands: Float[Array, "... T 2"],
    dt: float = 0.1,
    params: BicycleParams = BicycleParams(),
) -> Float[Array, "... T+1 11"]:
    """Open-loop rollout of `bicycle_step`; row 0 of the output is `state0` verbatim."""
    state0 = jnp.asarray(state0)
    commands = jnp.broadcast_to(commands, state0.shape[:-1] + commands.shape[-2:])

    def step(state, command):
        nxt = bicycle_step(state, command, dt, params)
        return nxt, nxt

    _, states = lax.scan(step, state0, jnp.moveaxis(commands, -2, 0))
    return jnp.concatenate([state0[..., None, :], jnp.moveaxis(states, 0, -2)], axis=-2)
