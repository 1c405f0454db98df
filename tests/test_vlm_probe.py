"""`probe_vlm_states` and `cfjax-evaluate --vlm-states`: the evaluation probes that ask
whether a VLM-reading planner uses its own scene's VLM states."""

from __future__ import annotations

import numpy as np
import pytest

from cfjax.experiments import evaluate as E
from cfjax.training.evaluate import probe_vlm_states


def _batches(sizes=(3, 3, 2), length=5, dim=4):
    out, scene = [], 0
    for m in sizes:
        ids = np.arange(scene, scene + m)
        hidden = np.broadcast_to(ids[:, None, None], (m, length, dim)).astype(np.float32)
        out.append({"scene_id": ids, "vlm_hidden": hidden,
                    "vlm_mask": np.arange(length)[None] < (ids[:, None] % length + 1),
                    "vlm_length": (ids % length + 1).astype(np.int32)})  # fmt: skip
        scene += m
    return out


@pytest.mark.parametrize("seed", [0, 1, 7])
def test_shuffled_gives_every_scene_another_scenes_states_and_keeps_the_rest(seed):
    batches = _batches()
    out = probe_vlm_states(batches, "shuffled", seed)
    assert [len(b["scene_id"]) for b in out] == [3, 3, 2]
    owner = np.concatenate([b["vlm_hidden"][:, 0, 0] for b in out]).astype(int)
    ids = np.concatenate([b["scene_id"] for b in out])
    assert np.all(owner != ids)  # no scene keeps its own
    np.testing.assert_array_equal(np.sort(owner), ids)  # each scene's states used once
    for b in out:  # the three fields move together, the other fields not at all
        src = b["vlm_hidden"][:, 0, 0].astype(int)
        np.testing.assert_array_equal(b["vlm_length"], src % 5 + 1)
        np.testing.assert_array_equal(b["vlm_mask"].sum(-1), src % 5 + 1)
    np.testing.assert_array_equal(ids, np.arange(8))
    again = probe_vlm_states(batches, "shuffled", seed)
    np.testing.assert_array_equal(np.concatenate([b["vlm_hidden"] for b in again]),
                                  np.concatenate([b["vlm_hidden"] for b in out]))  # fmt: skip


def test_withheld_and_own():
    batches = _batches()
    for b in probe_vlm_states(batches, "withheld"):
        assert not b["vlm_hidden"].any() and not b["vlm_mask"].any()
        assert not b["vlm_length"].any() and b["scene_id"].any()
    assert probe_vlm_states(batches, "own") is batches
    with pytest.raises(ValueError, match="--vlm-states"):
        probe_vlm_states(batches, "random")


def test_cli_refuses_an_unknown_probe_in_one_line(tmp_path, capsys):
    assert E.main([str(tmp_path), "--vlm-states", "random"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--vlm-states" in err[0] and "shuffled" in err[0], err
