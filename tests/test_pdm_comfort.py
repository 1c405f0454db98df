"""Comfort: Savitzky-Golay operators, rounded signals and strict checks vs the official code."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import load_fixture

from cfjax.metrics import comfort as C

_signals = jax.jit(C.comfort_signals)
_checks = jax.jit(C.comfort_checks)


def test_operators_equal_the_shipped_matrices():
    # scipy fits the filters by least squares through the host's LAPACK, whose kernels round
    # differently from CPU to CPU: bit-identical on the host that made the fixtures, within
    # 14 eps of each operator's largest entry on an AMD EPYC host (4.2e-16 for acc_lonlat);
    # NAVSIM's own filter rounds the same way. The signals are rounded to 8 decimals.
    shipped = load_fixture("navsim_pdm/savgol_operators.npz")
    ours = C.savgol_operators()
    assert set(ours) == set(shipped)
    for name, op in ours.items():
        scale = np.max(np.abs(shipped[name]))
        np.testing.assert_allclose(op, shipped[name], rtol=0, atol=64 * np.finfo(float).eps * scale,
                                   err_msg=name)  # fmt: skip


@pytest.mark.usefixtures("x64")
@pytest.mark.parametrize("name", ["comfort_cases", "comfort_synthetic"])
def test_signals_and_checks_parity(name):
    d = load_fixture(f"navsim_pdm/{name}.npz")
    states = jnp.asarray(d["states"])
    signals = _signals(states)
    for key in C.COMFORT_SIGNALS:
        # Rounded to 8 decimals on both sides: equal up to a last-bit rounding of the matmul.
        np.testing.assert_allclose(signals[key], d[key], rtol=0, atol=1e-12, err_msg=key)
    np.testing.assert_array_equal(_checks(states), d["checks"])
    np.testing.assert_array_equal(C.comfort_score(states), d["comfortable"])
    assert 0 < d["comfortable"].sum() < len(d["comfortable"])  # both outcomes exercised


def test_smooth_cruise_is_comfortable_and_hard_brake_is_not():
    t = 0.1 * jnp.arange(41)
    cruise = jnp.zeros((41, 11)).at[:, 0].set(10.0 * t).at[:, 3].set(10.0)
    brake = cruise.at[:, 5].set(jnp.where(t > 1.0, -6.0, 0.0))
    turn = cruise.at[:, 2].set(1.2 * t)  # yaw rate 1.2 rad/s > 0.95
    states = jnp.stack([cruise, brake, turn])
    checks = np.asarray(_checks(states))
    assert checks[0].all()
    assert not checks[1, 0] and not checks[1, 3]  # lon accel and lon jerk
    assert not checks[2, 5] and checks[2, :4].all()  # yaw rate only
    np.testing.assert_array_equal(C.comfort_score(states), [1.0, 0.0, 0.0])


def test_bounds_are_strict():
    # A constant lon accel of exactly 2.40 filters to 2.40 (polynomial fit is exact): fails.
    states = jnp.zeros((2, 41, 11)).at[0, :, 5].set(2.40).at[1, :, 5].set(2.39)
    with jax.enable_x64(True):
        checks = np.asarray(C.comfort_checks(jnp.asarray(states, jnp.float64)))
    assert not checks[0, 0] and checks[1, 0]


def test_heading_wrap_does_not_fake_a_yaw_rate():
    t = 0.1 * jnp.arange(41)
    h = C._phase_unwrap(jnp.pi - 0.2 + 0.1 * t)  # crosses +pi
    wrapped = jnp.mod(jnp.pi - 0.2 + 0.1 * t + jnp.pi, 2 * jnp.pi) - jnp.pi
    states = jnp.zeros((41, 11)).at[:, 2].set(wrapped)
    np.testing.assert_allclose(_signals(states)["yaw_rate"], 0.1, atol=1e-4)
    np.testing.assert_allclose(C._phase_unwrap(wrapped), h, atol=1e-5)
