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
# # 04 · Train (or load) a model and plan on test scenes
#
# If the `quickstart` run exists (`cfjax-train quickstart` writes
# `runs/quickstart`, both stages), this notebook loads its best checkpoint (stage II if there
# is one, else stage I). Otherwise it trains a tiny model right here, in a temporary
# folder, with the same code (`cfjax.training.pipeline.train_stages`): stage I only (the Chain
# and the scorer, with online PDM targets), for a few dozen steps, so that the notebook stays
# within the test-suite budget. Notebook 03 shows the Flow's refinement on its own.
#
# Then it plans on test scenes and draws the result next to the expert: expert green, the
# Chain's proposals grey, refined candidates cyan (with a Flow), the chosen trajectory red,
# with the chosen trajectory's PDM score.

# %%
import dataclasses
import os
import pathlib
import shutil
import tempfile

import jax
import matplotlib.pyplot as plt
import numpy as np

import cfjax
from cfjax import viz
from cfjax.experiments.configs import get_config
from cfjax.training import evaluate as ev
from cfjax.training import pipeline

jax.config.update("jax_platforms", "cpu")
cfjax.enable_compilation_cache()  # .cache/jax: a second run of this notebook compiles nothing

# %% [markdown]
# ## 1. Load the quickstart checkpoint, or train a tiny model
# `cfjax.load_planner(run_dir)` rebuilds the model from the run's config.json and restores
# its best checkpoint (stage II if there is one, else stage I): `(graphdef, state, config)`.

# %%
repo = pathlib.Path(cfjax.__file__).resolve().parents[1]  # the checkout holding cfjax/
# `make train` writes runs/main (the full model in runs/main/bev_vlm); the quickstart config
# writes runs/quickstart.
runs = [repo / "runs" / "quickstart", repo / "runs" / "main" / "bev_vlm"]
found = None
for run in runs:
    try:
        graphdef, state, config = cfjax.load_planner(run)
    except Exception as err:  # absent, or written by another version of cfjax
        print(f"not using {run}: {err}")
        continue
    found = run
    # the data set's path is relative to where the run was launched: the checkout
    config = dataclasses.replace(
        config, data=dataclasses.replace(config.data, path=str(repo / config.data.path))
    )
    print(f"loaded {run} ({'with' if config.model.use_flow else 'without'} the Flow)")
    break

if found is None:
    folder = pathlib.Path(tempfile.mkdtemp(prefix="cfjax_nb04_"))
    # 30 steps; the test suite sets CFJAX_NOTEBOOK_STEPS to a few (it checks that this runs).
    steps = int(os.environ.get("CFJAX_NOTEBOOK_STEPS", 30))
    base = get_config("quickstart")
    config = dataclasses.replace(
        base,
        workdir=str(folder / "run"),
        data=dataclasses.replace(base.data, path=str(folder / "data"), synthetic=True,
                                 train_scenes=64, test_scenes=16, twin_pairs=0),
        model=dataclasses.replace(base.model, use_flow=False),
        train=dataclasses.replace(base.train, stage1_steps=steps, stage2_steps=0, batch_size=8,
                                  base_lr=1e-3, log_every=10, checkpoint_every=1000),
        eval=dataclasses.replace(base.eval, num_scenes=16, batch_size=8),
    )  # fmt: skip
    manifest = pipeline.ensure_dataset(config.data)
    pipeline.write_config(folder / "run", config, manifest)  # what load_planner reads
    stage_one, _, _ = pipeline.train_stages(config, folder / "run", manifest, None)
    val = {k: round(v, 3) for k, v in stage_one.metrics.items() if k != "val_num_scenes"}
    print("trained stage I for", stage_one.step, "steps; validation:", val)
    # the same as the trained stage_one.params / .frozen, read back from the checkpoint
    graphdef, state, config = cfjax.load_planner(folder / "run")

# %% [markdown]
# ## 2. Plan on test scenes
# `evaluate_model` runs the jitted `plan` (encoder, Chain, Flow with `ddim_steps` DDIM steps,
# scorer, argmax) on test batches and scores each chosen trajectory with the PDM score.

# %%
result = ev.evaluate_model(config, graphdef, state, num_scenes=16, keep_examples=8, desc="plan")
summary, examples = result.summary, result.examples
print(" ".join(f"{k} {v:.3f}" for k, v in summary.items() if k != "num_scenes"),
      f"over {summary['num_scenes']} test scenes")  # fmt: skip

fig, axes = plt.subplots(2, 4, figsize=(15, 10))
for ax, ex in zip(axes.reshape(-1), examples):
    same = np.allclose(ex["candidates"], ex["proposals"])
    viz.draw_scene(ax, ex["scene"], proposals=ex["proposals"],
                   candidates=None if same else ex["candidates"], chosen=ex["chosen"],
                   extent=(-15.0, 60.0, -30.0, 30.0))  # fmt: skip
    ax.set_xlabel(f"PDMS {ex['pdms']:.2f}", fontsize=10)
axes[0, 0].legend(loc="lower right", fontsize=7)
plt.tight_layout()
plt.show()

# %% [markdown]
# Without the checkpoint the model has trained for 30 steps, so expect a poor planner: the
# Chain's fan (grey) already spreads around the ego lane, but the scorer has seen too few PDM
# targets to pick the right mode, and the chosen plan (red) often leaves the road or stops
# short. With the quickstart checkpoint the same cells show the trained model, with the
# Flow's refined candidates in cyan.
#
# ## 3. Where the chosen plans lose points
# Mean sub-scores of the chosen trajectories over the test scenes, next to the
# constant-velocity baseline (keep speed and heading for 4 s).

# %%
baseline = ev.evaluate_constant_velocity(config, 16).summary
names = ("nc", "dac", "ttc", "ep", "comfort", "pdms")
x = np.arange(len(names))
fig, ax = plt.subplots(figsize=(7, 3))
ax.bar(x - 0.2, [summary[n] for n in names], width=0.4, label="this model")
ax.bar(x + 0.2, [baseline[n] for n in names], width=0.4, label="constant velocity")
ax.set_xticks(x, [viz.SUBSCORE_LABELS[n] for n in names])
ax.set_ylim(0, 1.05)
ax.legend(fontsize=8)
ax.set_title(f"mean over {summary['num_scenes']} test scenes", fontsize=9)
plt.tight_layout()
plt.show()

# %% [markdown]
# The temporary run folder (data set and checkpoints of the tiny model) is removed at the end.

# %%
if found is None:
    shutil.rmtree(folder, ignore_errors=True)
