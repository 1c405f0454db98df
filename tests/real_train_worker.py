"""Real ChainFlow stage-I training in a fresh process (SIGKILL / resume and 2-process tests).

    real_train_worker.py DATA WORKDIR STEPS [--pause S] [--halves N]
        [--distributed PORT PROCESS_ID NUM_PROCESSES]

Trains stage I of the tiny model of `real_chainflow` with `loop.run_stage` in WORKDIR (the
library's spec: real objective, online PDM targets; no validation, to save a compilation).
--pause sleeps before every batch (so a test can kill it mid-run); --halves N feeds the
global batch as N per-process shards concatenated (the 1-process reference of an N-process
run). Prints
"RESUMED" when it restores a checkpoint and writes WORKDIR/final.npz (final{process}.npz
under --distributed): losses per step, the final trainable parameters gathered from every
process, and their key paths.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import time

import jax

parser = argparse.ArgumentParser()
parser.add_argument("data")
parser.add_argument("workdir")
parser.add_argument("steps", type=int)
parser.add_argument("--pause", type=float, default=0.0)
parser.add_argument("--halves", type=int, default=1)
parser.add_argument("--distributed", type=int, nargs=3, default=None)
args = parser.parse_args()

if args.distributed:
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    from cfjax.training import sharding as shd

    port, pid, nproc = args.distributed
    assert shd.maybe_initialize_distributed(
        True, coordinator_address=f"127.0.0.1:{port}", num_processes=nproc, process_id=pid
    )

import numpy as np  # noqa: E402
import real_chainflow as R  # noqa: E402
from jax.experimental import multihost_utils  # noqa: E402

from cfjax.training import loop  # noqa: E402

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
params = jax.tree.map(
    lambda x: np.asarray(multihost_utils.process_allgather(x, tiled=True)), result.params
)
losses = [row["loss"] for row in R.metrics_log(workdir / "stage1")]
if jax.process_index() == 0 or args.distributed:
    name = f"final{jax.process_index()}.npz" if args.distributed else "final.npz"
    np.savez(
        workdir / name,
        losses=np.array(losses),
        paths=np.array(R.leaf_paths(result.params)),
        **{f"p{i}": leaf for i, leaf in enumerate(jax.tree.leaves(params))},
    )
print("DONE", result.metrics, flush=True)
if args.distributed:
    jax.distributed.shutdown()
