"""The plan heads at the paper size: Chain, Flow (DDIM) and scorer from scene tokens.

    python benchmarks/heads.py                       # the run in results/heads.json
    python benchmarks/heads.py --settings 4x2800 --batches 1 8
    python benchmarks/heads.py --preset small --settings 2x600   # minutes -> seconds (the test)

What is timed: `ChainFlow.plan_from_tokens` of the `paper` preset (d 256, K 64, 5 AR decoders,
4 refiner layers, 12 DiT blocks, scorer; 4 views x 16 = 64 scene tokens), i.e. everything
after the image encoder, as the release's `TrajectoryDecoder` + `ScoreDecoder`. Inputs are
random: scene tokens (B, 64, 256), ego status, start noise, VLM states (B, L, 1536) bfloat16
with an all-valid mask. Parameters are random (their values do not change the work).

Each setting "N x L" (DDIM steps x VLM tokens) runs with the attention paths of
`cfjax.models.layers.attention` side by side in one process:
- "shipped": long contexts (>= `layers.PER_HEAD_MIN_KEYS` keys) run one head at a time on a
  CPU, the code as it is;
- "fused": `jax.nn.dot_product_attention` for every length, the code before the per-head path
  existed (the threshold patched to infinity).
One compilation per (path, B, L) serves every N (`max_steps`: N is traced). Each timing is
one warm-up call and the median of `repeats` calls; the two paths alternate call by call,
so a change of load hits both. Their outputs are compared (candidates, selected mode).

FLOP floor: the matmul / attention multiply-adds of the heads (`model.plan_flops` without
the encoder); the achieved rate is floor / time, and its share is against the mean of two
2048^3 float32 matmul references, at the start and at the end of the run, with the load
average.

The official PyTorch heads run in the same run when a torch Python and a checkout of the
release are given (`--official-python`, `--official-repo`): `benchmarks/official_heads.py`
times them at batch 1 in a subprocess after cfjax's rows (one warm-up, median of
`repeats`), and the table gives official / shipped from those. Without them the column
quotes the times issue 16 measured for the official heads on a host of this kind (idle,
batch 1), for scale only: that ratio is not a same-run measurement.

    python benchmarks/heads.py --official-python /tmp/torch_env/bin/python \
        --official-repo /tmp/ChainFlow-VLA    # torch + diffusers==0.36.0 in that env
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time
from typing import Literal
from unittest import mock

import jax
import jax.numpy as jnp
import numpy as np
import tyro
from flax import nnx

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from common import environment, matmul_reference, write_json  # noqa: E402
from model import plan_flops, random_state  # noqa: E402
from official_heads import parse_setting  # noqa: E402  (stdlib only: it runs under torch)

from cfjax.models import chainflow as cf  # noqa: E402
from cfjax.models import layers  # noqa: E402
from cfjax.models.layers import count_params  # noqa: E402

RESULTS = pathlib.Path(__file__).resolve().parent / "results" / "heads.json"

# Seconds of the official PyTorch heads, batch 1, float32, as measured in issue 16 on a
# 2-core host of this kind (idle); not re-measured here (the release is not installed).
OFFICIAL_QUOTED_S = {(4, 2800): 73.1, (4, 256): 6.75, (12, 256): 16.1}
PATHS = {"shipped": None, "fused": 10**12}  # PER_HEAD_MIN_KEYS per path (None: as shipped)


@dataclasses.dataclass
class Args:
    settings: tuple[str, ...] = ("4x256", "12x256", "4x2800")  # "N x L": DDIM steps x VLM tokens
    batches: tuple[int, ...] = (1,)
    repeats: int = 3  # timed calls per path after one warm-up (>= 3)
    paths: tuple[str, ...] = ("shipped", "fused")
    preset: Literal["paper", "small"] = "paper"  # small: ChainFlowConfig.small, for the test
    official_python: pathlib.Path | None = None  # a Python with torch + diffusers==0.36.0
    official_repo: pathlib.Path | None = None  # a checkout of the official release
    out: pathlib.Path = RESULTS


def heads_flops(cfg: cf.ChainFlowConfig, batch: int, length: int, steps: int) -> dict:
    parts = plan_flops(cfg, batch, length, steps)
    parts.pop("encoder")
    return parts


def inputs(cfg: cf.ChainFlowConfig, batch: int, length: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    d, k, p = cfg.encoder.d_model, cfg.num_modes, cfg.chain.num_poses
    n_scene = cfg.encoder.num_output_tokens
    return {
        "scene": jnp.asarray(rng.standard_normal((batch, n_scene, d)), jnp.float32),
        "ego_status": jnp.asarray(rng.standard_normal((batch, 11)), jnp.float32),
        "noise": jnp.asarray(rng.standard_normal((batch, k, p, 3)), jnp.float32),
        "vlm_hidden": jnp.asarray(
            rng.standard_normal((batch, length, cfg.flow.vlm_dim)), jnp.bfloat16
        ),
        "vlm_mask": jnp.ones((batch, length), bool),
    }


def run_official(args: Args, settings: list[tuple[int, int]]) -> dict:
    """`official_heads.py` at batch 1 in a subprocess; its JSON (rows keyed by (N, L))."""
    script = pathlib.Path(__file__).resolve().parent / "official_heads.py"
    with tempfile.TemporaryDirectory() as tmp:
        out = pathlib.Path(tmp) / "official.json"
        cmd = [
            str(args.official_python), str(script), "--repo", str(args.official_repo),
            "--settings", *[f"{n}x{length}" for n, length in settings], "--batch", "1",
            "--repeats", str(args.repeats), "--out", str(out),
        ]  # fmt: skip
        print("official heads:", " ".join(cmd), flush=True)
        proc = subprocess.run(cmd, text=True, capture_output=True)
        print(proc.stdout, end="", flush=True)
        if proc.returncode != 0:
            raise SystemExit(f"official_heads.py exited with {proc.returncode}:\n{proc.stderr}")
        return json.loads(out.read_text())


def main(args: Args) -> dict:
    if args.repeats < 3:
        raise SystemExit(f"--repeats {args.repeats}: at least 3 wanted (median)")
    unknown = [p for p in args.paths if p not in PATHS]
    if unknown or not args.paths:
        raise SystemExit(f"--paths {list(args.paths)}: choose from {list(PATHS)}")
    settings = [parse_setting(s) for s in args.settings]
    if (args.official_python is None) != (args.official_repo is None):
        raise SystemExit("--official-python and --official-repo go together")
    for name in ("official_python", "official_repo"):
        path = getattr(args, name)
        if path is not None and not path.exists():
            raise SystemExit(f"--{name.replace('_', '-')}: {path} does not exist")
    start = time.perf_counter()
    env_start = environment()
    ref_start = matmul_reference()
    print(f"float32 2048^3 matmul: {ref_start['gflops']:.1f} GFLOP/s, load {os.getloadavg()}")

    cfg = cf.ChainFlowConfig.paper() if args.preset == "paper" else cf.ChainFlowConfig.small(8)
    abstract = nnx.eval_shape(lambda: cf.ChainFlow(cfg, rngs=nnx.Rngs(0)))
    graphdef, abstract_state = nnx.split(abstract)
    state = random_state(graphdef, abstract_state)
    head_params = sum(
        count_params(getattr(abstract, n)) for n in ("ego_encoder", "chain", "flow", "scorer")
    )
    n_scene = cfg.encoder.num_output_tokens
    print(f"{args.preset} heads: {head_params:,} parameters, {n_scene} scene tokens")
    max_steps = max(n for n, _ in settings)
    quoted = OFFICIAL_QUOTED_S if args.preset == "paper" else {}

    def plan_heads(s, x, n):
        model = nnx.merge(graphdef, s)
        return model.plan_from_tokens(
            x["scene"], x["ego_status"], x["noise"], n, x["vlm_hidden"], x["vlm_mask"], max_steps
        )

    rows = []
    for b in args.batches:
        for length in sorted({length for _, length in settings}):
            x = inputs(cfg, b, length)
            compiled, compile_s = {}, {}
            for path in args.paths:
                threshold = PATHS[path] or layers.PER_HEAD_MIN_KEYS
                with mock.patch.object(layers, "PER_HEAD_MIN_KEYS", threshold):
                    fn = jax.jit(lambda s, x, n: plan_heads(s, x, n))  # new function: no cache hit
                    t0 = time.perf_counter()
                    compiled[path] = fn.lower(state, x, jnp.int32(1)).compile()
                    compile_s[path] = time.perf_counter() - t0
            for n in sorted(n for n, ln in settings if ln == length):
                steps = jnp.int32(n)
                outs = {p: compiled[p](state, x, steps) for p in args.paths}  # warm-up
                jax.block_until_ready(outs)
                times = {p: [] for p in args.paths}
                for _ in range(args.repeats):
                    for p in args.paths:
                        t0 = time.perf_counter()
                        jax.block_until_ready(compiled[p](state, x, steps))
                        times[p].append(time.perf_counter() - t0)
                floor = heads_flops(cfg, b, length, n)
                total = sum(floor.values())
                row = {
                    "batch": b, "ddim_steps": n, "vlm_len": length, "floor_flops": total,
                    "floor_parts": floor, "official_quoted_s": quoted.get((n, length))
                    if b == 1 else None,
                }  # fmt: skip
                first = outs[args.paths[0]]
                for p in args.paths:
                    med = float(np.median(times[p]))
                    row[p] = {
                        "median_s": med, "times_s": times[p], "compile_s": compile_s[p],
                        "achieved_flops_per_s": total / med,
                        "max_abs_candidate_diff_vs_first_path": float(
                            jnp.max(jnp.abs(outs[p].candidates - first.candidates))
                        ),
                        "same_selected_mode": bool(jnp.all(outs[p].selected == first.selected)),
                    }  # fmt: skip
                rows.append(row)
                print(
                    f"B={b} {n}x{length}: "
                    + ", ".join(f"{p} {row[p]['median_s']:.3f} s" for p in args.paths)
                    + f"  (floor {total / 1e9:.1f} GFLOP, load {os.getloadavg()[0]:.2f})",
                    flush=True,
                )

    official = None
    if args.official_repo is not None:
        official = run_official(args, settings)
        measured = {(r["ddim_steps"], r["vlm_len"]): r for r in official["rows"]}
        for r in rows:
            same = measured.get((r["ddim_steps"], r["vlm_len"])) if r["batch"] == 1 else None
            r["official_same_run"] = same
    ref_end = matmul_reference()
    rate = 0.5 * (ref_start["gflops"] + ref_end["gflops"]) * 1e9
    for r in rows:
        for p in args.paths:
            r[p]["fraction_of_matmul_rate"] = r[p]["achieved_flops_per_s"] / rate
        r["floor_s_at_matmul_rate"] = r["floor_flops"] / rate
    print(
        f"float32 2048^3 matmul at the end: {ref_end['gflops']:.1f} GFLOP/s, load {os.getloadavg()}"
    )
    result = {
        "what": f"ChainFlow.plan_from_tokens, {args.preset} preset heads, float32, random weights",
        "load_average_start": env_start["load_average"],
        "load_average_end": [round(v, 2) for v in os.getloadavg()],
        "matmul_reference_start": ref_start,
        "matmul_reference_end": ref_end,
        "matmul_flops_per_s": rate,
        "head_params": head_params,
        "scene_tokens": cfg.encoder.num_output_tokens,
        "per_head_min_keys": layers.PER_HEAD_MIN_KEYS,
        "official_quoted_note": "issue 16's own measurement of the release's heads on a host "
        "of this kind, idle; not measured in this run",
        "official_same_run": official,
        "rows": rows,
        "total_s": time.perf_counter() - start,
    }  # fmt: skip
    write_json("heads", result, args.out)
    print_table(result, args.paths)
    print(f"wrote {args.out} ({result['total_s']:.0f} s)")
    return result


def print_table(result: dict, paths) -> None:
    rate = result["matmul_flops_per_s"]
    head = " | ".join(f"{p} s | {p} % of matmul" for p in paths)
    which = "this run" if result["official_same_run"] else "quoted from issue 16"
    print(f"\n| B | N x L | floor GFLOP | floor s @{rate / 1e9:.0f} GFLOP/s | {head} | "
          f"official s ({which}) | official / shipped |")  # fmt: skip
    print("|---" * (5 + 2 * len(paths)) + "|---|")
    for r in result["rows"]:
        cells = " | ".join(
            f"{r[p]['median_s']:.3f} | {100 * r[p]['fraction_of_matmul_rate']:.0f}" for p in paths
        )
        same = r.get("official_same_run")
        if result["official_same_run"]:
            off = same["median_s"] if same else None
        else:
            off = r["official_quoted_s"]
        ratio = f"{off / r['shipped']['median_s']:.1f}x" if off and "shipped" in r else "-"
        off_text = f"{off:.2f}" if off else "-"
        print(
            f"| {r['batch']} | {r['ddim_steps']} x {r['vlm_len']} | {r['floor_flops'] / 1e9:.1f} | "
            f"{r['floor_s_at_matmul_rate']:.2f} | {cells} | {off_text} | {ratio} |"
        )


if __name__ == "__main__":
    main(tyro.cli(Args))
