"""The real ChainFlow-VLA, both stages, on 1 device and on a (data 4, fsdp 2) mesh of 8 fake
CPU devices: losses, every loss term and the updated parameters agree to float tolerance.

Stage I trains the encoder's LoRA weights, the Chain and the scorer with online PDM targets
(the ViT is frozen, and its patch embedding is split over fsdp); stage II starts from stage I
(`pipeline.stage_two_init`) and trains everything with the Flow. Both go through
`loop.run_stage` on the library's stage specs for the tiny model and world of
`real_chainflow.py`, in two worker processes run side by side (one per mesh; 2 cores).
Like the other real-model tests, the workers compile at XLA backend optimisation level 0
(both meshes alike) to halve the compile time; only the 8-device run validates stage II,
and the workers write checkpoints without orbax's per-device replica slicing (why: the
worker's docstring).
The workers get their 8 fake devices from their own XLA_FLAGS, so this test needs no
8-device pytest process: it runs in the main `pytest -q` (beside other tests under xdist)
rather than in `make test`'s `-m multidevice` process, which holds the in-process mesh tests.
It subsumes the toy-model 8-device test (formerly test_multidevice_training.py): same
losses and parameters to float tolerance, and a parameter really split over fsdp (here a
frozen one in stage I and a trainable one in stage II).
"""

from __future__ import annotations

import os
import pathlib
import sys

import numpy as np
import procs
import pytest
import real_chainflow as R

pytestmark = pytest.mark.slow
HERE = pathlib.Path(__file__).parent


def _worker(workers: procs.Workers, tmp_path: pathlib.Path, which: str) -> procs.Worker:
    env = dict(
        os.environ,
        JAX_PLATFORMS="cpu",
        PYTHONPATH=str(HERE),
        XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=8 "
        f"{procs.O0_XLA_FLAGS}".strip(),
    )
    cmd = [sys.executable, str(HERE / "real_multidevice_worker.py"), str(tmp_path / "data")]
    return workers.start(f"{which}-device-mesh worker", cmd + [str(tmp_path / which), which], env)


def test_real_chainflow_eight_devices_equal_one_device(tmp_path):
    R.make_dataset(tmp_path / "data")
    with procs.Workers() as workers:
        started = [_worker(workers, tmp_path, which) for which in ("one", "eight")]
        for w in started:
            # Generous: two workers compile side by side on a possibly busy machine.
            workers.finish(w, timeout=1800)
    config = R.run_config(tmp_path / "data", tmp_path / "one", stage1=2, stage2=2)
    for stage in (1, 2):
        one = np.load(tmp_path / "one" / f"stage{stage}.npz")
        eight = np.load(tmp_path / "eight" / f"stage{stage}.npz")
        assert list(one["metric_names"]) == list(eight["metric_names"])
        assert {"loss", "traj", "scorer", "grad_norm"} <= set(one["metric_names"])
        if stage == 2:
            assert {"diffusion", "refined_traj"} <= set(one["metric_names"])
        assert one["metrics"].shape[0] == 2
        # Measured: every metric (loss, its terms, grad norm) of both steps agrees to 3.0e-7
        # relative (stage I: 1.9e-7); rtol leaves a 30x margin.
        np.testing.assert_allclose(eight["metrics"], one["metrics"], rtol=1e-5)
        paths = [str(p) for p in one["paths"]]
        n = len(paths)
        # Measured: parameters (values up to ~1) to 5.2e-7 absolute apart from the query / key
        # biases (1.0e-4, see `real_chainflow.shift_invariant`); atol leaves a 20x margin.
        R.assert_params_close(
            [eight[f"p{j}"] for j in range(n)], [one[f"p{j}"] for j in range(n)], paths,
            rtol=1e-5, atol=1e-5, lr_sum=R.lr_sum(config, 2),
        )  # fmt: skip
    # The patch embedding (2**14 weights) really is split over fsdp: frozen in stage I,
    # trained (with its AdamW state) in stage II.
    eight = [np.load(tmp_path / "eight" / f"stage{s}.npz") for s in (1, 2)]
    one = [np.load(tmp_path / "one" / f"stage{s}.npz") for s in (1, 2)]
    assert int(eight[0]["frozen_fsdp_split"]) >= 1
    assert int(eight[1]["trainable_fsdp_split"]) >= 1
    for z in one:
        assert int(z["frozen_fsdp_split"]) == int(z["trainable_fsdp_split"]) == 0
    # Only the 8-device run validates (stage II, `plan` on fsdp-split parameters; see
    # real_multidevice_worker.py): a PDMS came back.
    assert 0.0 <= float(eight[1]["val_pdms"]) <= 1.0
    assert np.isnan(eight[0]["val_pdms"]) and all(np.isnan(z["val_pdms"]) for z in one)
