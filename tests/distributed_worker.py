"""One process of the 2-process jax.distributed test (started by test_distributed.py).

argv: port process_id num_processes out_path. Each process has 1 CPU device, feeds its half
of every global batch and writes the losses and final parameters it sees.
"""

from __future__ import annotations

import sys

import jax

jax.config.update("jax_cpu_collectives_implementation", "gloo")

from flax import nnx  # noqa: E402

port, pid, nproc, out = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
from cfjax.training import sharding as shd  # noqa: E402

assert shd.maybe_initialize_distributed(
    True, coordinator_address=f"127.0.0.1:{port}", num_processes=nproc, process_id=pid
)
import numpy as np  # noqa: E402
from jax.experimental import multihost_utils  # noqa: E402
from toy_model import Toy, toy_batch, toy_loss  # noqa: E402

from cfjax.training import optim  # noqa: E402
from cfjax.training import state as st  # noqa: E402

mesh = shd.make_mesh()
tx, _ = optim.make_optimizer(total_steps=10, global_batch=16, base_lr=1e-2)
graphdef, state, shardings = st.init_train_state(
    lambda rngs: Toy(rngs), nnx.Param, tx, mesh, seed=0, min_fsdp_size=64
)
step_fn = st.make_train_step(graphdef, tx, toy_loss, mesh, shardings)
losses = []
per = 16 // nproc
for i in range(3):
    full = toy_batch(i)
    local = {k: v[pid * per : (pid + 1) * per] for k, v in full.items()}
    state, m = step_fn(state, shd.shard_batch(local, mesh), jax.random.key(3))
    losses.append(float(m["loss"]))
params = jax.tree.map(
    lambda x: np.asarray(multihost_utils.process_allgather(x, tiled=True)), state.params
)
np.savez(
    out,
    losses=np.array(losses),
    **{f"p{i}": leaf for i, leaf in enumerate(jax.tree.leaves(params))},
)
jax.distributed.shutdown()
