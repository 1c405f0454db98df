"""Write a NAVSIM v1.1 submission pickle from cfjax's predictions.npz (runs in the navsim env).

    python navsim_bridge/make_submission.py predictions.npz --out submission.pkl \
        --split navtest [--metric-cache $NAVSIM_EXP_ROOT/metric_cache] \
        [--constant-velocity-fallback --logs $OPENSCENE_DATA_ROOT/navsim_logs/test] \
        --team-name "<a href=...>cfjax ChainFlow</a>" --authors ... --email ... \
        --institution ... --country ... [--score OUT_DIR]

Environment: the one `setup_env.sh` builds (numpy 1.23, navsim v1.1 and nuplan-devkit on the
path). The pickle references navsim's `Trajectory` and nuPlan's `TrajectorySampling` and holds
numpy-1 arrays, so it must be written here, not in cfjax's numpy-2 environment.

Input: one `predictions.npz` per seed (cfjax/navsim/predictions.py: `token` (N,) str, `poses`
(N, 8, 3) float, (x, y, heading) at 0.5 .. 4.0 s in the rear-axle frame at t = 0). Each becomes
one `{token: Trajectory}` dict of the submission's `predictions` list.

The split's exact token set comes from every source given, and the sources must agree:
- `--tokens FILE`: one token a line;
- `--metric-cache DIR`: the tokens of `DIR/metadata/*.csv`, what navsim's scorer iterates;
- `--split NAME`: the token list of navsim's own scene filter
  `navsim/planning/script/config/common/train_test_split/scene_filter/NAME.yaml` (navtest:
  12,146 tokens); a filter without a token list needs `--logs` (navsim's SceneLoader);
- `--logs DIR` alone: navsim's SceneLoader over the logs with the navtest/navtrain rule
  (4 history frames, 10 future frames, has_route).
With another source, `--logs` is only read for the constant-velocity fallback.

Checks, each naming the tokens: token strings (16 lowercase hex), duplicates, the pose array's
shape, non-finite poses, extra tokens (not in the split) and missing tokens. A missing token is
an error unless `--constant-velocity-fallback` is given: then it gets the trajectory of navsim's
`ConstantVelocityAgent` (x = (k + 1) * 0.5 s * |v|, y = heading = 0, |v| the frame-3 ego
velocity from the log, read with navsim's SceneLoader), and every such token is printed and
listed in the JSON report.

Output: the pickle exactly as navsim's `run_create_submission_pickle.py` writes it
(`{"team_name", "authors", "email", "institution", "country / region", "predictions":
[{token: Trajectory}]}`, `Trajectory(poses float32 (8, 3))` with its default
`TrajectorySampling(time_horizon=4, interval_length=0.5)`), written atomically and read back
to check the poses; and `OUT.report.json` (N, the fallbacks, the sources, SHA-256s).

`--score DIR` then runs navsim's unmodified `run_pdm_score_from_submission.py` on it (needs
`--metric-cache`, one seed) and prints N, the invalid tokens and the average PDMS of its CSV.
Exit status: 0 on success, 2 on a bad input (message on stderr), 3 if the scoring failed.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import os
import pickle
import re
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

NUM_POSES = 8
INTERVAL_S = 0.5
_TOKEN = re.compile(r"^[0-9a-f]{16}$")


class SubmissionError(ValueError):
    """A bad input; the message names the file and the tokens."""


def _sample(items, n: int = 20) -> str:
    items = list(items)
    more = f" ... and {len(items) - n} more" if len(items) > n else ""
    return ", ".join(items[:n]) + more


# --------------------------------------------------------------------------- predictions


def read_predictions(path: Path) -> dict:
    """{"token": [str], "poses": float32 (N, 8, 3), "meta": dict}, checked; names bad tokens."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise SubmissionError(f"{path}: not a readable npz ({e})") from e
    for name in ("token", "poses"):
        if name not in arrays:
            raise SubmissionError(f"{path}: no {name!r} array (has {sorted(arrays)})")
    token, poses = arrays["token"], arrays["poses"]
    if token.ndim != 1 or token.dtype.kind != "U":
        raise SubmissionError(f"{path}: token must be a (N,) str array, got {token.dtype} "
                              f"{token.shape}")  # fmt: skip
    tokens = [str(t) for t in token]
    bad = [repr(t) for t in tokens if not _TOKEN.match(t)]
    if bad:
        raise SubmissionError(f"{path}: {len(bad)} tokens are not 16 lowercase hex digits: "
                              f"{_sample(bad)}")  # fmt: skip
    seen, dup = set(), []
    for t in tokens:
        if t in seen:
            dup.append(t)
        seen.add(t)
    if dup:
        raise SubmissionError(
            f"{path}: {len(set(dup))} duplicate tokens: {_sample(sorted(set(dup)))}"
        )
    if poses.shape != (len(tokens), NUM_POSES, 3) or poses.dtype.kind != "f":
        raise SubmissionError(
            f"{path}: poses must be float ({len(tokens)}, {NUM_POSES}, 3) "
            f"(x, y, heading at 0.5 .. 4 s), got {poses.dtype} {poses.shape}"
        )
    poses = poses.astype(np.float32)
    finite = np.isfinite(poses).all(axis=(1, 2))
    if not finite.all():
        bad = [tokens[i] for i in np.flatnonzero(~finite)]
        raise SubmissionError(f"{path}: non-finite poses for {len(bad)} tokens: {_sample(bad)}")
    meta = {}
    if "meta" in arrays:
        try:
            meta = json.loads(str(arrays["meta"]))
        except json.JSONDecodeError as e:
            raise SubmissionError(f"{path}: meta is not JSON ({e})") from e
    return {"token": tokens, "poses": poses, "meta": meta}


# --------------------------------------------------------------------------- token sources


def scene_filter(split: str | None = None, tokens: list[str] | None = None):
    """navsim's SceneFilter of `split` (its own yaml), else the navtest/navtrain rule."""
    from navsim.common.dataclasses import SceneFilter

    if split is None:
        return SceneFilter(num_history_frames=4, num_future_frames=10, frame_interval=1,
                           has_route=True, max_scenes=None, log_names=None,
                           tokens=tokens)  # fmt: skip
    import navsim
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    path = (Path(navsim.__file__).parent / "planning/script/config/common/train_test_split"
            / "scene_filter" / f"{split}.yaml")  # fmt: skip
    if not path.exists():
        have = sorted(p.stem for p in path.parent.glob("*.yaml"))
        raise SubmissionError(f"--split {split}: navsim has no {path} (splits: {have})")
    return instantiate(OmegaConf.load(path))


def tokens_from_file(path: Path) -> list[str]:
    try:
        return [t for t in path.read_text().split() if t]
    except OSError as e:
        raise SubmissionError(f"--tokens {path}: {e}") from e


def tokens_from_metric_cache(root: Path) -> tuple[list[str], list[str]]:
    """Tokens of every metadata CSV (navsim's MetricCacheLoader takes the token from the
    path's second-to-last part) and warnings."""
    meta = root / "metadata"
    files = sorted(meta.glob("*.csv")) if meta.is_dir() else []
    if not files:
        raise SubmissionError(f"--metric-cache {root}: no metadata/*.csv (navsim's "
                              "run_metric_caching.py writes it; the scorer needs it)")  # fmt: skip
    warnings, tokens = [], []
    if len(files) > 1:
        warnings.append(f"{meta} holds {len(files)} CSVs ({_sample([f.name for f in files], 5)}); "
                        "navsim's MetricCacheLoader reads only the first its listing returns, so "
                        "run_pdm_score_from_submission.py scores only that one's tokens: merge "
                        "them into one CSV first")  # fmt: skip
    for f in files:
        lines = f.read_text().splitlines()[1:]
        tokens += [ln.split("/")[-2] for ln in lines if ln.strip()]
    return tokens, warnings


def expected_tokens(args) -> tuple[list[str], list[str], list[str]]:
    """(sorted split tokens, source descriptions, warnings); sources must agree exactly."""
    sources: dict[str, list[str]] = {}
    warnings: list[str] = []
    if args.tokens:
        sources[f"--tokens {args.tokens}"] = tokens_from_file(args.tokens)
    if args.metric_cache:
        toks, warn = tokens_from_metric_cache(args.metric_cache)
        sources[f"--metric-cache {args.metric_cache}"] = toks
        warnings += warn
    if args.split:
        f = scene_filter(args.split)
        if f.tokens is not None:
            sources[f"--split {args.split} (navsim scene_filter token list)"] = list(f.tokens)
        elif args.logs:
            sources[f"--split {args.split} over --logs {args.logs} (navsim SceneLoader)"] = (
                scene_loader(args.logs, f).tokens
            )
        else:
            raise SubmissionError(
                f"--split {args.split}: navsim's filter has no token list; "
                "pass --logs to find its scenes with navsim's SceneLoader"
            )
    if not sources and args.logs:
        sources[f"--logs {args.logs} (navsim SceneLoader, 4 history + 10 future frames, "
                "has_route)"] = scene_loader(args.logs, scene_filter()).tokens  # fmt: skip
    if not sources:
        raise SubmissionError("no token source: pass --split, --tokens, --metric-cache or --logs")
    for name, toks in sources.items():
        dup = sorted(t for t, c in Counter(toks).items() if c > 1)
        if dup:
            raise SubmissionError(f"{name}: {len(dup)} duplicate tokens: {_sample(dup)}")
    (first, want), *rest = sources.items()
    for name, toks in rest:
        a, b = set(want), set(toks)
        if a != b:
            raise SubmissionError(
                f"the token sources disagree: {len(a - b)} tokens only in {first} "
                f"({_sample(sorted(a - b), 10)}), {len(b - a)} only in {name} "
                f"({_sample(sorted(b - a), 10)})"
            )
    return sorted(set(want)), [f"{n}: {len(set(t))} tokens" for n, t in sources.items()], warnings


def scene_loader(logs: Path, f):
    from navsim.common.dataloader import SceneLoader

    if not logs.is_dir():
        raise SubmissionError(f"--logs {logs}: not a folder")
    return SceneLoader(logs, None, f)


# --------------------------------------------------------------------------- fallback


def constant_velocity(tokens: list[str], logs: Path | None) -> dict[str, tuple[np.ndarray, float]]:
    """token -> (poses float32 (8, 3), speed): navsim ConstantVelocityAgent's trajectory."""
    if not tokens:
        return {}
    if logs is None:
        raise SubmissionError(
            f"--constant-velocity-fallback needs --logs (the frame-3 ego "
            f"velocity) for {len(tokens)} missing tokens: {_sample(tokens)}"
        )
    loader = scene_loader(logs, scene_filter(tokens=list(tokens)))
    absent = sorted(set(tokens) - set(loader.tokens))
    if absent:
        raise SubmissionError(
            f"--logs {logs}: {len(absent)} missing tokens are not among the "
            f"logs' scenes, no fallback possible: {_sample(absent)}"
        )
    out = {}
    for t in tokens:
        v = np.asarray(loader.get_agent_input_from_token(t).ego_statuses[-1].ego_velocity)
        speed = float((v**2).sum(-1) ** 0.5)
        k = np.arange(1, NUM_POSES + 1)
        poses = np.stack([k * INTERVAL_S * speed, 0 * k, 0 * k], -1).astype(np.float32)
        out[t] = (poses, speed)
    return out


# --------------------------------------------------------------------------- writing


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def build_submission(args) -> tuple[dict, dict]:
    from navsim.common.dataclasses import Trajectory

    want, sources, warnings = expected_tokens(args)
    for w in warnings:
        print(f"warning: {w}")
    seeds, report_seeds = [], []
    for path in args.predictions:
        pred = read_predictions(path)
        have = set(pred["token"])
        extra = sorted(have - set(want))
        if extra:
            raise SubmissionError(f"{path}: {len(extra)} tokens are not in the split "
                                  f"({sources[0]}): {_sample(extra)}")  # fmt: skip
        missing = [t for t in want if t not in have]
        if missing and not args.constant_velocity_fallback:
            raise SubmissionError(
                f"{path}: {len(missing)} of the split's {len(want)} tokens have no prediction: "
                f"{_sample(missing)}; navsim scores every token (run_pdm_score_from_submission.py "
                "crashes on a missing one): predict them, or pass --constant-velocity-fallback "
                "--logs DIR to fill them with navsim's constant-velocity trajectory"
            )
        fallback = constant_velocity(missing, args.logs)
        index = {t: i for i, t in enumerate(pred["token"])}
        entry = {}
        for t in want:
            poses = fallback[t][0] if t in fallback else pred["poses"][index[t]]
            entry[t] = Trajectory(np.ascontiguousarray(poses, np.float32))
        seeds.append(entry)
        report_seeds.append({
            "predictions": str(path), "predictions_sha256": sha256(path), "meta": pred["meta"],
            "predicted": len(want) - len(fallback),
            "fallbacks": [{"token": t, "speed_mps": s, "poses": "constant velocity"}
                          for t, (_, s) in fallback.items()],
        })  # fmt: skip
    submission = {
        "team_name": args.team_name,
        "authors": args.authors,
        "email": args.email,
        "institution": args.institution,
        "country / region": args.country,
        "predictions": seeds,
    }
    report = {"num_tokens": len(want), "token_sources": sources, "warnings": warnings,
              "seeds": report_seeds}  # fmt: skip
    return submission, report


def write_and_verify(submission: dict, out: Path) -> None:
    """Pickle `submission` atomically, read it back with navsim's classes, compare poses."""
    from navsim.common.dataclasses import Trajectory
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + f".tmp{os.getpid()}")
    with open(tmp, "wb") as fh:
        pickle.dump(submission, fh)  # as navsim's run_create_submission_pickle.py
    os.replace(tmp, out)
    with open(out, "rb") as fh:
        back = pickle.load(fh)
    default = TrajectorySampling(time_horizon=4, interval_length=0.5)
    assert [k for k in back if k != "predictions"] == [k for k in submission if k != "predictions"]
    for got, want in zip(back["predictions"], submission["predictions"]):
        assert list(got) == list(want), f"{out}: tokens changed on the round trip"
        for t, traj in got.items():
            assert isinstance(traj, Trajectory) and traj.trajectory_sampling == default, t
            assert traj.poses.dtype == np.float32 and traj.poses.shape == (NUM_POSES, 3), t
            assert np.array_equal(traj.poses, want[t].poses), f"{out}: poses of {t} changed"


# --------------------------------------------------------------------------- scoring


def score(out: Path, metric_cache: Path, score_dir: Path, submitted: list[str]) -> int:
    """navsim's unmodified run_pdm_score_from_submission.py; print N, invalid, average."""
    import navsim

    script = Path(navsim.__file__).parent / "planning/script/run_pdm_score_from_submission.py"
    score_dir.mkdir(parents=True, exist_ok=True)
    before = set(score_dir.glob("*.csv"))
    cmd = [sys.executable, str(script), "train_test_split=navtest",
           f"submission_file_path={out.resolve()}", f"metric_cache_path={metric_cache.resolve()}",
           f"output_dir={score_dir.resolve()}"]  # fmt: skip
    print("scoring:", " ".join(cmd), flush=True)
    start = time.time()
    rc = subprocess.run(cmd).returncode
    new = sorted(set(score_dir.glob("*.csv")) - before)
    if rc != 0 or not new:
        print(f"navsim scoring FAILED (exit {rc}, no new CSV in {score_dir}): "
              "run_pdm_score_from_submission.py crashes when any token fails (a token missing "
              "from the submission, an unreadable cache); see the warnings above")  # fmt: skip
        return 3
    with open(new[-1], newline="") as fh:
        rows = list(csv.DictReader(fh))
    per = [r for r in rows if r["token"] != "average"]
    avg = [r for r in rows if r["token"] == "average"]
    invalid = [r["token"] for r in per if r["valid"] != "True"]
    listed = f" ({_sample(invalid)})" if invalid else ""
    print(f"navsim PDMS: N = {len(per)} tokens scored, {len(invalid)} invalid{listed}, "
          f"average score {avg[0]['score'] if avg else '?'} ({time.time() - start:.0f} s) "
          f"-> {new[-1]}")  # fmt: skip
    unscored = sorted(set(submitted) - {r["token"] for r in per})
    if unscored:
        print(f"navsim did not score {len(unscored)} submitted tokens (not in the metric "
              f"cache's metadata CSV): {_sample(unscored)}")  # fmt: skip
    return 3 if invalid or unscored else 0


# --------------------------------------------------------------------------- main


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument(
        "predictions",
        type=Path,
        nargs="+",
        help="cfjax predictions.npz, one per seed (one dict of the submission each)",
    )
    p.add_argument("--out", type=Path, required=True, help="submission pickle to write")
    p.add_argument("--report", type=Path, help="JSON report (default: OUT.report.json)")
    p.add_argument("--split", help="navsim scene filter name (navtest): its token list")
    p.add_argument("--tokens", type=Path, help="file with the split's tokens, one a line")
    p.add_argument("--metric-cache", type=Path, help="navsim metric_cache folder (with metadata/)")
    p.add_argument("--logs", type=Path, help="navsim_logs/<data_split>: fallback velocities")
    p.add_argument(
        "--constant-velocity-fallback",
        action="store_true",
        help="fill missing tokens with a listed constant-velocity trajectory",
    )
    p.add_argument("--team-name", default="cfjax")
    p.add_argument("--authors", default="")
    p.add_argument("--email", default="")
    p.add_argument("--institution", default="")
    p.add_argument("--country", default="", help='the pickle\'s "country / region"')
    p.add_argument(
        "--score",
        type=Path,
        metavar="DIR",
        help="then score with navsim's run_pdm_score_from_submission.py into DIR",
    )
    args = p.parse_args(argv)
    if args.score and (args.metric_cache is None or len(args.predictions) != 1):
        p.error(
            "--score needs --metric-cache and exactly one predictions file (navsim's "
            "run_pdm_score_from_submission.py asserts a single seed)"
        )
    start = time.time()
    try:
        submission, report = build_submission(args)
    except SubmissionError as e:
        print(f"make_submission: error: {e}", file=sys.stderr)
        return 2
    write_and_verify(submission, args.out)
    n = report["num_tokens"]
    for s in report["seeds"]:
        fb = s["fallbacks"]
        print(
            f"{s['predictions']}: {s['predicted']} predicted, {len(fb)} constant-velocity fallbacks"
        )
        for f in fb:
            print(f"  fallback: {f['token']} (constant velocity, |v| = {f['speed_mps']:.3f} m/s)")
    report.update({"out": str(args.out), "out_sha256": sha256(args.out),
                   "team_name": args.team_name, "numpy": np.__version__,
                   "sources": _bridge_sources(), "written_at_unix": time.time()})  # fmt: skip
    rep = args.report or args.out.with_name(args.out.name + ".report.json")
    rep.write_text(json.dumps(report, indent=1))
    fbs = sum(len(s["fallbacks"]) for s in report["seeds"])
    print(f"submission: N = {n} tokens x {len(submission['predictions'])} seed(s), {fbs} "
          f"constant-velocity fallbacks ({time.time() - start:.1f} s) -> {args.out} "
          f"(report {rep})")  # fmt: skip
    if args.score:
        return score(args.out, args.metric_cache, args.score, list(submission["predictions"][0]))
    return 0


def _bridge_sources() -> dict:
    rec = Path(sys.prefix) / "bridge_sources.json"
    return json.loads(rec.read_text()) if rec.exists() else {}


if __name__ == "__main__":
    sys.exit(main())
