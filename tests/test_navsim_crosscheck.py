"""`python -m cfjax.navsim.crosscheck`: cfjax's JAX PDM against navsim's own scores.

CI checks two scenes (holes and a MultiPolygon: rings grouped per map object) and that a
mismatch and an unreadable cache are reported and counted. The full fixture (43 scenes x 16
candidates) is the command's own run: `python -m cfjax.navsim.crosscheck <fixture>`.
"""

from __future__ import annotations

import io
import re
import shutil

import numpy as np
import pytest
from conftest import FIXTURES

from cfjax.navsim import crosscheck as C

ROOT = FIXTURES / "navsim_bridge"
SCENES = ("shared_038_junction_hole", "shared_036_merge_multipolygon")
LAST = re.compile(r"^navsim parity: (\d+)/(\d+) candidates exact \(max \|dEP\| (\S+), "
                  r"max \|dPDMS\| (\S+)\)$")  # fmt: skip


@pytest.fixture(scope="module")
def root():
    if not (ROOT / "navsim_scores.npz").exists():
        pytest.skip(f"fixture {ROOT} not available")
    return ROOT


def _run(args: C.Args) -> tuple[dict, list[str]]:
    buf = io.StringIO()
    result = C.crosscheck(args, out=buf)
    return result, buf.getvalue().splitlines()


def _subset(src, dst, scenes, change=None):
    """A folder in the fixture's layout with only `scenes`; change(arrays) edits the scores."""
    with np.load(src / "navsim_scores.npz", allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    rows = [list(arrays["scene_name"]).index(s) for s in scenes]
    s = len(arrays["token"])
    arrays = {k: v[rows] if v.shape[:1] == (s,) else v for k, v in arrays.items()}
    if change:
        change(arrays)
    (dst / "metric_cache").mkdir(parents=True)
    for t in arrays["token"]:
        shutil.copy(src / "metric_cache" / f"{t}.npz", dst / "metric_cache" / f"{t}.npz")
    np.savez(dst / "navsim_scores.npz", **arrays)
    return arrays


def test_holes_and_multipolygon_scenes_are_exact_then_a_mismatch_is_listed(root, tmp_path):
    result, lines = _run(C.Args(root, only=SCENES, batch=2))
    m = LAST.match(lines[-1])
    assert m, lines[-1]
    assert (int(m[1]), int(m[2])) == (32, 32), "\n".join(lines)
    assert float(m[3]) <= 1e-7 and float(m[4]) <= 1e-7
    assert result["max_diff"]["dac"] == 0 and result["failed_tokens"] == []

    def flip(a):  # navsim says otherwise for one candidate: it must be found and listed
        a["drivable_area_compliance"][1, 4] = 1 - a["drivable_area_compliance"][1, 4]

    arrays = _subset(root, tmp_path / "d", SCENES, flip)
    result, lines = _run(C.Args(tmp_path / "d", batch=2))
    assert LAST.match(lines[-1])[1] == "31", "\n".join(lines)
    listed = [ln for ln in lines if arrays["token"][1] in ln and "dac" in ln]
    assert len(listed) == 1 and str(arrays["candidate_name"][4]) in listed[0]
    assert C.main([str(tmp_path / "d"), "--batch", "2", "--check-logs"]) == 1


def test_unreadable_caches_are_listed_and_counted(root, tmp_path):
    _subset(root, tmp_path, SCENES)
    (tmp_path / "metric_cache" / "3d681aeeab99f225.npz").unlink()
    np.savez(tmp_path / "metric_cache" / "101c8efa367382aa.npz", token="101c8efa367382aa")
    result, lines = _run(C.Args(tmp_path))
    assert result["failed_tokens"] == ["101c8efa367382aa", "3d681aeeab99f225"]
    assert sum("FAILED" in ln for ln in lines) == 2
    assert any("no such metric-cache file" in ln for ln in lines)
    assert any("'timestamp_us'" in ln for ln in lines)
    assert LAST.match(lines[-1]).group(1, 2) == ("0", "32")


def test_submission_csv_side_matches_the_score_table(root):
    sub = root / "submission_check"
    side = C.navsim_side(root, sub / "navsim_pdm_score_from_submission.csv",
                         sub / "predictions.npz")  # fmt: skip
    with np.load(root / "navsim_scores.npz", allow_pickle=False) as z:
        tokens, names = list(z["token"]), list(z["candidate_name"])
        with np.load(sub / "predictions.npz", allow_pickle=False) as p:
            assert side["tokens"] == list(p["token"])
            for n, (t, cand) in enumerate(zip(p["token"], p["candidate_name"])):
                i, j = tokens.index(t), names.index(cand)
                np.testing.assert_array_equal(side["poses"][n, 0], z["candidate_poses"][i, j])
                for key, field in C.SUBSCORES.items():
                    assert side["scores"][field][n, 0] == pytest.approx(z[key][i, j], abs=1e-12)
