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
# If the `quickstart` run exists (`python -m experiments.train quickstart` writes
# `runs/quickstart`, both stages), this notebook loads its best checkpoint (stage II if there
# is one, else stage I). Otherwise it trains a tiny model right here, in a temporary
# folder, with the same code (`cfjax.training.chainflow.train_stages`): stage I only (the Chain
# and the scorer, with online PDM targets), for a few dozen steps, so that the notebook stays
# within the test-suite budget. Notebook 03 shows the Flow's refinement on its own.
#
# Then it plans on test scenes and draws the result next to the expert: expert green, the
# Chain's proposals grey, refined candidates cyan (with a Flow), the chosen trajectory red,
# with the chosen trajectory's PDM score.

# %%
import dataclasses
import json
import os
import pathlib
import shutil
import tempfile

import jax
import matplotlib.pyplot as plt
import numpy as np
from flax import nnx

from cfjax import viz
from cfjax.models import chainflow as cf
from cfjax.training import chainflow as tc
from cfjax.training import checkpoints as ck
from cfjax.training.config import DataConfig, EvalConfig, ModelConfig, RunConfig, TrainConfig
from experiments.configs import get_config

jax.config.update("jax_platforms", "cpu")

# %% [markdown]
# ## 1. Load the quickstart checkpoint, or train a tiny model

# %%
repo = pathlib.Path(cf.__file__).resolve().parents[2]  # the checkout holding cfjax/
# `make train` writes runs/main (stages under runs/main/vlm); the quickstart config writes
# runs/quickstart. Either one's newest stage is used, stage II first.
runs = [(repo / "runs" / "quickstart", repo / "runs" / "quickstart"),
        (repo / "runs" / "main", repo / "runs" / "main" / "vlm")]  # fmt: skip
found, config_root = [], None
for root, stages in runs:
    dirs = [stages / s / "checkpoints" for s in ("stage2", "stage1")]
    found = [d for d in dirs if d.is_dir() and ck.Checkpointer(d).steps()]
    if found and (root / "config.json").exists():
        config_root = root
        break

if found and config_root is not None:
    saved = json.loads((config_root / "config.json").read_text())

    def from_saved(cls, values):
        # fields added or dropped since the run was written fall back to their defaults
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in values.items() if k in names})

    parts = {"data": DataConfig, "model": ModelConfig, "train": TrainConfig, "eval": EvalConfig}
    config = from_saved(RunConfig, {k: v for k, v in saved.items() if k not in parts})
    config = dataclasses.replace(config, **{k: from_saved(c, saved[k]) for k, c in parts.items()})
    config = dataclasses.replace(
        config, data=dataclasses.replace(config.data, path=str(repo / config.data.path))
    )
    manifest = tc.ensure_dataset(config.data)
    model_cfg = tc.model_config(config.model, manifest)
    if found[0].parent.name == "stage1":
        model_cfg = dataclasses.replace(model_cfg, use_flow=False)
    abstract = nnx.eval_shape(lambda: cf.ChainFlow(model_cfg, rngs=nnx.Rngs(0)))
    graphdef, abstract_state = nnx.split(abstract)
    checkpointer = ck.Checkpointer(found[0])
    state = checkpointer.restore_params(None, abstract_state)
    checkpointer.close()
    print(f"loaded {found[0]} ({'with' if model_cfg.use_flow else 'without'} the Flow)")
else:
    folder = pathlib.Path(tempfile.mkdtemp(prefix="cfjax_nb04_"))
    # 30 steps; the test suite sets CFJAX_NOTEBOOK_STEPS to a few (it checks that this runs).
    steps = int(os.environ.get("CFJAX_NOTEBOOK_STEPS", 30))
    base = get_config("quickstart")
    config = dataclasses.replace(
        base,
        workdir=str(folder / "run"),
        data=dataclasses.replace(base.data, path=str(folder / "data"), synthetic=True,
                                 train_scenes=64, test_scenes=16),
        model=dataclasses.replace(base.model, use_flow=False),
        train=dataclasses.replace(base.train, stage1_steps=steps, stage2_steps=0, batch_size=8,
                                  base_lr=1e-3, log_every=10, checkpoint_every=1000),
        eval=dataclasses.replace(base.eval, num_scenes=16, batch_size=8),
    )  # fmt: skip
    manifest = tc.ensure_dataset(config.data)
    stage_one, _, model_cfg = tc.train_stages(config, folder / "run", manifest, None)
    graphdef = stage_one.graphdef
    state = nnx.merge_state(stage_one.params, stage_one.frozen)
    val = {k: round(v, 3) for k, v in stage_one.metrics.items() if k != "val_num_scenes"}
    print("trained stage I for", stage_one.step, "steps; validation:", val)

# %% [markdown]
# ## 2. Plan on test scenes
# `evaluate_model` runs the jitted `plan` (encoder, Chain, Flow with `ddim_steps` DDIM steps,
# scorer, argmax) on test batches and scores each chosen trajectory with the PDM score.

# %%
summary, examples = tc.evaluate_model(
    config, graphdef, state, num_scenes=16, keep_examples=8, desc="plan"
)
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
baseline = tc.evaluate_constant_velocity(config, 16)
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
if not found:
    shutil.rmtree(folder, ignore_errors=True)
