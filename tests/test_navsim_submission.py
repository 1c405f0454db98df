"""navsim_bridge/compare_scores.py: navsim's per-token CSV against cfjax's per-token scores.

Navsim-free (cfjax venv). The navsim side is the fixture's
submission_check/navsim_pdm_score_from_submission.csv (navsim's own scorer's output); the
"cfjax" side is built from the same scenes' entries of navsim_scores.npz, so the unchanged
copy must match and every perturbation must be listed. make_submission.py needs navsim: its
tests are navsim_bridge/test_make_submission.py, run by hand in the navsim env.
"""

from __future__ import annotations

import csv
import re
import subprocess
import sys

import numpy as np
import pytest
from conftest import FIXTURES, REPO

ROOT = FIXTURES / "navsim_bridge"
CSV = ROOT / "submission_check" / "navsim_pdm_score_from_submission.csv"
SCRIPT = REPO / "navsim_bridge" / "compare_scores.py"
FIELDS = ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
          "time_to_collision_within_bound", "ego_progress", "comfort", "score")  # fmt: skip
SUMMARY = re.compile(r"^compare_scores: (OK|FAIL): (\d+) navsim tokens, (\d+) cfjax tokens, "
                     r"(\d+) compared; (\d+) mismatches in (\d+) tokens .*, (\d+) missing, "
                     r"(\d+) extra, (\d+) invalid; ")  # fmt: skip


@pytest.fixture(scope="module")
def scores():
    """The cfjax-scores arrays for the CSV's tokens, from navsim_scores.npz."""
    if not CSV.exists() or not (ROOT / "navsim_scores.npz").exists():
        pytest.skip(f"fixture {ROOT} not available")
    with np.load(ROOT / "submission_check" / "predictions.npz", allow_pickle=False) as z:
        submitted = dict(zip(z["token"].tolist(), z["candidate_name"].tolist()))
    with np.load(ROOT / "navsim_scores.npz", allow_pickle=False) as z:
        rows = {t: i for i, t in enumerate(z["token"].tolist())}
        cols = {c: j for j, c in enumerate(z["candidate_name"].tolist())}
        tokens = list(submitted)
        at = ([rows[t] for t in tokens], [cols[submitted[t]] for t in tokens])
        arrays = {f: z[f][at] for f in FIELDS}
    return {"token": np.array(tokens), **arrays}


def run(tmp_path, arrays, *extra, csv_path=CSV):
    path = tmp_path / "cfjax_scores.npz"
    np.savez(path, **arrays)
    r = subprocess.run([sys.executable, str(SCRIPT), str(csv_path), str(path), *extra],
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    lines = r.stdout.strip().splitlines()
    return r.returncode, lines, r.stderr


def summary(lines):
    m = SUMMARY.match(lines[-1])
    assert m, lines
    return m.groups()


def test_navsim_csv_matches_navsim_scores(tmp_path, scores):
    rc, lines, err = run(tmp_path, scores)
    assert rc == 0, (lines, err)
    assert len(lines) == 1, lines  # nothing listed, just the summary
    assert summary(lines) == ("OK", "6", "6", "6", "0", "0", "0", "0", "0")
    assert "max |dPDMS| 0.0e+00" in lines[-1] and "navsim average row 0.443617" in lines[-1]


def test_perturbed_scores_are_listed_with_both_values(tmp_path, scores):
    arrays = {k: v.copy() for k, v in scores.items()}
    t_ep, t_dac = str(arrays["token"][0]), str(arrays["token"][3])
    arrays["ego_progress"][0] += 1e-3
    arrays["score"][0] += 1e-7  # within the default tolerance: not listed
    arrays["drivable_area_compliance"][3] = 1 - arrays["drivable_area_compliance"][3]
    rc, lines, _ = run(tmp_path, arrays)
    assert rc == 1
    listed = [ln for ln in lines if ln.startswith("MISMATCH")]
    assert len(listed) == 2, lines
    ep = [ln for ln in listed if t_ep in ln]
    assert len(ep) == 1 and " ego_progress " in ep[0]
    assert f"navsim={float(scores['ego_progress'][0])!r}" in ep[0]
    assert f"cfjax={float(arrays['ego_progress'][0])!r}" in ep[0]
    dac = [ln for ln in listed if t_dac in ln]
    assert len(dac) == 1 and "drivable_area_compliance navsim=0.0 cfjax=1.0" in dac[0]
    assert summary(lines)[:6] == ("FAIL", "6", "6", "6", "2", "2")
    # a tighter tolerance lists the PDMS difference too
    rc, lines, _ = run(tmp_path, arrays, "--tol", "1e-9")
    assert rc == 1 and sum(ln.startswith("MISMATCH") and " score " in ln for ln in lines) == 1


def test_missing_and_extra_tokens_are_listed(tmp_path, scores):
    keep = np.arange(1, 6)  # drop the first token
    arrays = {k: v[keep] for k, v in scores.items()}
    arrays["token"] = np.concatenate([arrays["token"], ["0123456789abcdef"]])
    arrays = {k: (v if k == "token" else np.concatenate([v, v[:1]])) for k, v in arrays.items()}
    rc, lines, _ = run(tmp_path, arrays)
    assert rc == 1
    gone = str(scores["token"][0])
    assert [ln for ln in lines if ln.startswith("MISSING")] == [
        f"MISSING  {gone}: in the navsim CSV, not in the cfjax scores"
    ]
    assert [ln for ln in lines if ln.startswith("EXTRA")] == [
        "EXTRA    0123456789abcdef: in the cfjax scores, not in the navsim CSV"
    ]
    assert summary(lines) == ("FAIL", "6", "6", "5", "0", "0", "1", "1", "0")


def test_invalid_navsim_rows_and_bad_inputs(tmp_path, scores):
    with open(CSV, newline="") as fh:
        rows = list(csv.reader(fh))
    rows[2][2] = "False"  # navsim failed this token
    bad_csv = tmp_path / "navsim.csv"
    with open(bad_csv, "w", newline="") as fh:
        csv.writer(fh).writerows(rows)
    rc, lines, _ = run(tmp_path, scores, csv_path=bad_csv)
    assert rc == 1 and f"INVALID  {rows[2][1]}: navsim marked it valid=False" in lines[0]
    assert summary(lines)[-1] == "1"
    no_field = {k: v for k, v in scores.items() if k != "comfort"}
    rc, lines, err = run(tmp_path, no_field)
    assert rc == 2 and "no array ['comfort']" in err and "PDMResults names" in err
    dup = {k: np.concatenate([v, v[:1]]) for k, v in scores.items()}
    rc, lines, err = run(tmp_path, dup)
    assert rc == 2 and f"duplicate tokens ['{scores['token'][0]}']" in err


def test_cfjax_evaluate_short_names_and_failed_tokens(tmp_path, scores):
    """cfjax.navsim.evaluate's cfjax_scores.npz: short names, failed tokens not in `token`."""
    short = {"no_at_fault_collisions": "nc", "drivable_area_compliance": "dac",
             "driving_direction_compliance": "ddc", "time_to_collision_within_bound": "ttc",
             "ego_progress": "ep", "comfort": "comfort", "score": "pdms"}  # fmt: skip
    arrays = {short[k]: v[1:] for k, v in scores.items() if k != "token"}
    arrays["token"] = scores["token"][1:]
    arrays["failed_token"] = scores["token"][:1]
    rc, lines, _ = run(tmp_path, arrays)
    assert rc == 1 and lines[0].startswith("note: cfjax_scores.npz names no_at_fault_collisions")
    gone = str(scores["token"][0])
    assert f"MISSING  {gone}: in the navsim CSV, not in the cfjax scores (failed in cfjax's " \
           "evaluation)" in lines  # fmt: skip
    assert summary(lines) == ("FAIL", "6", "5", "5", "0", "0", "1", "0", "0")
