"""Both real ChainFlow stages on one mesh, in a fresh process (test_real_multidevice.py).

    real_multidevice_worker.py DATA WORKDIR {one,eight}

The process has 8 fake CPU devices (XLA_FLAGS from the test); "one" trains on a mesh of the
first device only, "eight" on the (data 4, fsdp 2) mesh, through `real_chainflow`'s
`train_both_stages` (`loop.run_stage` on the library's stage specs; stage II from stage I).
Writes WORKDIR/stage{1,2}.npz: the trainable parameters, their key paths, the per-step
metrics, how many frozen and trainable parameters are split over the fsdp axis and the
validation PDMS (NaN where the stage did not validate).

Only the 8-device run validates stage II (`plan` on fsdp-split parameters): the test compares
the training of the two runs, not their validation, and a 1-device validation is what every
other training test runs; skipping it saves the "one" process its `plan` and PDM-score
compilations.

Checkpoints are written with orbax's single-replica writes rather than its replica-parallel
ones (`use_replica_parallel=False`): replica-parallel writes slice every replicated array on
every device, one small jit(slice) compilation per parameter shape and device (measured:
1,192 in the 8-device process, 880 of them at stage I's one save; a save with this option
compiles none). This test never reads its checkpoints back; the 2-process CLI run of
test_real_training.py saves with orbax's default and restores what it wrote.
"""

from __future__ import annotations

import pathlib
import sys

import jax
import numpy as np
import orbax.checkpoint as ocp
import real_chainflow as R

from cfjax.training import sharding as shd


def fsdp_split(tree) -> int:
    """How many leaves of `tree` are split over the fsdp mesh axis."""
    return sum("fsdp" in str(x.sharding.spec) for x in jax.tree.leaves(tree))


data, workdir, which = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2]), sys.argv[3]
assert jax.device_count() == 8, jax.devices()
handler = ocp.type_handlers.ArrayHandler(use_replica_parallel=False)
ocp.type_handlers.register_type_handler(jax.Array, handler, override=True)
mesh = shd.make_mesh(devices=jax.devices()[:1]) if which == "one" else shd.make_mesh(fsdp=2)
manifest = R.read_manifest(data)
config = R.run_config(data, workdir, stage1=2, stage2=2)
results = R.train_both_stages(config, manifest, workdir, mesh=mesh, validate=which == "eight")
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
        val_pdms=np.array(result.metrics.get("val_pdms", np.nan)),
        **{f"p{i}": np.asarray(x) for i, x in enumerate(R.host_leaves(result.params))},
    )
print("DONE", flush=True)
