# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 01 · Kinematics: how the Chain turns controls into poses
#
# ChainFlow-VLA's Chain predicts **controls** (acceleration, yaw rate) step by step, and a
# kinematic model integrates them into the 8 poses of a proposal. Here we
#
# 1. roll controls out with `lax.scan` (`cfjax.kinematics.rollout_unicycle`),
# 2. compare the Chain's integrator with NAVSIM's lagged kinematic bicycle,
# 3. invert a trajectory back to the controls that produce it,
# 4. differentiate a final pose with respect to the controls.

# %%
import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import cfjax
from cfjax import kinematics as K

jax.config.update("jax_platforms", "cpu")
cfjax.enable_compilation_cache()  # .cache/jax: a second run compiles nothing

# %% [markdown]
# ## 1. A fan of proposals from one control family
# K = 9 modes, 8 steps of 0.5 s; each mode a constant yaw rate, all braking gently.

# %%
yaw_rates = jnp.linspace(-0.4, 0.4, 9)
controls = jnp.stack(
    [jnp.full((9, 8), -0.5), jnp.broadcast_to(yaw_rates[:, None], (9, 8))], -1
)  # (K, T, 2)
poses, speeds = K.rollout_unicycle(10.0, controls, dt=0.5)
print("poses", poses.shape, "speeds", speeds.shape)

fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4))
origin = jnp.zeros((9, 1, 3))
path = jnp.concatenate([origin, poses], axis=1)  # prepend the current pose (0, 0, 0)
for k in range(9):
    ax.plot(path[k, :, 1], path[k, :, 0], "o-", ms=3, label=f"ω={yaw_rates[k]:+.1f} rad/s")
ax.legend(fontsize=7, loc="lower left")
ax.set_xlabel("y [m] (left +)")
ax.set_ylabel("x [m] (forward)")
ax.invert_xaxis()
ax.set_aspect("equal")
ax.set_title("Chain integrator: one proposal per yaw rate")
ax2.plot(0.5 * np.arange(1, 9), speeds.T, color="tab:blue", alpha=0.5)
ax2.set_xlabel("t [s]")
ax2.set_ylabel("speed [m/s]")
ax2.set_title("speed after each step (all modes brake at 0.5 m/s²)")
plt.tight_layout()
plt.show()

# %% [markdown]
# ## 2. The Chain's integrator vs NAVSIM's tracker plant
# The release integrates yaw rate directly; NAVSIM simulates a kinematic bicycle with a
# 3.089 m wheelbase, a steering limit and first-order actuator lags, at 0.1 s. Starting the
# bicycle with the steering angle that gives the same yaw rate, the two plants agree; asking
# the bicycle to *reach* that angle through its steering lag from 0 costs it ground.

# %%
v, w = 8.0, 0.3
steer = jnp.arctan(w * K.EGO_WHEELBASE / v)
state0 = jnp.zeros(11).at[K.StateIndex.VELOCITY_X].set(v)
preset = K.rollout_bicycle(state0.at[K.StateIndex.STEERING_ANGLE].set(steer), jnp.zeros((40, 2)))
ramp_cmds = jnp.zeros((40, 2)).at[:5, 1].set(steer / 0.5)  # steering rate for 0.5 s
ramped = K.rollout_bicycle(state0, ramp_cmds, dt=0.1)  # (41, 11)
uni, _ = K.rollout_unicycle(v, jnp.tile(jnp.array([0.0, w]), (8, 1)), dt=0.5)
uni = jnp.concatenate([jnp.zeros((1, 3)), uni])

fig, ax = plt.subplots(figsize=(5, 5))
ax.plot(preset[:, 1], preset[:, 0], "-", lw=3, alpha=0.5, label="bicycle, steering preset")
ax.plot(ramped[:, 1], ramped[:, 0], "-", label="bicycle, steering through its lag")
ax.plot(uni[:, 1], uni[:, 0], "o--", label="Chain integrator (0.5 s)")
ax.invert_xaxis()
ax.set_aspect("equal")
ax.set_xlabel("y [m]")
ax.set_ylabel("x [m]")
ax.legend(fontsize=8)
ax.set_title("same yaw rate, two plants")
plt.show()
for name, traj in (("preset", preset), ("ramped", ramped)):
    gap = float(jnp.linalg.norm(traj[-1, :2] - uni[-1, :2]))
    print(f"{name} bicycle vs Chain, final gap: {gap:.2f} m")

# %% [markdown]
# ## 3. The inverse: from poses back to controls
# `inverse_unicycle` solves each step in closed form, so a forward rollout of the recovered
# controls reproduces the poses exactly. `unicycle_residual` says whether a trajectory is
# reachable at all (a sideways hop is not).

# %%
true_controls = jnp.stack([jnp.sin(jnp.arange(8.0)), 0.2 * jnp.cos(jnp.arange(8.0))], -1)
target, _ = K.rollout_unicycle(6.0, true_controls)
recovered = K.inverse_unicycle(target, 6.0)
again, _ = K.rollout_unicycle(6.0, recovered)
print("max |controls error|:", float(jnp.abs(recovered - true_controls).max()))
print("max |pose error|:    ", float(jnp.abs(again - target).max()))

fig, ax = plt.subplots(figsize=(8, 3))
t = 0.5 * np.arange(8)
ax.step(t, true_controls[:, 0], where="post", label="true a", lw=3, alpha=0.4)
ax.step(t, recovered[:, 0], where="post", label="recovered a", ls="--")
ax.step(t, true_controls[:, 1], where="post", label="true ω", lw=3, alpha=0.4)
ax.step(t, recovered[:, 1], where="post", label="recovered ω", ls="--")
ax.set_xlabel("t [s]")
ax.legend(ncol=4)
ax.set_title("controls recovered from the poses")
plt.show()

# %% [markdown]
# ## 4. Gradients of the final pose w.r.t. the controls
# The whole rollout is differentiable; here is d(final y)/d(yaw rate at step t): early
# steering moves the endpoint most, because its effect is integrated longest.

# %%


def final_y(ctrl):
    p, _ = K.rollout_unicycle(10.0, ctrl)
    return p[-1, 1]


grad = jax.grad(final_y)(jnp.zeros((8, 2)))
fig, ax = plt.subplots(figsize=(6, 3))
ax.bar(0.5 * np.arange(8), grad[:, 1], width=0.4)
ax.set_xlabel("step start time [s]")
ax.set_ylabel("d y_final / d ω_t  [m per rad/s]")
ax.set_title("sensitivity of the endpoint to each yaw-rate control")
plt.show()
