"""Time the OFFICIAL PyTorch ChainFlow-VLA planning heads at the paper size on a CPU.

    /tmp/navsim_env2/bin/python benchmarks/official_heads.py --repo /tmp/offh/ChainFlow-VLA \
        --settings 4x256 12x256 4x2800 --batch 1 --repeats 3 --out /tmp/official_heads.json

Needs a torch Python (not cfjax's .venv) with the release's `diffusers==0.36.0` and
`pytorch-lightning` (its logger helper imports it), and a checkout of the official release
(AFARI-Research/ChainFlow-VLA) at --repo; its modules are imported from there, not copied.

What is timed: everything after the image encoder, glued as in the release's
`ChainFlowVLAModel.forward` (`chainflow_vla_model.py`): ego token = `hist_encoding`
Linear(11, D); `TrajectoryDecoder` (5 AR decoders, 4 refiner layers, 12-block DiT with the
diffusers DDIM scheduler) and `ScoreDecoder`, then the argmax selection. The sizes come from
the release's stage-2 agent YAML (d 256, K 64, 8 poses, VLM width 1536); the scene tokens are
(B, 4 views x 16, D) as the 4-camera image encoder gives them. Weights: the release's own
initialisation, seeded; inputs random, float32, eval mode, torch.inference_mode. The DDIM step
count is set as the release sets it, through the config field `diffusion_num_inference_steps`
(read when the DiT is built; `set_timesteps` is called with it on every forward).

Each setting "NxL" (DDIM steps x VLM tokens): one warm-up call, then `--repeats` timed calls
(time.perf_counter); median / min / max are written as JSON to --out, with the torch version,
its thread count (left at torch's default), the load average at start and end, the parameter
count and the release commit (if the checkout is a git work tree, else "unknown").
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import time
import types

AGENT_YAML = "navsim/planning/script/config/common/agent/chainflow_vla_stage2.yaml"
NUM_CAMS = 4  # cam_f0, cam_l0, cam_r0, cam_b0 are the cameras enabled in the stage-2 YAML


def parse_setting(text: str) -> tuple[int, int]:
    try:
        n, length = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise SystemExit(f"--settings: {text!r} is not 'NxL' (e.g. 4x2800)") from None
    if n < 1 or length < 1:
        raise SystemExit(f"--settings: {text!r}: N and L must be >= 1")
    return n, length


def import_official(repo: pathlib.Path):
    if not (repo / "navsim/agents/chainflow_vla").is_dir():
        raise SystemExit(
            f"--repo {repo}: no navsim/agents/chainflow_vla there (official checkout?)"
        )
    sys.path.insert(0, str(repo))
    try:
        import diffusers  # noqa: F401  (the DiT imports it lazily, at construction)
        import torch
        import yaml
        from navsim.agents.chainflow_vla.decoders.decoder_score.score import ScoreDecoder
        from navsim.agents.chainflow_vla.decoders.decoder_traj import TrajectoryDecoder
    except ImportError as exc:
        raise SystemExit(
            f"official_heads.py: cannot import module {exc.name!r} ({exc}); install it in this "
            "Python (e.g. pip install diffusers==0.36.0 pytorch-lightning==2.4.0)"
        ) from None
    return torch, yaml, TrajectoryDecoder, ScoreDecoder


def repo_commit(repo: pathlib.Path) -> str:
    try:
        out = subprocess.run(
            ["git", "-C", str(repo), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    sha = out.stdout.strip()
    return sha if out.returncode == 0 and len(sha) == 40 else "unknown"


def build_heads(torch, TrajectoryDecoder, ScoreDecoder, config, seed: int):
    """hist_encoding, TrajectoryDecoder, ScoreDecoder, as `ChainFlowVLAModel.__init__` has them."""
    torch.manual_seed(seed)
    heads = torch.nn.ModuleDict(
        {
            "hist_encoding": torch.nn.Linear(11, config.tf_d_model),  # full_history_status false
            "trajectory_decoder": TrajectoryDecoder(config),
            "score_decoder": ScoreDecoder(config),
        }
    )
    return heads.eval()


def plan(heads, scene, ego_status_last, vlm_hidden, scenario_tokens):
    """The body of `ChainFlowVLAModel.forward` after `scene_encoder`'s image backbone."""
    import torch

    ego_token = heads["hist_encoding"](ego_status_last)[:, None]
    out = heads["trajectory_decoder"](
        ego_token=ego_token,
        scene_features=scene,
        ego_status_last=ego_status_last,
        vlm_hidden_state=vlm_hidden,
        scenario_token=scenario_tokens,
    )
    score = heads["score_decoder"](
        proposals=out["proposals"], scene_features=scene, ego_token=ego_token,
        vlm_hidden_state=vlm_hidden,
    )  # fmt: skip
    selected = torch.argmax(score["pdm_score"], dim=1)
    return out["proposals"][torch.arange(selected.shape[0]), selected]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--repo", type=pathlib.Path, required=True, help="official ChainFlow-VLA work tree"
    )
    ap.add_argument("--settings", nargs="+", default=["4x256", "12x256", "4x2800"])
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=pathlib.Path, default=None)
    args = ap.parse_args()
    if args.repeats < 3:
        raise SystemExit(f"--repeats {args.repeats}: at least 3 wanted (median)")
    settings = [parse_setting(s) for s in args.settings]
    repo = args.repo.resolve()
    load_start = os.getloadavg()
    torch, yaml, TrajectoryDecoder, ScoreDecoder = import_official(repo)

    agent_cfg = yaml.safe_load((repo / AGENT_YAML).read_text())["config"]
    base = types.SimpleNamespace(**agent_cfg)
    d, k, vlm_dim = base.tf_d_model, base.proposal_num, base.diffusion_vlm_hidden_dim
    n_scene = NUM_CAMS * base.num_scene_tokens
    b = args.batch

    gen = torch.Generator().manual_seed(args.seed)
    ego_status_last = torch.randn(b, 11, generator=gen)
    scene = torch.randn(b, n_scene, d, generator=gen)
    scenario_tokens = [f"bench{i:04d}" for i in range(b)]  # seeds the eval noise, as in the release

    threads = torch.get_num_threads()
    print(f"torch {torch.__version__}, {threads} threads, load {load_start}", flush=True)
    rows, param_count, param_parts = [], None, None
    for n, length in settings:
        config = types.SimpleNamespace(**{**vars(base), "diffusion_num_inference_steps": n})
        heads = build_heads(torch, TrajectoryDecoder, ScoreDecoder, config, args.seed)
        param_parts = {name: sum(p.numel() for p in m.parameters()) for name, m in heads.items()}
        param_count = sum(param_parts.values())
        vlm_hidden = torch.randn(b, length, vlm_dim, generator=gen)
        with torch.inference_mode():
            t0 = time.perf_counter()
            plan(heads, scene, ego_status_last, vlm_hidden, scenario_tokens)  # warm-up
            warmup = time.perf_counter() - t0
            times = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                plan(heads, scene, ego_status_last, vlm_hidden, scenario_tokens)
                times.append(time.perf_counter() - t0)
        row = {
            "ddim_steps": n, "vlm_len": length, "batch": b, "median_s": statistics.median(times),
            "min_s": min(times), "max_s": max(times), "times_s": times, "warmup_s": warmup,
            "load_average": [round(v, 2) for v in os.getloadavg()],
        }  # fmt: skip
        rows.append(row)
        print(
            f"official B={b} {n}x{length}: median {row['median_s']:.3f} s "
            f"(min {row['min_s']:.3f}, max {row['max_s']:.3f}, warm-up {warmup:.3f}), "
            f"{param_count:,} params, load {row['load_average'][0]}",
            flush=True,
        )

    result = {
        "what": "official ChainFlow-VLA heads (hist_encoding + TrajectoryDecoder + ScoreDecoder), "
        "paper size, float32, eval, random weights and inputs",
        "repo": str(repo), "commit": repo_commit(repo), "agent_yaml": AGENT_YAML,
        "torch": torch.__version__, "num_threads": threads,
        "load_average_start": [round(v, 2) for v in load_start],
        "load_average_end": [round(v, 2) for v in os.getloadavg()],
        "param_count": param_count, "param_parts": param_parts,
        "sizes": {"d_model": d, "modes": k, "scene_tokens": n_scene, "vlm_dim": vlm_dim,
                  "ar_decoders": base.ref_num + 1, "refiner_layers": base.ref_num,
                  "dit_blocks": base.diffusion_num_layers, "scorer_layers": base.scorer_ref_num,
                  "poses": base.num_poses},
        "rows": rows,
    }  # fmt: skip
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
