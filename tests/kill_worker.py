"""Runs the toy stage in a fresh process (for the SIGKILL / resume test).

argv: workdir total_steps [sleep_per_step]. Prints "STEP n" after each checkpoint so the
test knows when to kill it, and writes final parameters to workdir/final.npz.
"""

from __future__ import annotations

import pathlib
import sys
import time

import jax
import numpy as np
from toy_model import toy_stage

from cfjax.training import loop

workdir = pathlib.Path(sys.argv[1])
total = int(sys.argv[2])
pause = float(sys.argv[3]) if len(sys.argv) > 3 else 0.0
spec = toy_stage(total_steps=total, checkpoint_every=5)
inner = spec.make_data


class SlowData:
    def __init__(self):
        self.it = inner()

    def __next__(self):
        time.sleep(pause)
        return next(self.it)

    def get_state(self):
        return self.it.get_state()

    def set_state(self, s):
        print(f"RESUMED {s}", flush=True)
        self.it.set_state(s)


spec.make_data = SlowData
result = loop.run_stage(spec, workdir)
leaves = jax.tree.leaves(jax.device_get(result.params))
np.savez(workdir / "final.npz", *[np.asarray(x) for x in leaves])
print("DONE", flush=True)
