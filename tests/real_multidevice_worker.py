"""Both real ChainFlow stages on one mesh, in a fresh process (test_real_multidevice.py).

    real_multidevice_worker.py DATA WORKDIR {one,eight}

The process has 8 fake CPU devices (XLA_FLAGS from the test); "one" trains on a mesh of the
first device only, "eight" on the (data 4, fsdp 2) mesh, through `real_chainflow`'s
`train_both_stages` (`loop.run_stage` on the library's stage specs; stage II from stage I).
Writes WORKDIR/stage{1,2}.npz: the trainable parameters, their key paths, the per-step
metrics and how many frozen and trainable parameters are split over the fsdp axis.
"""

from __future__ import annotations

import pathlib
import sys

import jax
import numpy as np
import real_chainflow as R

from cfjax.training import sharding as shd


def fsdp_split(tree) -> int:
    """How many leaves of `tree` are split over the fsdp mesh axis."""
    return sum("fsdp" in str(x.sharding.spec) for x in jax.tree.leaves(tree))


data, workdir, which = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2]), sys.argv[3]
assert jax.device_count() == 8, jax.devices()
mesh = shd.make_mesh(devices=jax.devices()[:1]) if which == "one" else shd.make_mesh(fsdp=2)
manifest = R.read_manifest(data)
config = R.run_config(data, workdir, stage1=2, stage2=2)
results = R.train_both_stages(config, manifest, workdir, mesh=mesh)
for stage, result in enumerate(results, start=1):
    log = R.metrics_log(workdir / f"stage{stage}")
    names = sorted(k for k in log[0] if k not in ("step", "samples_per_second"))
    np.savez(
        workdir / f"stage{stage}.npz",
        paths=np.array(R.leaf_paths(result.params)),
        metric_names=np.array(names),
        metrics=np.array([[row[k] for k in names] for row in log]),
        frozen_fsdp_split=np.array(fsdp_split(result.frozen)),
        trainable_fsdp_split=np.array(fsdp_split(result.params)),
        **{f"p{i}": np.asarray(x) for i, x in enumerate(R.host_leaves(result.params))},
    )
print("DONE", flush=True)
