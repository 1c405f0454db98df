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
# # 02 · The synthetic world and what the PDM score punishes
#
# cfjax trains and evaluates on a procedural driving world stored in the same schema as
# NAVSIM-derived data: a road map (drivable area, lanes, the route), agents with 4 s of future,
# the ego state, an IDM expert (green) and a PDM-Closed-style reference (purple), a BEV raster
# and a caption that carries what the raster cannot show (traffic-light state, road-closed
# signs, construction speed limits). Here we
#
# 1. draw one scene of each kind (junction, curve, merge, blocked lane) with its caption,
# 2. take one scene and perturb its expert step by step until it collides, leaves the road,
#    becomes uncomfortable or stops making progress, and watch the PDM sub-scores react.

# %%
import jax
import matplotlib.pyplot as plt
import numpy as np

import cfjax
from cfjax import viz
from cfjax.data.loader import PadConfig, pad_scene, to_pdm_scene
from cfjax.metrics.pdm import pdm_score
from cfjax.world import SCENE_TYPES, WorldConfig, generate_scenes

jax.config.update("jax_platforms", "cpu")
cfjax.enable_compilation_cache()  # .cache/jax: a second run compiles nothing

# %% [markdown]
# ## 1. A few scenes
# Scenes are a pure function of (seed, split, index): `generate_scenes(0, "test", range(40))`
# always gives the same 40. We pick the first of each kind. In the pictures x (forward) points
# up and the ego (blue box) sits at the origin; orange boxes are moving agents with dotted
# tracks to 4 s, red ones static obstacles; the light-blue lanes are on the route.

# %%
world = WorldConfig()
scenes = generate_scenes(0, "test", range(40), world)
wanted = {
    "junction": lambda r: SCENE_TYPES[r["scene_type"]] == "junction",
    "curve": lambda r: SCENE_TYPES[r["scene_type"]] == "curve",
    "merge": lambda r: SCENE_TYPES[r["scene_type"]] == "merge",
    "blocked lane": lambda r: SCENE_TYPES[r["scene_type"]] == "blocked",
}
picked = {name: next(r for r in scenes if match(r)) for name, match in wanted.items()}

fig, axes = plt.subplots(1, 4, figsize=(15, 5.2))
for ax, (name, rec) in zip(axes, picked.items()):
    viz.draw_scene(ax, rec)
    ax.set_xlabel(name, fontsize=10)
axes[0].legend(loc="lower left", fontsize=7)
plt.tight_layout()
plt.show()

# %% [markdown]
# The model sees the scene as a BEV raster (channels: drivable area, lanes, route, agents,
# static objects, ...) plus the caption's hidden states from a frozen text encoder that
# stands in for the VLM. The raster of the junction scene:

# %%
size = world.bev.size
rec = picked["junction"]
bev = np.unpackbits(rec["bev"], axis=-1, count=size * size).reshape(-1, size, size)
fig, (ax, ax2) = plt.subplots(1, 2, figsize=(8.5, 4.4))
viz.draw_scene(ax, rec)
ax2.imshow(viz.bev_image(bev), interpolation="nearest")
ax2.set_title(f"BEV raster {bev.shape}", fontsize=8)
ax2.set_xticks([])
ax2.set_yticks([])
plt.tight_layout()
plt.show()

# %% [markdown]
# ## 2. Perturbing a trajectory until the PDM score objects
#
# NAVSIM's PDM score simulates a candidate (LQR tracker + kinematic bicycle, 4 s at 10 Hz)
# and multiplies two hard gates with a weighted mean of soft terms:
#
# $$\mathrm{PDMS} = \mathrm{NC}\cdot\mathrm{DAC}\cdot
#   \frac{5\,\mathrm{EP} + 5\,\mathrm{TTC} + 2\,\mathrm{C}}{12}$$
#
# NC: 1 without an at-fault collision, 0 for hitting a vehicle, pedestrian or cyclist, 0.5 for
# a static object;
# DAC: the ego box stays inside the drivable area; TTC: no agent within the time-to-collision
# horizon; EP: progress along the route relative to the best of {PDM-Closed reference, this
# candidate}; C: comfort (acceleration, jerk, yaw-rate limits on the simulated states).
#
# We take a merge scene with a lead car ahead (test scene 17, picked because each
# perturbation below trips a different sub-score first) and perturb its expert in four ways,
# each at 9 sizes from 0 (the expert itself) to large:
#
# * **push on**: extra constant acceleration along x, $x_i \mathrel{+}= \tfrac12 a t_i^2$,
# * **swerve left**: a lateral drift $y_i \mathrel{+}= d\,(t_i / 4\,\mathrm{s})^2$,
# * **wobble**: a lateral sine $y_i \mathrel{+}= A \sin(2\pi t_i / 2\,\mathrm{s})$,
# * **hesitate**: the same path, but only a fraction $1 - f$ of its arc length covered.
#
# Headings are recomputed from the perturbed positions. All 36 candidates are scored in one
# jitted `pdm_score` call (one compilation).

# %%
scene = scenes[17]
times = 0.5 * np.arange(1, 9)
expert = scene["expert"].astype(np.float64)


def with_headings(xy):
    """Poses (8, 3) from positions (8, 2): heading of each step's displacement (kept when
    the step is too short to define one)."""
    d = np.diff(np.concatenate([np.zeros((1, 2)), xy]), axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    moving = np.linalg.norm(d, axis=-1) > 1e-3
    # carry the last defined heading forward over stationary steps
    idx = np.maximum.accumulate(np.where(moving, np.arange(8), -1))
    h = np.where(idx >= 0, h[np.maximum(idx, 0)], 0.0)
    return np.concatenate([xy, h[:, None]], -1)


def along_path(poses, fraction):
    """Positions at `fraction` of each pose's arc length along the path of `poses`."""
    path = np.concatenate([np.zeros((1, 2)), poses[:, :2]])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=-1))])
    a = arc[1:] * fraction
    return np.stack([np.interp(a, arc, path[:, 0]), np.interp(a, arc, path[:, 1])], -1)


s = np.linspace(0.0, 1.0, 9)
families = {
    "push on": (3.0 * s, "extra acceleration a [m/s²]",
                lambda a: expert[:, :2] + np.stack([0.5 * a * times**2, 0 * times], -1)),
    "swerve left": (12.0 * s, "lateral drift d at 4 s [m]",
                    lambda d: expert[:, :2] + np.stack([0 * times, d * (times / 4) ** 2], -1)),
    "wobble": (1.5 * s, "sine amplitude A [m]",
               lambda amp: expert[:, :2]
               + np.stack([0 * times, amp * np.sin(2 * np.pi * times / 2.0)], -1)),
    "hesitate": (0.9 * s, "fraction of the path not driven f",
                 lambda f: along_path(expert, 1.0 - f)),
}  # fmt: skip
candidates = np.stack(
    [with_headings(make(v)) for sizes, _, make in families.values() for v in sizes]
).astype(np.float32)  # (36, 8, 3)

padded = pad_scene(scene, PadConfig(), size)
batch = {k: np.asarray(v)[None] for k, v in padded.items()}
result = jax.jit(pdm_score)(to_pdm_scene(batch), candidates[None])
scores = {n: np.asarray(getattr(result, n))[0] for n in viz.SUBSCORE_LABELS}
print("caption:", scene["caption"].tobytes().decode())

# %% [markdown]
# Each row: the perturbed trajectories on the scene (colour = size, the green expert is size
# 0), and the sub-scores at each size (green 1, red 0; the line separates the PDMS row).

# %%
for f, (name, (sizes, label, _)) in enumerate(families.items()):
    rows = slice(9 * f, 9 * f + 9)
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(12, 4.2), gridspec_kw={"width_ratios": [1, 1.6]})
    viz.draw_scene(ax, scene, extent=(-10.0, 45.0, -15.0, 15.0), title=False,
                   show_reference=False)  # fmt: skip
    mappable = viz.draw_trajectory_family(ax, candidates[rows], sizes)
    fig.colorbar(mappable, ax=ax, label=label, shrink=0.8)
    ax.set_title(name, fontsize=10)
    viz.draw_subscore_grid(ax2, sizes, {k: v[rows] for k, v in scores.items()}, xlabel=label,
                           fmt="{:.2g}")  # fmt: skip
    ax2.set_title(f"{name}: PDM sub-scores against the perturbation size", fontsize=9)
    plt.tight_layout()
    plt.show()

# %% [markdown]
# What the rows show:
#
# * **push on** — the ego lane ends and the expert slots in behind the car on the left;
#   pushing on closes in on that car: TTC drops first (the car is inside the
#   time-to-collision horizon before contact, PDMS 7/12), then the ego hits it (NC 0) and runs
#   past the end of its lane (DAC 0); the hardest pushes pass the car before it gets there
#   (NC and TTC back to 1) but still leave the road, and finally break the comfort limits.
# * **swerve left** — across the lane edge: DAC gates PDMS to 0 once the ego box leaves the
#   drivable area, with nothing hit.
# * **wobble** — stays on the road and clear of the car until the tracked motion exceeds the
#   comfort limits (C 0 costs 2/12 of the score).
# * **hesitate** — nothing is unsafe, but EP falls with the distance given up. EP is
#   progress relative to the best of {PDM-Closed reference, candidate}: here the reference
#   drives a little further than the expert, so even the expert has EP 0.89.
#
# All four side by side, PDMS against the relative perturbation size:

# %%
fig, ax = plt.subplots(figsize=(7, 3))
for f, name in enumerate(families):
    ax.plot(s, scores["pdms"][9 * f : 9 * f + 9], "o-", label=name)
ax.set_xlabel("relative perturbation size (0 = expert, 1 = largest above)")
ax.set_ylabel("PDMS")
ax.set_ylim(-0.05, 1.05)
ax.legend(fontsize=8)
ax.set_title("hard gates (NC, DAC) drop the score to 0; soft terms lower it", fontsize=9)
plt.tight_layout()
plt.show()
