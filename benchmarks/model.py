"""The whole model: parameter count, `plan` latency against a hand FLOP floor, train step.

    python benchmarks/model.py                    # the run recorded in results/model.json
    python benchmarks/model.py --budget-s 300     # stop starting new plan cases after 300 s
    python benchmarks/model.py --batches 1 --steps 4 --no-train   # the 4 x 256 / 4 x 2800 rows

`plan` runs on the `paper` preset (d 256, K 64, 4 refiner layers, 12 DiT blocks, ViT-S/14
with registers and LoRA rank 32) with its image input reduced to one BEV-style view of
224 x 224 at patch 14 (256 patches): the release's 4 cameras at 1148 x 672 (3936 patches per
view) do not fit this CPU's time budget. The VLM context is 2800 x 1536 (the real cache) or
256 x 1536, bfloat16 as stored. Parameters are random (their values do not change the work).
Latency: jitted, compiled first, then one warm-up call and the median of `repeats` (>= 3)
calls (`benchmarks/common.median_time`). Cases run cheapest first; a case predicted to end
after `budget_s` is skipped and listed. The 2048^3 float32 matmul reference and the load
average are measured at the start and at the end of the run; the results JSON carries them
with the commit (`common.write_json`). Model construction is timed too: `nnx.eval_shape` of
the paper preset and `layers.jit_init` (one compiled initialiser) of the benchmarked model.

The FLOP floor counts only matmul / attention multiply-adds (2 FLOPs each) of the encoder,
the Chain, the DiT x N and the scorer, as written out in `plan_flops`; XLA's cost analysis of
the compiled `plan` is printed beside it; XLA counts the body of a loop (the DDIM
`fori_loop`, the AR `scan`s) once, not once per iteration, so its count is below the
floor. `plan`'s N is a traced argument (`max_steps` = the largest N): one compilation per
(B, L) serves both N. The train step is value_and_grad of
`cfjax.training.objectives.stage_two_loss` (fixed scorer targets, no online PDM) on the small
preset with a fake batch unless a data set exists at data/synth. Achieved FLOP/s is against
the mean of the two matmul references. Writes benchmarks/results/model.json.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import tyro
from flax import nnx

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from common import environment, matmul_reference, median_time, write_json  # noqa: E402

from cfjax.models import chainflow as cf  # noqa: E402
from cfjax.models.layers import count_params, jit_init  # noqa: E402
from cfjax.training.objectives import stage_two_loss  # noqa: E402

RESULTS = pathlib.Path(__file__).resolve().parent / "results" / "model.json"


@dataclasses.dataclass
class Args:
    batches: tuple[int, ...] = (1, 8)
    steps: tuple[int, ...] = (4, 12)
    vlm_lengths: tuple[int, ...] = (256, 2800)
    image_size: int = 224
    repeats: int = 3  # timed calls per case after one warm-up (>= 3)
    budget_s: float = 480.0  # no plan case starts that is predicted to end after this
    train_batch: int = 8
    train: bool = True  # time the train step (False: plan cases only)
    out: pathlib.Path = RESULTS


# --------------------------------------------------------------------------- FLOP floor


def _mha(q_tokens: int, kv_tokens: int, d: int, project_kv: bool = True) -> int:
    """Multiply-adds of one multi-head attention: q / out projections, k / v projections
    (if done here) and the QK^T and AV products (independent of the head count)."""
    out = 2 * q_tokens * d * d + 2 * q_tokens * kv_tokens * d
    return out + (2 * kv_tokens * d * d if project_kv else 0)


def _transformer_block(queries: int, context: int, d: int, mlp_ratio: int = 4) -> int:
    """`layers.TransformerBlock`: self-attention over the queries, cross-attention, MLP."""
    return _mha(queries, queries, d) + _mha(queries, context, d) + 2 * queries * d * mlp_ratio * d


def plan_flops(cfg: cf.ChainFlowConfig, batch: int, vlm_len: int, num_steps: int) -> dict:
    """Matmul FLOPs (2 per multiply-add) of `plan`, per part, for the whole batch."""
    enc, ch, fl, sc = cfg.encoder, cfg.chain, cfg.flow, cfg.scorer
    d, k, p = enc.d_model, ch.num_modes, ch.num_poses
    # Encoder, per view: patch embedding, depth x (qkv, proj, MLP, LoRA on q and v,
    # attention over all T tokens), scene-token projection.
    gh, gw = enc.grid
    patches = gh * gw
    t = patches + 1 + enc.num_registers + enc.num_scene_tokens
    w, r = enc.width, enc.lora_rank
    block = t * (3 * w * w + w * w + 2 * enc.mlp_ratio * w * w) + 2 * t * t * w
    block += 2 * t * 2 * w * r  # LoRA x A B on q and v
    per_view = patches * enc.patch_size**2 * enc.in_channels * w + enc.depth * block
    per_view += enc.num_scene_tokens * w * d
    encoder = per_view * enc.num_views
    n_scene = enc.num_output_tokens
    ego = 11 * d
    # Chain: per AR decoder, scene k / v once, time MLP over P, then P steps x K modes of
    # state embedding, cross-attention (q, out, QK, AV), FFN, control head, GRU (6 D^2).
    ar_step = (3 * d + d * d) + _mha(1, n_scene, d, project_kv=False) + 2 * d * ch.d_ffn
    ar_step += d * d + 2 * d + 6 * d * d
    ar = 2 * n_scene * d * d + 2 * p * d * d + p * k * ar_step
    chain = (ch.num_refiner_layers + 1) * ar
    chain += ch.num_refiner_layers * _transformer_block(k, n_scene, d)
    # DiT: context once per sample (VLM projection, k / v of every block); per step, the
    # condition (time and ego MLPs, adaLN of every block) and per mode the action encoder,
    # fusion, blocks (self-attention over P, cross-attention to L, FFN), output.
    q_tok = p * (2 if fl.use_proposal_tokens else 1)
    context = vlm_len * fl.vlm_dim * d + fl.num_blocks * 2 * vlm_len * d * d
    cond = d * 4 * d * 2 + 8 * fl.d_ffn + fl.d_ffn * d + fl.num_blocks * 9 * d * d + 2 * d * d
    dit_block = _mha(q_tok, q_tok, d) + _mha(q_tok, vlm_len, d, project_kv=False)
    dit_block += 2 * q_tok * d * fl.d_ffn
    per_mode = p * (3 * d + 2 * d * d + d * d + 2 * d * d) + fl.num_blocks * dit_block + p * d * 3
    dit_step = cond + k * per_mode
    # Scorer: position MLP per mode, layers over the K modes with the scene as context, heads.
    scorer = k * (3 * p * sc.d_ffn + sc.d_ffn * d)
    scorer += sc.num_layers * _transformer_block(k, n_scene, d) + k * 6 * (d * sc.d_ffn + sc.d_ffn)
    parts = {
        "encoder": encoder,
        "ego": ego,
        "chain": chain,
        "dit_context": context if cfg.use_flow else 0,
        "dit_steps": num_steps * dit_step if cfg.use_flow else 0,
        "scorer": scorer,
    }
    return {name: 2 * batch * v for name, v in parts.items()}


# --------------------------------------------------------------------------- helpers


def random_state(graphdef, abstract_state, seed: int = 0, std: float = 0.02):
    """Random parameters without running the initialisers (their values do not matter)."""
    rng = np.random.default_rng(seed)
    flat = [
        (path, var.replace(jnp.asarray(std * rng.standard_normal(var.shape), var.dtype)))
        for path, var in nnx.to_flat_state(abstract_state)
    ]
    return nnx.from_flat_state(flat)


def cost_flops(compiled) -> float | None:
    cost = compiled.cost_analysis()
    if isinstance(cost, list | tuple):
        cost = cost[0] if cost else None
    return float(cost["flops"]) if cost and "flops" in cost else None


def bench_config(image_size: int) -> cf.ChainFlowConfig:
    base = cf.ChainFlowConfig.paper()
    patch = base.encoder.patch_size
    enc = dataclasses.replace(
        base.encoder, image_size=(image_size // patch * patch,) * 2, num_views=1
    )
    return dataclasses.replace(base, encoder=enc)


def fake_plan_batch(cfg: cf.ChainFlowConfig, batch: int, vlm_len: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    enc = cfg.encoder
    images = rng.standard_normal((batch, enc.num_views, *enc.image_size, enc.in_channels))
    return {
        "images": jnp.asarray(images, jnp.float32),
        "ego_status": jnp.asarray(rng.standard_normal((batch, 11)), jnp.float32),
        "scene_id": jnp.arange(batch, dtype=jnp.int32),
        "vlm_hidden": jnp.asarray(
            rng.standard_normal((batch, vlm_len, cfg.flow.vlm_dim)), jnp.bfloat16
        ),
        "vlm_mask": jnp.ones((batch, vlm_len), bool),
    }


def train_batch(cfg: cf.ChainFlowConfig, batch: int) -> tuple[dict, str]:
    path = pathlib.Path("data/synth/train")
    if path.is_dir():
        from cfjax.data.loader import make_iterator

        it = make_iterator(str(path), batch, seed=0)
        return {k: jnp.asarray(v) for k, v in next(iter(it)).items()}, str(path)
    rng = np.random.default_rng(1)
    enc = cfg.encoder
    h = enc.image_size[0]
    expert = np.cumsum(rng.uniform(0, 2, (batch, 8, 3)) * [1.0, 0.1, 0.01], 1)
    return {
        "bev": jnp.asarray(rng.standard_normal((batch, enc.in_channels, h, h)), jnp.float32),
        "ego_status": jnp.asarray(rng.standard_normal((batch, 11)), jnp.float32),
        "scene_id": jnp.arange(batch, dtype=jnp.int32),
        "vlm_hidden": jnp.asarray(rng.standard_normal((batch, 32, cfg.flow.vlm_dim)), jnp.bfloat16),
        "vlm_mask": jnp.ones((batch, 32), bool),
        "expert": jnp.asarray(expert, jnp.float32),
        "expert_long": jnp.asarray(1.2 * expert, jnp.float32),
    }, "fake (no data set at data/synth)"


# --------------------------------------------------------------------------- main


def main(args: Args) -> dict:
    start = time.perf_counter()
    env_start = environment()
    ref_start = matmul_reference()
    load = env_start["load_average"]
    print(f"float32 2048^3 matmul: {ref_start['gflops']:.1f} GFLOP/s, load {load}")
    rate = ref_start["gflops"] * 1e9  # replaced by the mean of start and end below

    paper = cf.ChainFlowConfig.paper()
    t0 = time.perf_counter()
    paper_abstract = nnx.eval_shape(lambda: cf.ChainFlow(paper, rngs=nnx.Rngs(0)))
    construction = {"paper_eval_shape_s": time.perf_counter() - t0}
    paper_params = count_params(paper_abstract)
    cfg = bench_config(args.image_size)
    t0 = time.perf_counter()
    jax.block_until_ready(nnx.state(jit_init(lambda: cf.ChainFlow(cfg, rngs=nnx.Rngs(0)))))
    construction["benchmarked_jit_init_s"] = time.perf_counter() - t0
    print(f"construction: {construction}")
    abstract = nnx.eval_shape(lambda: cf.ChainFlow(cfg, rngs=nnx.Rngs(0)))
    bench_params = count_params(abstract)
    graphdef, abstract_state = nnx.split(abstract)
    state = random_state(graphdef, abstract_state)
    parts = {
        name: count_params(getattr(abstract, name))
        for name in ("encoder", "ego_encoder", "chain", "flow", "scorer")
    }
    print(f"paper preset (4 x 672 x 1148): {paper_params:,} parameters")
    print(f"benchmarked (1 x {args.image_size}^2): {bench_params:,} parameters {parts}")

    # Train step: value_and_grad of the stage-II loss on the small preset.
    train = None
    if args.train:
        small = cf.ChainFlowConfig.small(bev_channels=8)
        tabstract = nnx.eval_shape(lambda: cf.ChainFlow(small, rngs=nnx.Rngs(0)))
        tgraph, tstate_abstract = nnx.split(tabstract)
        tstate = random_state(tgraph, tstate_abstract, seed=1)
        tbatch, source = train_batch(small, args.train_batch)

        def loss(s, batch, key):
            return stage_two_loss(nnx.merge(tgraph, s), batch, key, online_targets=False)[0]

        step = jax.jit(jax.value_and_grad(loss))
        key = jax.random.key(0)
        t0 = time.perf_counter()
        tcompiled = step.lower(tstate, tbatch, key).compile()
        tcompile = time.perf_counter() - t0
        txla = cost_flops(tcompiled)
        timing = median_time(lambda: tcompiled(tstate, tbatch, key), repeats=5)
        tmed = timing["median_s"]
        train = {
            "preset": "small", "batch": args.train_batch, "data": source,
            "params": count_params(tabstract), **timing,
            "compile_s": tcompile, "xla_flops": txla,
            "achieved_flops_per_s": (txla or 0) / tmed,
            "fraction_of_matmul_rate": (txla or 0) / tmed / rate,
        }  # fmt: skip
        print(
            f"train step (stage II, small, B={args.train_batch}, {source}): {tmed * 1e3:.1f} ms, "
            f"compile {tcompile:.1f} s, XLA {(txla or 0) / 1e9:.2f} GFLOP/step, "
            f"{(txla or 0) / tmed / 1e9:.1f} GFLOP/s "
            f"({100 * (txla or 0) / tmed / rate:.1f}% of matmul)"
        )

    # N is traced (`max_steps`): one compilation per (B, L) serves every N.
    max_steps = max(args.steps)

    def plan_traced(s, batch, n):
        return cf.plan_module(nnx.merge(graphdef, s), batch, n, max_steps=max_steps)

    plan_jit = jax.jit(plan_traced)
    cases = [(b, n, L) for b in args.batches for n in args.steps for L in args.vlm_lengths]
    cases.sort(key=lambda c: sum(plan_flops(cfg, c[0], c[2], c[1]).values()))
    rows, skipped, compiled_for = [], [], {}
    for b, n, length in cases:
        floor = plan_flops(cfg, b, length, n)
        total = sum(floor.values())
        elapsed = time.perf_counter() - start
        # Predict the case's time from the last achieved rate (a third of the matmul rate
        # before any): warm-up and timed calls, plus a compilation like the last one for a
        # new (B, L).
        achieved = rows[-1]["achieved_flops_per_s"] if rows else rate / 3
        predicted = (args.repeats + 1) * total / achieved
        if (b, length) not in compiled_for:
            predicted += max((r["compile_s"] for r in rows), default=60.0)
        if elapsed + predicted > args.budget_s:
            reason = (
                f"predicted {predicted:.0f} s (floor / last achieved rate) would pass the "
                f"{args.budget_s:.0f} s budget at {elapsed:.0f} s"
            )
            skipped.append({"batch": b, "ddim_steps": n, "vlm_len": length, "reason": reason})
            print(f"skip B={b} N={n} L={length}: {reason}")
            continue
        batch = fake_plan_batch(cfg, b, length)
        steps = jnp.int32(n)
        compile_s = 0.0
        if (b, length) not in compiled_for:
            t0 = time.perf_counter()
            compiled_for[(b, length)] = plan_jit.lower(state, batch, steps).compile()
            compile_s = time.perf_counter() - t0
        compiled = compiled_for[(b, length)]
        xla = cost_flops(compiled)
        timing = median_time(lambda: compiled(state, batch, steps), repeats=args.repeats)  # noqa: B023
        med = timing["median_s"]
        row = {
            "batch": b, "ddim_steps": n, "vlm_len": length, **timing,
            "compile_s": compile_s, "floor_flops": total, "floor_parts": floor,
            "floor_s_at_matmul_rate": total / rate, "xla_flops_loop_bodies_once": xla,
            "achieved_flops_per_s": total / med, "fraction_of_matmul_rate": total / med / rate,
        }  # fmt: skip
        rows.append(row)
        print(
            f"plan B={b:2d} N={n:2d} L={length:5d}: {med * 1e3:9.1f} ms (x{args.repeats}), "
            f"compile {compile_s:5.1f} s, floor {total / 1e9:8.1f} GFLOP, XLA "
            f"{(xla or 0) / 1e9:8.1f} GFLOP, {total / med / 1e9:6.1f} GFLOP/s "
            f"({100 * total / med / rate:4.1f}% of matmul)"
        )

    ref_end = matmul_reference()
    rate = 0.5 * (ref_start["gflops"] + ref_end["gflops"]) * 1e9
    for r in rows:  # shares against the mean of the start and end references
        r["fraction_of_matmul_rate"] = r["achieved_flops_per_s"] / rate
        r["floor_s_at_matmul_rate"] = r["floor_flops"] / rate
    if train is not None:
        train["fraction_of_matmul_rate"] = train["achieved_flops_per_s"] / rate
    print(
        f"float32 2048^3 matmul at the end: {ref_end['gflops']:.1f} GFLOP/s, load {os.getloadavg()}"
    )
    result = {
        "load_average_start": env_start["load_average"],
        "load_average_end": [round(x, 2) for x in os.getloadavg()],
        "matmul_reference_start": ref_start,
        "matmul_reference_end": ref_end,
        "matmul_flops_per_s": rate,
        "construction": construction,
        "params": {"paper_preset": paper_params, "benchmarked": bench_params, "parts": parts},
        "plan_config": {
            "preset": "paper", "views": 1, "image_size": cfg.encoder.image_size,
            "patch_size": cfg.encoder.patch_size, "num_modes": cfg.num_modes,
            "dit_blocks": cfg.flow.num_blocks, "vlm_dim": cfg.flow.vlm_dim,
            "vlm_dtype": "bfloat16",
        },
        "plan": rows,
        "skipped": skipped,
        "train_step": train,
        "total_s": time.perf_counter() - start,
    }  # fmt: skip
    write_json("model", result, args.out)
    print_table(result)
    print(f"wrote {args.out} ({result['total_s']:.0f} s)")
    return result


def print_table(result: dict) -> None:
    rate = result["matmul_flops_per_s"]
    print(
        f"\n| B | N | L | plan ms | floor GFLOP | XLA GFLOP | floor ms @{rate / 1e9:.0f} GFLOP/s |"
    )
    print("|---|---|---|---|---|---|---|")
    for r in result["plan"]:
        print(
            f"| {r['batch']} | {r['ddim_steps']} | {r['vlm_len']} | {r['median_s'] * 1e3:.1f} | "
            f"{r['floor_flops'] / 1e9:.1f} | {(r['xla_flops_loop_bodies_once'] or 0) / 1e9:.1f} | "
            f"{r['floor_s_at_matmul_rate'] * 1e3:.1f} |"
        )
    for s in result["skipped"]:
        print(f"| {s['batch']} | {s['ddim_steps']} | {s['vlm_len']} | skipped: {s['reason']} |")


if __name__ == "__main__":
    main(tyro.cli(Args))
