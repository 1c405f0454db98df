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
# # 03 · Residual DDIM: how the Flow refines the Chain's proposals
#
# ChainFlow-VLA plans in two moves. The **Chain** proposes K trajectories autoregressively
# (controls integrated by the unicycle, notebook 01). The **Flow**, a DiT conditioned on the
# ego state and the VLM's hidden states, then samples a per-mode *residual* with DDIM and adds
# it to each proposal:
#
# $$Y_k = Y^{AR}_k + x_0,\qquad x_T \sim \mathcal N(0, I),$$
# $$x_{t_{i+1}} = \sqrt{\bar\alpha_{t_{i+1}}}\,\hat x_0
#   + \sqrt{1-\bar\alpha_{t_{i+1}}}\,\hat\epsilon$$
#
# Here we take a small model, train its Flow for a minute on the synthetic world,
# pick one test scene, and watch the refinement step by step with 2, 4 and 12 DDIM steps.
#
# *What is trained, and why.* The Flow's output layers start at zero (adaLN-Zero), so an
# untrained Flow predicts $\hat\epsilon = 0$ and DDIM returns the start noise rescaled: the
# pictures would show nothing of the method. Training the whole model (encoder, Chain, Flow,
# scorer) is what notebook 04 and `python -m experiments.train quickstart` do, and its compile
# alone takes minutes on this CPU. So here **the encoder and the Chain keep their random
# initialisation** (the proposals are those of an untrained Chain: K nearly identical,
# nearly straight roll-outs, not a driving policy), and **only the Flow is trained**, with the plain
# denoising objective on residuals, $\lVert \epsilon - \hat\epsilon(z_t, t, c, Y^{AR}_k)\rVert^2$
# with $z_t = \sqrt{\bar\alpha_t}(Y^\star - Y^{AR}_k) + \sqrt{1-\bar\alpha_t}\,\epsilon$, on
# **every** mode. The paper's stage II trains the winner mode only (with the Chain and the
# scorer); training all modes makes this Flow pull each proposal toward the expert, which makes
# the mechanics easy to see. The DiT sees the proposals through the paper's proposal tokens
# (`use_proposal_tokens=True`): without them it could not tell the modes apart.

# %%
import dataclasses
import functools
import os
import time

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
import optax
from flax import nnx

import cfjax
from cfjax import diffusion, viz
from cfjax.data.loader import PadConfig, pad_scene
from cfjax.models import chainflow as cf
from cfjax.world import NUM_CHANNELS, WorldConfig, generate_scenes

jax.config.update("jax_platforms", "cpu")
cfjax.enable_compilation_cache()  # .cache/jax: a second run compiles nothing

# %% [markdown]
# ## 1. Data and a small model
# 128 training scenes, generated in memory and padded to fixed shapes (no shards needed), and
# `ChainFlowConfig.small`: a 3-layer ViT on the 64 x 64 BEV raster, K = 16 modes, a 4-block
# DiT over the 64-d caption embedding (the VLM stand-in).

# %%
world = WorldConfig()
pad = PadConfig()


def stack(records):
    padded = [pad_scene(r, pad, world.bev.size) for r in records]
    return {k: jnp.asarray(np.stack([p[k] for p in padded])) for k in padded[0]}


train = stack(generate_scenes(0, "train", range(128), world))
test = stack(generate_scenes(0, "test", range(16), world))
config = cf.ChainFlowConfig.small(NUM_CHANNELS, world.bev.size, world.vlm_dim)
config = dataclasses.replace(
    config, flow=dataclasses.replace(config.flow, use_proposal_tokens=True)
)
K, P = config.num_modes, config.chain.num_poses
model = cf.ChainFlow(config, rngs=nnx.Rngs(0))
graphdef, params = nnx.split(model)


@jax.jit
def propose(params, batch):
    """The Chain's proposals and the Flow's context: computed once, reused by every step."""
    model = nnx.merge(graphdef, params)
    scene, ego = model.encode(batch)
    proposals = model.propose(batch, scene, ego).proposals
    return proposals, model.context(batch, scene)


proposals_train, context_train = propose(params, train)
print("proposals", proposals_train.shape)

# %% [markdown]
# ## 2. A short Flow training
# 150 Adam steps on batches of 8 scenes x 16 modes; the loss is the eps-MSE above, the
# timestep drawn uniformly from 0..999 per scene. (The test suite sets CFJAX_NOTEBOOK_STEPS
# to a few steps: it checks that the notebook runs, not what the pictures show.)

# %%
STEPS = int(os.environ.get("CFJAX_NOTEBOOK_STEPS", 150))
flow_graph, flow_params = nnx.split(model.flow)
schedule = diffusion.scaled_linear_schedule(config.flow.num_train_timesteps)
tx = optax.adam(optax.cosine_decay_schedule(3e-3, STEPS, alpha=0.05))
opt_state = tx.init(flow_params)


@jax.jit
def flow_step(flow_params, opt_state, idx, key):
    k_t, k_eps = jax.random.split(key)
    proposals = proposals_train[idx]
    context = context_train.take(idx)
    t = diffusion.sample_timesteps(k_t, idx.shape[0], config.flow.num_train_timesteps)
    noise = jax.random.normal(k_eps, proposals.shape)

    def loss_fn(p):
        flow = nnx.merge(flow_graph, p)
        out = flow.train_forward(train["expert"][idx], proposals, train["ego_status"][idx],
                                 context, noise, t, schedule)  # fmt: skip
        return jnp.mean((out.eps_pred - out.eps_target) ** 2)

    loss, grads = jax.value_and_grad(loss_fn)(flow_params)
    updates, opt_state = tx.update(grads, opt_state, flow_params)
    return optax.apply_updates(flow_params, updates), opt_state, loss


order = np.random.default_rng(0)
losses = []
start = time.time()
for i in range(STEPS):
    idx = jnp.asarray(order.choice(128, 8, replace=False))
    flow_params, opt_state, loss = flow_step(flow_params, opt_state, idx, jax.random.key(i))
    losses.append(float(loss))
print(f"{STEPS} steps in {time.time() - start:.0f} s (the first one compiles)")

fig, ax = plt.subplots(figsize=(6, 2.4))
ax.plot(losses)
ax.set_xlabel("step")
ax.set_ylabel("eps MSE")
ax.set_yscale("log")
ax.set_title("Flow denoising loss (1 = predicting nothing)", fontsize=9)
plt.tight_layout()
plt.show()

# %% [markdown]
# ## 3. One test scene: the Chain's K proposals
# We take the first test scene whose navigation command is a turn (its junction lies ahead).
# The untrained Chain's K proposals nearly coincide: one straight roll-out close to constant
# velocity (grey, mostly hidden under the green expert). The spread in the pictures below is
# the Flow's doing.
# The start noise is the scene's evaluation noise (`eval_noise`, a pure function of the scene
# id), so every run and every N starts from the same $x_T$.

# %%
scene_index = int(np.flatnonzero(np.isin(np.asarray(test["command"]), (0, 2)))[0])
one = {k: v[scene_index : scene_index + 1] for k, v in test.items()}
proposals, context = propose(params, one)


@functools.partial(jax.jit, static_argnums=2)
def refine(flow_params, proposals, num_steps, context, ego_status, scene_id):
    """DDIM with its trace: the start and the decoded sample after every step (N, K, P, 3)."""
    flow = nnx.merge(flow_graph, flow_params)
    noise = cf.eval_noise(scene_id, K, P)

    def eps_fn(x, t):
        return flow.denoise(x, jnp.broadcast_to(t, (1,)), ego_status, context, proposals)

    _, trace = diffusion.ddim_sample(eps_fn, noise, schedule, num_steps, return_trace=True)
    decode = jax.vmap(lambda x: flow.decode(x, proposals))
    return flow.decode(noise, proposals)[0], decode(trace.sample_out)[:, 0], trace.timesteps


scene = {k: np.asarray(v[0]) for k, v in one.items()}
expert = scene["expert"]
props = np.asarray(proposals[0])
reach = np.abs(np.concatenate([props, expert[None]]).reshape(-1, 3)).max(0)
half = max(12.0, reach[1] + 5)
extent = (-8.0, max(30.0, reach[0] + 6), -half, half)

fig, ax = plt.subplots(figsize=(4.5, 5))
viz.draw_scene(ax, scene, proposals=props, extent=extent, show_reference=False)
ax.legend(loc="lower right", fontsize=7)
plt.show()

# ## 4. DDIM step by step
# Each panel decodes the sample after one DDIM step, $Y^{AR} + x_{t}$, in cyan over the grey
# proposals; the first panel is the start, $Y^{AR} + x_T$: every proposal jittered by unit
# Gaussian noise (metres, radians). With N steps DDIM visits t = 1000 - 1000/N, ..., 0 and the
# last step returns the clean estimate $\hat x_0$ exactly.

# %%
runs = {}
for n in (2, 4, 12):
    start_traj, steps, timesteps = refine(
        flow_params, proposals, n, context, one["ego_status"], one["scene_id"]
    )
    runs[n] = (np.asarray(start_traj), np.asarray(steps), np.asarray(timesteps))

for n, (start_traj, steps, timesteps) in runs.items():
    cols = min(n + 1, 7)
    rows = -(-(n + 1) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(2.3 * cols, 2.9 * rows), squeeze=False)
    panels = axes.reshape(-1)
    t_in = np.asarray(timesteps)
    labels = [f"step {i + 1}: t {t} → {max(t - 1000 // n, 0)}" for i, t in enumerate(t_in)]
    viz.draw_denoising_steps(panels[: n + 1], scene, props, steps, labels,
                             start=start_traj, extent=extent)  # fmt: skip
    panels[0].set_title("start: Y_AR + x_T", fontsize=8)
    for ax in panels[n + 1 :]:
        ax.axis("off")
    fig.suptitle(f"DDIM, N = {n} steps: decoded sample after each step", fontsize=10)
    plt.tight_layout()
    plt.show()

# %% [markdown]
# ## 5. 2, 4 and 12 steps side by side
# Left: the final candidates of each N over the proposals. Right: how far the decoded sample
# is from the expert after each step (mean over modes of the mean pose distance), against the
# fraction of the schedule done; the dashed line is the proposals' own distance.
#
# What to read from it, honestly: each DDIM step replaces the sample by a mix of the current
# clean estimate $\hat x_0$ and the predicted noise, so the start noise is removed a piece at
# a time and the last step lands on $\hat x_0$. After a minute of training the denoiser is far
# from converged, and on this CPU-sized run the candidates end up *further* from the expert
# than the untrained Chain's nearly straight proposals, the more so with more steps (12 steps
# compound 12 imperfect predictions). A trained model (`experiments.train quickstart`,
# then the `table5_ddim*` configs) is what shows the paper's Table 5 comparison; this
# notebook shows the mechanics.
#
# This notebook keeps the release's eps prediction. `quickstart` instead predicts the clean
# residual (`FlowConfig(prediction="sample")`): its untrained Flow returns the proposals
# unchanged rather than amplified noise, and after 300 stage-II steps it lifts the main
# job's PDMS from 73.8 (Chain only) to 82.8, where eps prediction gave 33.1 (BUILD_NOTES.md).

# %%
fig, axes = plt.subplots(1, 4, figsize=(14, 4.4), gridspec_kw={"width_ratios": [1, 1, 1, 1.4]})
for ax, (n, (_, steps, _)) in zip(axes, runs.items()):
    viz.draw_scene(ax, scene, proposals=props, candidates=steps[-1],
                   extent=extent, title=False, show_reference=False)  # fmt: skip
    ax.set_title(f"N = {n}: final candidates", fontsize=9)
axes[0].legend(loc="lower right", fontsize=6)


def distance_to_expert(trajectories):
    return np.linalg.norm(trajectories[..., :2] - expert[:, :2], axis=-1).mean(axis=(-1, -2))


ax = axes[3]
for n, (start_traj, steps, _) in runs.items():
    d = np.concatenate([[distance_to_expert(start_traj)], distance_to_expert(steps)])
    ax.plot(np.arange(n + 1) / n, d, "o-", ms=3, label=f"N = {n}")
ax.axhline(distance_to_expert(props), ls="--", color="grey",
           label="proposals")  # fmt: skip
ax.set_xlabel("fraction of DDIM steps done")
ax.set_ylabel("mean distance to expert [m]")
ax.legend(fontsize=8)
plt.tight_layout()
plt.show()
