"""The stage loop: a non-finite loss stops the run and keeps the last good checkpoint.

SIGKILL then resume (bitwise equal to an uninterrupted run) is tested on the real model, in
fresh processes, by test_real_training.py; it subsumes the toy-model version that lived here.
"""

from __future__ import annotations

import pytest
from toy_model import toy_stage

from cfjax.training import checkpoints as ck
from cfjax.training import loop
from cfjax.training import state as st


def test_non_finite_loss_stops_and_keeps_last_checkpoint(tmp_path):
    spec = toy_stage(total_steps=20, checkpoint_every=5, poison_step=8)
    with pytest.raises(
        st.NonFiniteLossError, match=r"step 8: .*mse=nan.*newest checkpoint on disk is step 5"
    ):
        loop.run_stage(spec, tmp_path)
    assert ck.Checkpointer(tmp_path / "checkpoints").steps() == [5]
