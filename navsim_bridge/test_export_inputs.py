"""Hand-run tests of export.py's optional inputs (--vlm-cache, --sensor-blobs) in the navsim env
(not in CI: they need navsim, torch and Pillow).

    ~/navsim-env/bin/python navsim_bridge/test_export_inputs.py FIXTURE_DIR WORK_DIR

FIXTURE_DIR is shared/fixtures/navsim_bridge; WORK_DIR is wiped and rebuilt. The fixture has
no camera files and no VLM cache, so WORK_DIR gets (for NT = 10 of its scenes):
- logs/: copies of their log pickles with a random calibration per camera in frame 3 (and a
  different one in frame 2, so the wrong frame would show);
- metric_cache/: lzma caches rebuilt from the fixture's npz (test_make_submission's rebuild);
- sensor_blobs/: small real JPEGs (64 x 36, Pillow, distinct content per token and camera) at
  frame 3's `data_path`s, except: one token lacks its CAM_L0 file, one has a CAM_R0 file cut
  short (no FF D9 end);
- vlm_cache/: `internvl_feature.gz` (gzip level 1 pickle of torch tensors, L = 40, D = 24)
  with left-pad runs of 0, 1 (= no padding), 2 and 7 rows and special values (ties,
  subnormals, inf, NaN), except: one token has none, one has D = 23, one a truncated file.
Checks:
0. bf16_bits equals torch's `.to(torch.bfloat16)` bits on random bit patterns, ties,
   subnormals, inf, overflow and NaN (NaN: both NaN; in torch's scalar path,
   ATEN_CPU_CAPABILITY=default, the very bits 0x7FC0); left_pad_rows on edge cases;
1. the exporter with --metric-cache --vlm-cache --sensor-blobs prints N / exported / failed,
   and every staging array of the two groups equals, byte for byte, what was written (JPEG
   bytes in [F0, B0, L0, R0] order, sizes, float32 calibrations, bf16 bits, pad rows, check
   values), with the documented dtypes and shapes;
2. each bad input is one failures.jsonl entry with its token, stage ("camera" / "vlm") and
   file, and in the manifest's failed tokens; the manifest lists groups and VLM (L, D);
3. a rerun skips every shard (files byte-identical); a staging folder written without
   --vlm-cache is redone when --vlm-cache is given, and then skipped;
4. without torch, --vlm-cache stops with an error naming the package.
Prints one line per check; exits non-zero on the first failure.
"""

from __future__ import annotations

import gzip
import hashlib
import io
import json
import os
import pickle
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import staging_inputs as SI  # noqa: E402
import test_make_submission as TMS  # noqa: E402  (its metric-cache rebuild)

L, D = 40, 24
NT = 10
ORDER = ("CAM_F0", "CAM_B0", "CAM_L0", "CAM_R0")  # the release's stacking order, not SI's


# --------------------------------------------------------------------------- 0: bf16


def torch_bf16_bits(x: np.ndarray) -> np.ndarray:
    import torch

    t = torch.from_numpy(np.ascontiguousarray(x, np.float32)).to(torch.bfloat16)
    return t.view(torch.int16).numpy().view(np.uint16)


def special_values() -> np.ndarray:
    """float32 values at the rounding edges: ties (odd and even kept bit), just off ties,
    subnormals (and their ties), the largest finite values (round to inf), +-0, +-inf, NaNs."""
    rng = np.random.default_rng(0)
    hi = rng.integers(0, 0x10000, 4000, dtype=np.uint32) << np.uint32(16)
    low = np.array([0x8000, 0x7FFF, 0x8001, 0x0000, 0xFFFF, 0x0001], np.uint32)
    bits = (hi[:, None] | low[None, :]).reshape(-1)
    sub = np.array([0x00000001, 0x00008000, 0x00018000, 0x00007FFF, 0x007F8000, 0x007FFFFF,
                    0x80008000, 0x80018000, 0x807FFFFF], np.uint32)  # fmt: skip
    edge = np.array([0x7F7FFFFF, 0x7F7F8000, 0x7F7F7FFF, 0xFF7FFFFF, 0xFF7F8000, 0x00000000,
                     0x80000000, 0x7F800000, 0xFF800000, 0x7FC00000, 0xFFC00000, 0x7F800001,
                     0xFF800001, 0x7FFFFFFF, 0xFFFFFFFF, 0x7F808000, 0x3F808000, 0x3F818000],
                    np.uint32)  # fmt: skip
    rand = rng.integers(0, 2**32, 200_000, dtype=np.uint64).astype(np.uint32)
    return np.concatenate([bits, sub, edge, rand]).view(np.float32)


def check_bf16() -> str:
    x = special_values()
    got, want = SI.bf16_bits(x), torch_bf16_bits(x)
    nan = np.isnan(x)
    assert got.dtype == np.uint16 and got.shape == x.shape
    bad = np.flatnonzero((got != want) & ~nan)
    assert not len(bad), [(hex(x.view(np.uint32)[i]), hex(got[i]), hex(want[i])) for i in bad[:5]]
    as_f = SI.bf16_bits_to_float32
    assert np.isnan(as_f(got[nan])).all() and np.isnan(as_f(want[nan])).all()
    assert (got[nan] == 0x7FC0).all()
    # same on a 2-D array, and the widening is exact on bf16 values
    x2 = x[: 6000 * 4].reshape(-1, 4)
    assert np.array_equal(SI.bf16_bits(x2), SI.bf16_bits(x2.reshape(-1)).reshape(x2.shape))
    ok = ~np.isnan(as_f(got))
    assert np.array_equal(SI.bf16_bits(as_f(got))[ok], got[ok])
    # torch's scalar (non-vectorised) kernel: NaN -> 0x7FC0, so every bit pattern is equal
    code = ("import sys, numpy as np; sys.path.insert(0, sys.argv[1]); import staging_inputs as SI"
            "; import test_export_inputs as T; x = T.special_values(); "
            "print(int((SI.bf16_bits(x) != T.torch_bf16_bits(x)).sum()), x.size)")  # fmt: skip
    env = dict(os.environ, ATEN_CPU_CAPABILITY="default")
    r = subprocess.run([sys.executable, "-c", code, str(HERE)], env=env, capture_output=True,
                       text=True, cwd=HERE)  # fmt: skip
    assert r.returncode == 0, r.stderr
    n_diff, n = map(int, r.stdout.split())
    assert n_diff == 0, f"{n_diff} of {n} bit patterns differ from torch's scalar path"
    # left padding
    h = np.arange(5 * 3, dtype=np.float32).reshape(5, 3)
    assert SI.left_pad_rows(h) == 0
    h[1] = h[0]
    assert SI.left_pad_rows(h) == 2
    h[:] = h[0]
    assert SI.left_pad_rows(h) == 5
    h[:, :] = np.nan
    h[3, 1] = -np.nan  # bitwise: a NaN of another sign breaks the run
    assert SI.left_pad_rows(h) == 3
    z = np.zeros((4, 3), np.float32)
    z[2, 0] = -0.0
    assert SI.left_pad_rows(z) == 2 and SI.left_pad_rows(z[:1]) == 0
    return (f"{x.size} values ({int(nan.sum())} NaN): equal to torch's vectorised bf16 bits "
            f"(NaN: both NaN) and, with ATEN_CPU_CAPABILITY=default, all {n} bit patterns "
            "equal; left_pad_rows edge cases")  # fmt: skip


# --------------------------------------------------------------------------- inputs


def random_calibration(rng) -> dict:
    a = rng.normal(size=(3, 3))
    q, _ = np.linalg.qr(a)
    k = np.array([[rng.uniform(500, 1600), 0, rng.uniform(300, 960)],
                  [0, rng.uniform(500, 1600), rng.uniform(200, 540)], [0, 0, 1]])  # fmt: skip
    return {"sensor2lidar_rotation": q, "sensor2lidar_translation": rng.normal(size=3),
            "cam_intrinsic": k}  # fmt: skip


def write_jpeg(path: Path, token: str, cam: int) -> bytes:
    from PIL import Image

    seed = int(hashlib.sha256(f"{token}/{cam}".encode()).hexdigest()[:8], 16)
    rng = np.random.default_rng(seed)
    img = np.zeros((36, 64, 3), np.uint8)
    img[..., cam % 3] = 60 + 60 * cam  # distinct colour per camera
    img[:18] += rng.integers(0, 40, (18, 64, 3), dtype=np.uint8)  # distinct per token
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=90)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(buf.getvalue())
    return buf.getvalue()


def write_vlm(path: Path, frame3: dict, pad: int, d: int, special: bool, rng) -> dict:
    """A release-layout internvl_feature.gz; returns its numpy values."""
    import torch

    h = rng.normal(size=(L, d)).astype(np.float32)
    h[:pad] = h[0]
    if special:  # the subnormal and edge values (NaN, inf, ...), then ties
        sv = special_values()
        v = np.concatenate([sv[24000:24027], sv[: (L - pad) * d - 27]])
        h[pad:] = v.reshape(L - pad, d)
    cmd = np.asarray(frame3["driving_command"], np.float32)
    dyn = np.asarray(frame3["ego_dynamic_state"], np.float32)
    status = np.concatenate([cmd, dyn[:2], dyn[2:4]]).astype(np.float32)
    hist = rng.normal(size=(4, 3)).astype(np.float32)
    feats = {"history_trajectory": hist, "high_command_one_hot": cmd, "last_hidden_state": h,
             "status_feature": status}  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    with gzip.open(path, "wb", compresslevel=1) as fh:
        pickle.dump({k: torch.from_numpy(v.copy()) for k, v in feats.items()}, fh)
    return feats


def build_inputs(fixture: Path, work: Path) -> tuple[list[str], dict, dict]:
    """Logs, caches, blobs and VLM files in work; (tokens, expected arrays, bad tokens)."""
    rng = np.random.default_rng(7)
    logs = {}
    for p in sorted((fixture / "logs").glob("*.pkl")):
        frames = pickle.loads(p.read_bytes())
        logs[frames[3]["token"]] = (p.name, frames)
    tokens = sorted(logs)[:NT]
    (work / "logs").mkdir(parents=True)
    TMS.build_caches(fixture, tokens, work / "metric_cache")
    # roles: the bad inputs, and VLM variants for the others
    bad = {tokens[1]: ("camera", "CAM_L0 missing"), tokens[4]: ("camera", "CAM_R0 truncated"),
           tokens[6]: ("vlm", "no file"), tokens[7]: ("vlm", "D = 23"),
           tokens[8]: ("vlm", "truncated gzip")}  # fmt: skip
    pads = {tokens[0]: 7, tokens[2]: 0, tokens[3]: 2, tokens[5]: 1, tokens[9]: 4}
    want = {}
    for t in tokens:
        name, frames = logs[t]
        for k in (2, 3):  # frame 2 differs: reading the wrong frame would show
            for ch in frames[k]["cams"]:
                frames[k]["cams"][ch].update(random_calibration(rng))
        (work / "logs" / name).write_bytes(pickle.dumps(frames))
        cams, log_name = frames[3]["cams"], frames[3]["log_name"]
        blobs = []
        for c, ch in enumerate(ORDER):
            path = work / "sensor_blobs" / cams[ch]["data_path"]
            if bad.get(t) == ("camera", f"{ch} missing"):
                blobs.append(path)
                continue
            data = write_jpeg(path, t, c)
            if bad.get(t) == ("camera", f"{ch} truncated"):
                path.write_bytes(data[: len(data) // 2])
                blobs.append(path)
                continue
            blobs.append(data)
        vpath = work / "vlm_cache" / log_name / t / "internvl_feature.gz"
        if bad.get(t) == ("vlm", "no file"):
            feats = None
        else:
            d = 23 if bad.get(t) == ("vlm", "D = 23") else D
            feats = write_vlm(vpath, frames[3], pads.get(t, 3), d, t == tokens[0], rng)
            if bad.get(t) == ("vlm", "truncated gzip"):
                vpath.write_bytes(vpath.read_bytes()[:100])
        m = np.tile(np.eye(4), (4, 1, 1))
        for c, ch in enumerate(ORDER):
            m[c, :3, :3] = cams[ch]["sensor2lidar_rotation"]
            m[c, :3, 3] = cams[ch]["sensor2lidar_translation"]
        want[t] = {"blobs": blobs, "vlm": feats, "vlm_file": vpath, "pad": pads.get(t, 3),
                   "intrinsics": np.stack([cams[ch]["cam_intrinsic"] for ch in ORDER]),
                   "sensor2lidar": m}  # fmt: skip
    return tokens, want, bad


# --------------------------------------------------------------------------- checks


def export(*argv, env=None) -> tuple[int, str, str, float]:
    t0 = time.time()
    r = subprocess.run([sys.executable, str(HERE / "export.py"), *map(str, argv)],
                       capture_output=True, text=True, env=env)  # fmt: skip
    return r.returncode, r.stdout, r.stderr, time.time() - t0


def load_staging(out: Path) -> dict[str, dict[str, np.ndarray]]:
    recs = {}
    for shard in sorted(out.glob("shard_*.npz")):
        with np.load(shard, allow_pickle=False) as z:
            for i, t in enumerate(str(t) for t in z["tokens"]):
                pre = f"{i:05d}/"
                recs[t] = {k[len(pre) :]: z[k] for k in z.files if k.startswith(pre)}
    return recs


def digest(out: Path) -> dict:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(out.glob("shard_*.npz"))}  # fmt: skip


def check_record(t: str, rec: dict, w: dict) -> None:
    def exact(name, dtype, shape, value):
        a = rec[name]
        assert a.dtype == np.dtype(dtype) and a.shape == shape, (t, name, a.dtype, a.shape)
        assert a.tobytes() == np.asarray(value).astype(dtype).tobytes(), (t, name)

    files = w["blobs"]
    nj = sum(map(len, files))
    exact("camera_jpeg", np.uint8, (nj,), np.frombuffer(b"".join(files), np.uint8))
    exact("camera_jpeg_size", np.int32, (4,), [len(b) for b in files])
    assert SI.split_jpegs(rec["camera_jpeg"], rec["camera_jpeg_size"]) == files, t
    exact("camera_intrinsics", np.float32, (4, 3, 3), w["intrinsics"])
    exact("camera_sensor2lidar", np.float32, (4, 4, 4), w["sensor2lidar"])
    f = w["vlm"]
    h = f["last_hidden_state"]
    bits = torch_bf16_bits(h)
    nan = np.isnan(h)
    bits[nan] = 0x7FC0  # the exporter's NaN (torch's vectorised kernel writes 0xFFFF)
    exact("vlm_hidden_bf16", np.uint16, (L, D), bits)
    exact("vlm_pad_rows", np.int32, (), w["pad"] if w["pad"] >= 2 else 0)
    exact("vlm_command_one_hot", np.float32, (4,), f["high_command_one_hot"])
    exact("vlm_status_feature", np.float32, (8,), f["status_feature"])
    assert str(rec["token"]) == t and rec["expert_poses"].shape == (8, 3), t  # core still there


def main() -> int:
    fixture, work = Path(sys.argv[1]), Path(sys.argv[2])
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    start = time.time()
    print("0. bf16: " + check_bf16() + ": ok")

    tokens, want, bad = build_inputs(fixture, work)
    out = work / "staging"
    base = ["--logs", work / "logs", "--metric-cache", work / "metric_cache", "--split",
            "fixture", "--shard-size", 4, "--vlm-dim", D]  # fmt: skip
    full = [*base, "--vlm-cache", work / "vlm_cache", "--sensor-blobs", work / "sensor_blobs"]
    rc, so, se, dt = export(*full, "--out", out)
    n_ok = NT - len(bad)
    line = f"N = {NT} tokens, {n_ok} exported, {len(bad)} failed"
    assert rc == 1 and line in so, (rc, so, se)
    recs = load_staging(out)
    assert sorted(recs) == sorted(t for t in tokens if t not in bad), sorted(recs)
    for t, rec in recs.items():
        check_record(t, rec, want[t])
    pads = sorted(int(r["vlm_pad_rows"]) for r in recs.values())
    print(f"1. export of {NT} scenes with --vlm-cache --sensor-blobs ({dt:.1f} s): '{line}'; "
          f"the {n_ok} exported scenes' 8 vlm / cam arrays equal what was written, byte for "
          f"byte (vlm_pad_rows {pads}): ok")  # fmt: skip
    print("   stdout: " + so.strip().splitlines()[0])

    # 2. failures and manifest
    fails = [json.loads(ln) for ln in (out / "failures.jsonl").read_text().splitlines()]
    assert sorted(f["token"] for f in fails) == sorted(bad), fails
    for f in fails:
        stage, what = bad[f["token"]]
        assert f["stage"] == stage, f
        if stage == "camera":  # blobs holds the bad file's path
            path = want[f["token"]]["blobs"][ORDER.index(what.split()[0])]
        else:
            path = want[f["token"]]["vlm_file"]
        assert f["file"] == str(path), (f["file"], str(path))
        assert f["token"] in f["error"] and str(path) in f["error"], f["error"]
        print(f"   {what}: stage {f['stage']}, {f['error'][len(str(work)) :][:110]}")
    man = json.loads((out / "manifest.json").read_text())
    assert man["groups"] == ["vlm", "cam"] and man["vlm_hidden_shape"] == [L, D], man
    assert man["exporter_version"] == 3 and sorted(man["failed_tokens"]) == sorted(bad)
    assert man["camera_order"] == list(ORDER) == list(SI.CAMERAS) and len(man["shards"]) == 3
    print(f"2. {len(bad)} bad inputs -> failures.jsonl entries with token, stage and file, "
          f"in the manifest's failed_tokens; manifest groups {man['groups']}, VLM (L, D) "
          f"{man['vlm_hidden_shape']}: ok")  # fmt: skip

    # 3. resume
    before = digest(out)
    rc, so, se, _ = export(*full, "--out", out)
    man = json.loads((out / "manifest.json").read_text())
    assert rc == 1 and all(s["resumed"] for s in man["shards"]) and digest(out) == before
    assert man["vlm_hidden_shape"] == [L, D], man
    out_b = work / "staging_cam_only"
    rc, so, se, _ = export(*base, "--sensor-blobs", work / "sensor_blobs", "--out", out_b)
    assert rc == 1 and f"{NT - 2} exported, 2 failed" in so, (so, se)
    with np.load(out_b / "shard_00000.npz", allow_pickle=False) as z:
        assert not any(k.endswith("vlm_hidden_bf16") for k in z.files)
    rc, so, se, _ = export(*full, "--out", out_b)
    man = json.loads((out_b / "manifest.json").read_text())
    assert rc == 1 and not any(s["resumed"] for s in man["shards"]), man["shards"]
    assert digest(out_b) == before, "redone shards differ from a fresh export"
    rc, so, se, _ = export(*base, "--sensor-blobs", work / "sensor_blobs", "--out", out_b)
    man = json.loads((out_b / "manifest.json").read_text())
    assert all(s["resumed"] for s in man["shards"]) and man["groups"] == ["cam"], man
    print(
        "3. rerun: all 3 shards skipped, files byte-identical; a cam-only staging folder "
        "is redone with --vlm-cache (then equal to the full export), and a cam-only rerun "
        "skips the fuller shards: ok"
    )

    # 4. no torch
    code = ("import runpy, sys; sys.modules['torch'] = None; sys.argv = sys.argv[1:]; "
            "runpy.run_path(sys.argv[0], run_name='__main__')")  # fmt: skip
    r = subprocess.run([sys.executable, "-c", code, str(HERE / "export.py"),
                        *map(str, full), "--out", work / "no_torch"],
                       capture_output=True, text=True)  # fmt: skip
    assert r.returncode != 0 and "'torch'" in r.stderr and "--vlm-cache" in r.stderr, r.stderr
    assert not (work / "no_torch" / "manifest.json").exists()
    print(f"4. without torch: exit {r.returncode}, {r.stderr.strip()[:120]}...: ok")
    print(f"all checks passed ({time.time() - start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
