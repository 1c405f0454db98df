"""NAVSIM v1.1's comfort sub-score: Savitzky-Golay filtered signals, strict bounds.

Savitzky-Golay in scipy's 'interp' mode is linear in the signal, so each stage is one fixed
41 x 41 matrix S, built once by filtering the identity with scipy (the operators NAVSIM's
filter applies, to the last bits of the host's LAPACK: scipy fits by least squares, and its
rounding differs between CPUs by a few ulp). Every stage is rounded to 8 decimals, as the
official code does, and the jerk window is NAVSIM's even window of 8:

    lon_acc = S41(ax),  lat_acc = S41(ay)
    jerk    = J41(S8(hypot(ax, ay))),  lon_jerk = J41(S8(ax))       (S8: EVEN window 8)
    yaw_rate = W5,d1(unwrap(h)),  yaw_acc = W5,d2,p3(unwrap(h))     (window 5 always)
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

NUM_STATES = 41
DT = 0.1
DECIMALS = 8

# (window, polyorder, deriv) of each stage.
SAVGOL_STAGES = {
    "acc_lonlat": (41, 2, 0),
    "acc_smooth_w8": (8, 2, 0),
    "jerk_deriv_w41": (41, 2, 1),
    "yaw_rate_w5": (5, 2, 1),
    "yaw_accel_w5": (5, 3, 2),
}

# Check order of the fixtures: lon_accel, lat_accel, jerk_magnitude, lon_jerk, yaw_accel,
# yaw_rate; (lower, upper) strict bounds.
COMFORT_BOUNDS = (
    (-4.05, 2.40),
    (-4.89, 4.89),
    (-8.37, 8.37),
    (-4.13, 4.13),
    (-1.93, 1.93),
    (-0.95, 0.95),
)
COMFORT_SIGNALS = ("lon_acceleration", "lat_acceleration", "jerk_magnitude", "lon_jerk")
COMFORT_SIGNALS += ("yaw_acceleration", "yaw_rate")


@functools.cache
def savgol_operators(n: int = NUM_STATES) -> dict[str, np.ndarray]:
    """Each stage as an (n, n) float64 matrix: filtered = S @ signal along time."""
    from scipy.signal import savgol_filter

    eye = np.eye(n)
    return {
        name: savgol_filter(eye, w, p, deriv=d, delta=DT, axis=0, mode="interp")
        for name, (w, p, d) in SAVGOL_STAGES.items()
    }


def _apply(name: str, signal: Float[Array, "... T"]) -> Float[Array, "... T"]:
    op = jnp.asarray(savgol_operators(signal.shape[-1])[name], signal.dtype)
    return jnp.round(jnp.einsum("ij,...j->...i", op, signal), DECIMALS)


def _phase_unwrap(heading: Float[Array, "... T"]) -> Float[Array, "... T"]:
    """h - 2 pi * cumsum(round(diff(h) / 2 pi)), the official `_phase_unwrap`."""
    two_pi = 2.0 * jnp.pi
    adjust = jnp.cumsum(jnp.round(jnp.diff(heading, axis=-1) / two_pi), axis=-1)
    adjust = jnp.concatenate([jnp.zeros_like(heading[..., :1]), adjust], axis=-1)
    return heading - two_pi * adjust


def comfort_signals(states: Float[Array, "... 41 11"]) -> dict[str, Float[Array, "... 41"]]:
    """The six filtered, rounded signals the comfort checks bound (names in COMFORT_SIGNALS)."""
    ax, ay = states[..., 5], states[..., 6]
    heading = _phase_unwrap(states[..., 2])
    return {
        "lon_acceleration": _apply("acc_lonlat", ax),
        "lat_acceleration": _apply("acc_lonlat", ay),
        "jerk_magnitude": _apply("jerk_deriv_w41", _apply("acc_smooth_w8", jnp.hypot(ax, ay))),
        "lon_jerk": _apply("jerk_deriv_w41", _apply("acc_smooth_w8", ax)),
        "yaw_acceleration": _apply("yaw_accel_w5", heading),
        "yaw_rate": _apply("yaw_rate_w5", heading),
    }


def comfort_checks(states: Float[Array, "... 41 11"]) -> Bool[Array, "... 6"]:
    """Per check (COMFORT_SIGNALS order): every one of the 41 values strictly within bounds."""
    signals = comfort_signals(states)
    checks = [
        jnp.all((signals[name] > lo) & (signals[name] < hi), axis=-1)
        for name, (lo, hi) in zip(COMFORT_SIGNALS, COMFORT_BOUNDS)
    ]
    return jnp.stack(checks, -1)


def comfort_score(states: Float[Array, "... 41 11"]) -> Float[Array, "..."]:
    """Comfort sub-score: 1 if all six checks pass, else 0."""
    return jnp.all(comfort_checks(states), axis=-1).astype(states.dtype)
