"""Check export.py on the navsim_bridge fixture's logs (runs in the navsim env, not in CI).

    ~/navsim-env/bin/python navsim_bridge/check_fixture.py FIXTURE_DIR WORK_DIR

The fixture's logs carry no metric-cache pickles (its caches are exported as npz), so this
checks the log stage:
1. the tokens navsim's `filter_scenes` finds are the fixture's 43 scene tokens, in sorted
   order across the shards;
2. `expert_poses` and `timestamp_us` of every scene equal the fixture's export, which navsim
   v1.1 wrote from the same logs (`Scene.get_future_trajectory(8)`);
3. a second run resumes: every shard is skipped, and the files stay byte-identical;
4. a log whose frames lack `anns` fails at stage "log". It is listed in failures.jsonl and
   the manifest with its token, and the run exits non-zero;
5. `--metric-cache` pointing at a folder without caches fails every token at stage
   "metric_cache".
Prints one line per check and exits non-zero on the first failure.
"""

from __future__ import annotations

import hashlib
import json
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def export(*args: str) -> int:
    return subprocess.run([sys.executable, str(HERE / "export.py"), *args]).returncode


def digest(folder: Path) -> dict:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.glob("shard_*.npz"))}  # fmt: skip


def main() -> int:
    fixture, work = Path(sys.argv[1]), Path(sys.argv[2])
    shutil.rmtree(work, ignore_errors=True)
    out = work / "staging"
    rc = export("--logs", str(fixture / "logs"), "--split", "fixture", "--out", str(out),
                "--shard-size", "16")  # fmt: skip
    assert rc == 0, f"export exited {rc}"
    manifest = json.loads((out / "manifest.json").read_text())
    with np.load(fixture / "navsim_scores.npz", allow_pickle=False) as z:
        want = sorted(str(t) for t in z["token"])
    got = []
    worst = 0.0
    for shard in sorted(out.glob("shard_*.npz")):
        with np.load(shard, allow_pickle=False) as z:
            tokens = [str(t) for t in z["tokens"]]
            got += tokens
            for i, t in enumerate(tokens):
                with np.load(fixture / "metric_cache" / f"{t}.npz", allow_pickle=False) as mc:
                    assert int(z[f"{i:05d}/timestamp_us"]) == int(mc["timestamp_us"]), t
                    d = np.abs(z[f"{i:05d}/expert_poses"] - mc["expert_poses"]).max()
                    worst = max(worst, float(d))
    assert got == want, f"tokens differ: {sorted(set(got) ^ set(want))}"
    assert manifest["num_tokens"] == 43 and manifest["failed_tokens"] == []
    print(f"1. {len(got)} tokens, sorted, in {len(manifest['shards'])} shards: ok")
    assert worst == 0.0, f"expert_poses differ by {worst}"
    print("2. expert_poses and timestamp_us equal the fixture's export (max diff 0.0): ok")
    before = digest(out)
    assert export("--logs", str(fixture / "logs"), "--split", "fixture", "--out", str(out),
                  "--shard-size", "16") == 0  # fmt: skip
    again = json.loads((out / "manifest.json").read_text())
    assert all(s["resumed"] for s in again["shards"]) and digest(out) == before
    print("3. rerun resumed every shard, files byte-identical: ok")
    logs = work / "logs"
    shutil.copytree(fixture / "logs", logs)
    victim = sorted(logs.glob("*.pkl"))[0]
    frames = pickle.loads(victim.read_bytes())
    for fr in frames:
        fr.pop("anns", None)
    victim.write_bytes(pickle.dumps(frames))
    bad = work / "bad"
    rc = export("--logs", str(logs), "--split", "fixture", "--out", str(bad))
    fails = [json.loads(x) for x in (bad / "failures.jsonl").read_text().splitlines()]
    token = frames[3]["token"]
    assert rc == 1 and [(f["token"], f["stage"]) for f in fails] == [(token, "log")], fails
    assert json.loads((bad / "manifest.json").read_text())["failed_tokens"] == [token]
    assert "anns" in fails[0]["error"] and victim.name in fails[0]["error"]
    print(f"4. a log without anns: token {token} failed at stage 'log', listed: ok")
    empty = work / "no_cache"
    empty.mkdir()
    rc = export("--logs", str(fixture / "logs"), "--split", "fixture", "--out",
                str(work / "mc"), "--metric-cache", str(empty))  # fmt: skip
    fails = [json.loads(x) for x in (work / "mc" / "failures.jsonl").read_text().splitlines()]
    assert rc == 1 and len(fails) == 43 and {f["stage"] for f in fails} == {"metric_cache"}
    print("5. missing metric caches: all 43 tokens failed at stage 'metric_cache', listed: ok")
    return 0


if __name__ == "__main__":
    sys.exit(main())
