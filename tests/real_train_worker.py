"""Real ChainFlow stage-I training in a fresh process (the SIGKILL / resume test and the
1-process reference of the 2-process CLI test).

    real_train_worker.py DATA WORKDIR STEPS [--pause S] [--halves N]

Trains stage I of the tiny model of `real_chainflow` with `loop.run_stage` in WORKDIR (the
library's spec: real objective, online PDM targets; no validation, to save a compilation).
--pause sleeps before every batch (so a test can kill it mid-run); --halves N feeds the
global batch as N per-process shards concatenated (the 1-process reference of an N-process
run). Prints "RESUMED" when it restores a checkpoint and writes WORKDIR/final.npz: losses per
step, the final trainable parameters and their key paths. (Multi-process runs go through the
real launcher, `python -m experiments.train`, instead.)
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import time

import jax
import numpy as np
import real_chainflow as R

from cfjax.training import loop

parser = argparse.ArgumentParser()
parser.add_argument("data")
parser.add_argument("workdir")
parser.add_argument("steps", type=int)
parser.add_argument("--pause", type=float, default=0.0)
parser.add_argument("--halves", type=int, default=1)
args = parser.parse_args()

data, workdir = pathlib.Path(args.data), pathlib.Path(args.workdir)
manifest = R.read_manifest(data)
config = R.run_config(data, workdir, stage1=args.steps, stage2=0)
spec = R.stage_spec(config, manifest, 1, validate=False)
inner = spec.make_data if args.halves == 1 else lambda: R.ConcatenatedShards(config, 1, args.halves)


class Data:
    """The stage's iterator, optionally slowed down; reports a restore."""

    def __init__(self):
        self.it = inner()

    def __next__(self):
        time.sleep(args.pause)
        return next(self.it)

    def get_state(self):
        return self.it.get_state()

    def set_state(self, state):
        print("RESUMED", flush=True)
        self.it.set_state(state)


result = loop.run_stage(dataclasses.replace(spec, make_data=Data), workdir / "stage1")
losses = [row["loss"] for row in R.metrics_log(workdir / "stage1")]
np.savez(
    workdir / "final.npz",
    losses=np.array(losses),
    paths=np.array(R.leaf_paths(result.params)),
    **{f"p{i}": np.asarray(leaf) for i, leaf in enumerate(jax.tree.leaves(result.params))},
)
print("DONE", result.metrics, flush=True)
