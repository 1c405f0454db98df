"""Cross-check navsim's per-token CSV against cfjax's per-token scores (no navsim needed).

    python navsim_bridge/compare_scores.py NAVSIM.csv CFJAX_SCORES.npz [--tol 1e-6]

NAVSIM.csv: the CSV of navsim's `run_pdm_score_from_submission.py` (or `run_pdm_score.py`):
a `token` and a `valid` column, navsim's `PDMResults` fields, and an `average` row.
CFJAX_SCORES.npz (`np.savez`, loads with allow_pickle=False): `token` (N,) str and one (N,)
float array per field, named as navsim's PDMResults fields:

    no_at_fault_collisions  drivable_area_compliance  driving_direction_compliance
    time_to_collision_within_bound  ego_progress  comfort  score

or, where a navsim name is absent, by cfjax's short name (nc, dac, ddc, ttc, ep, comfort,
pdms: what `python -m cfjax.navsim.evaluate` writes; a note line says so). Optional
`failed_token` / `skipped_token` arrays (evaluate's) explain MISSING tokens.

Every difference is listed, one line each:
    MISMATCH <token> <field> navsim=<v> cfjax=<v> |diff|=<d>   (|diff| > --tol, or one NaN)
    MISSING  <token>: in the navsim CSV, not in the cfjax scores
    EXTRA    <token>: in the cfjax scores, not in the navsim CSV
    INVALID  <token>: navsim marked it valid=False (it failed there)
and the last line is one summary:
    compare_scores: OK|FAIL: N navsim tokens, M cfjax tokens, C compared; X mismatches in Y
    tokens (per field ...), Z missing, W extra, V invalid; max |dEP| e, max |dPDMS| s (tol t);
    mean PDMS navsim a / cfjax b
Exit status 0 when nothing is listed, 1 when something is, 2 when an input cannot be read.
Runs with numpy 1.23 (navsim env) and numpy 2 (cfjax env).
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from collections import Counter
from pathlib import Path

import numpy as np

FIELDS = ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
          "time_to_collision_within_bound", "ego_progress", "comfort", "score")  # fmt: skip
SHORT = {"no_at_fault_collisions": "NC", "drivable_area_compliance": "DAC",
         "driving_direction_compliance": "DDC", "time_to_collision_within_bound": "TTC",
         "ego_progress": "EP", "comfort": "C", "score": "PDMS"}  # fmt: skip

# cfjax.navsim.evaluate's short names (cfjax PDMResult fields), read when the navsim name is
# absent.
ALIAS = {"no_at_fault_collisions": "nc", "drivable_area_compliance": "dac",
         "driving_direction_compliance": "ddc", "time_to_collision_within_bound": "ttc",
         "ego_progress": "ep", "comfort": "comfort", "score": "pdms"}  # fmt: skip


class InputError(ValueError):
    pass


def _float(text: str, where: str) -> float:
    try:
        return float(text)
    except (TypeError, ValueError) as e:
        raise InputError(f"{where}: not a number: {text!r}") from e


def read_csv(path: Path, fields) -> tuple[dict[str, dict], list[str], dict | None]:
    """({token: {field: value}}, invalid tokens, the average row or None)."""
    try:
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as e:
        raise InputError(f"{path}: {e}") from e
    if not rows or "token" not in rows[0]:
        raise InputError(f"{path}: no 'token' column (not a navsim score CSV)")
    absent = [f for f in fields if f not in rows[0]]
    if absent:
        raise InputError(f"{path}: no column {absent} (has {sorted(rows[0])})")
    scores, invalid, average = {}, [], None
    dup = [t for t, c in Counter(r["token"] for r in rows).items() if c > 1]
    if dup:
        raise InputError(f"{path}: duplicate token rows {sorted(dup)[:20]}")
    for i, r in enumerate(rows):
        t = r["token"]
        if t == "average":
            average = r
            continue
        if r.get("valid", "True") != "True":
            invalid.append(t)
        scores[t] = {f: _float(r[f] or "nan", f"{path}: row {i} ({t}) {f}") for f in fields}
    return scores, invalid, average


def read_npz(path: Path, fields) -> tuple[dict[str, dict], list[str], dict[str, str]]:
    """({token: {field: value}}, fields read under their cfjax short name, {token: why} of
    the `failed_token` / `skipped_token` arrays cfjax.navsim.evaluate writes)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: not a readable npz ({e})") from e
    if "token" not in arrays:
        raise InputError(f"{path}: no 'token' array (has {sorted(arrays)})")
    tokens = [str(t) for t in np.asarray(arrays["token"]).reshape(-1)]
    aliased = [f for f in fields if f not in arrays and ALIAS[f] in arrays]
    for f in aliased:  # cfjax.navsim.evaluate's short names
        arrays[f] = arrays[ALIAS[f]]
    absent = [f for f in fields if f not in arrays]
    if absent:
        raise InputError(f"{path}: no array {absent} (has {sorted(arrays)}); the fields are "
                         f"navsim's PDMResults names: {', '.join(FIELDS)}")  # fmt: skip
    for f in fields:
        if np.shape(arrays[f]) != (len(tokens),):
            raise InputError(f"{path}: {f} has shape {np.shape(arrays[f])}, wanted "
                             f"({len(tokens)},) like token")  # fmt: skip
    dup = [t for t, c in Counter(tokens).items() if c > 1]
    if dup:
        raise InputError(f"{path}: duplicate tokens {sorted(dup)[:20]}")
    scores = {t: {f: float(arrays[f][i]) for f in fields} for i, t in enumerate(tokens)}
    not_scored = {}
    for name, why in (("failed_token", "failed in cfjax's evaluation"),
                      ("skipped_token", "skipped by cfjax's evaluation")):  # fmt: skip
        for t in np.asarray(arrays.get(name, [])).reshape(-1):
            not_scored[str(t)] = why
    return scores, aliased, not_scored


def compare(csv_path: Path, npz_path: Path, tol: float = 1e-6, fields=FIELDS,
            out=sys.stdout) -> int:  # fmt: skip
    """List every difference; print the summary line; 0 if none, 1 otherwise."""
    navsim, invalid, average = read_csv(csv_path, fields)
    cfjax, aliased, not_scored = read_npz(npz_path, fields)
    if aliased:
        print("note: " + npz_path.name + " names " + ", ".join(
            f"{f} {ALIAS[f]!r}" for f in aliased) + " (cfjax.navsim.evaluate's short names)",
            file=out)  # fmt: skip
    missing = [t for t in navsim if t not in cfjax]
    extra = [t for t in cfjax if t not in navsim]
    common = [t for t in navsim if t in cfjax]
    per_field = Counter()
    worst = dict.fromkeys(fields, 0.0)
    bad_tokens = set()
    for t in common:
        for f in fields:
            a, b = navsim[t][f], cfjax[t][f]
            if math.isnan(a) and math.isnan(b):
                continue
            d = abs(a - b)
            if math.isnan(d) or d > tol:
                per_field[f] += 1
                bad_tokens.add(t)
                print(f"MISMATCH {t} {f} navsim={a!r} cfjax={b!r} |diff|={d:.3g}", file=out)
            if not math.isnan(d):
                worst[f] = max(worst[f], d)
    for t in missing:
        why = f" ({not_scored[t]})" if t in not_scored else ""
        print(f"MISSING  {t}: in the navsim CSV, not in the cfjax scores{why}", file=out)
    for t in extra:
        print(f"EXTRA    {t}: in the cfjax scores, not in the navsim CSV", file=out)
    for t in invalid:
        print(f"INVALID  {t}: navsim marked it valid=False (it failed there)", file=out)
    n_mis = sum(per_field.values())
    ok = not (n_mis or missing or extra or invalid)

    def mean(scores, toks):
        vals = [scores[t]["score"] for t in toks if not math.isnan(scores[t]["score"])]
        return f"{sum(vals) / len(vals):.6f}" if vals else "-"

    avg = ""
    if "score" in fields:
        nav_avg = f", navsim average row {float(average['score']):.6f}" if average else ""
        avg = (f"; mean PDMS over the compared tokens navsim {mean(navsim, common)} / cfjax "
               f"{mean(cfjax, common)}{nav_avg}")  # fmt: skip
    fields_txt = ", ".join(f"{SHORT.get(f, f)} {per_field[f]}" for f in fields)
    ep = f"max |dEP| {worst['ego_progress']:.1e}, " if "ego_progress" in worst else ""
    pdms = f"max |dPDMS| {worst['score']:.1e} " if "score" in worst else ""
    print(f"compare_scores: {'OK' if ok else 'FAIL'}: {len(navsim)} navsim tokens, {len(cfjax)} "
          f"cfjax tokens, {len(common)} compared; {n_mis} mismatches in {len(bad_tokens)} tokens "
          f"({fields_txt}), {len(missing)} missing, {len(extra)} extra, {len(invalid)} invalid; "
          f"{ep}{pdms}(tol {tol:g}){avg}", file=out)  # fmt: skip
    return 0 if ok else 1


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("csv", type=Path, help="navsim's per-token score CSV")
    p.add_argument("cfjax_scores", type=Path, help="cfjax per-token scores npz")
    p.add_argument(
        "--tol",
        type=float,
        default=1e-6,
        help="largest |navsim - cfjax| that still agrees (default 1e-6)",
    )
    p.add_argument(
        "--fields",
        nargs="+",
        default=list(FIELDS),
        choices=FIELDS,
        help="compare only these fields",
    )
    args = p.parse_args(argv)
    try:
        return compare(args.csv, args.cfjax_scores, args.tol, tuple(args.fields))
    except InputError as e:
        print(f"compare_scores: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
