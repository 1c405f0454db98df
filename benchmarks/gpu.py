"""One short benchmark for an accelerator machine: the three numbers that decide training and
planning cost, on whatever device JAX finds.

    python benchmarks/gpu.py                 # full size (meant for a GPU: < 5 min on one H100)
    python benchmarks/gpu.py --reduced       # tiny sizes: what the test runs on CPU

Rows:
1. the stage-II train step with online PDM targets (the scorer's targets computed by the JAX
   PDM score inside the step), paper preset, batch 8 x K 64 candidates, float32 then bfloat16
   compute (parameters stay float32);
2. `plan` of the paper heads at 4 DDIM steps x 2800 VLM tokens (bfloat16 as stored), batch
   1 and 8, random parameters (their values do not change the work);
3. `pdm_score` of 64 scenes x 64 candidates on synthetic-world scenes.

Each row: compile seconds, one warm-up call, then the median of >= 3 timed calls, the device
memory peak where the backend keeps it (None on CPU), and the matmul reference of the same
run. The paper preset reads one 64 x 64 BEV raster (8-pixel patches) in the train step and
one 224 x 224 view in `plan`, not the release's 4 cameras at 1148 x 672. Writes
benchmarks/results/gpu.json (or --out).
"""

from __future__ import annotations

import dataclasses
import pathlib
import sys
import tempfile
import time

import jax
import tyro
from flax import nnx

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import common  # noqa: E402
import model as model_bench  # noqa: E402
import pdm_score as pdm_bench  # noqa: E402
import train as train_bench  # noqa: E402

from cfjax.experiments.configs import get_config, tiny_model  # noqa: E402
from cfjax.models import chainflow as cf  # noqa: E402
from cfjax.training import pipeline  # noqa: E402


@dataclasses.dataclass
class Args:
    reduced: bool = False
    """Tiny model, batch 2, 64 VLM tokens, 4 x 8 PDM candidates, float32 train step only:
    for the CPU test."""
    repeats: int = 3
    """Timed calls per row (after one warm-up)."""
    out: pathlib.Path | None = None
    """Results JSON (default benchmarks/results/gpu.json, or gpu_reduced.json)."""


@dataclasses.dataclass(frozen=True)
class Sizes:
    preset: str
    train_batch: int
    plan_batches: tuple[int, ...]
    plan_vlm_len: int
    plan_steps: int
    pdm_scenes: int
    pdm_candidates: int
    data_scenes: int
    train_dtypes: tuple[str, ...]


FULL = Sizes("paper", 8, (1, 8), 2800, 4, 64, 64, 64, ("float32", "bfloat16"))
# The reduced run skips the bfloat16 train step: on CPU its compile (the PDM score inside the
# step) costs minutes, and bfloat16 training is covered by tests/test_bf16.py.
REDUCED = Sizes("tiny", 2, (1, 2), 64, 2, 4, 8, 8, ("float32",))


def _dataset(sizes: Sizes, folder: pathlib.Path):
    config = get_config("debug")
    data = dataclasses.replace(
        config.data,
        path=str(folder / "synth"),
        synthetic=True,
        train_scenes=sizes.data_scenes,
        test_scenes=max(4, sizes.data_scenes // 4),
    )
    config = dataclasses.replace(config, data=data)
    return config, pipeline.ensure_dataset(config.data)


def train_rows(sizes: Sizes, config, manifest, repeats: int) -> list[dict]:
    train_bench.PRESETS.setdefault("tiny", tiny_model)
    rows = []
    for dtype in sizes.train_dtypes:
        row = train_bench.bench(
            config, manifest, sizes.preset, 2, sizes.train_batch, True, repeats, dtype
        )
        row["memory_peak_mib"] = common.memory_peak_mib()
        rows.append(row)
        print(
            f"train step  {sizes.preset:6} {dtype:9} B={sizes.train_batch} online PDM: "
            f"{1e3 * row['step_s_median']:9.1f} ms  (compile {row['compile_s']:.1f} s, "
            f"peak {row['memory_peak_mib']} MiB)",
            flush=True,
        )
    return rows


def _plan_config(sizes: Sizes) -> cf.ChainFlowConfig:
    if sizes.preset == "paper":
        return model_bench.bench_config(224)
    base = tiny_model()
    enc = dataclasses.replace(base.encoder, image_size=(32, 32), num_views=1, in_channels=3)
    return dataclasses.replace(
        base,
        encoder=enc,
        flow=dataclasses.replace(base.flow, vlm_dim=64),
        scorer=dataclasses.replace(base.scorer, vlm_dim=64),
    )


def plan_rows(sizes: Sizes, repeats: int) -> list[dict]:
    cfg = _plan_config(sizes)
    abstract = nnx.eval_shape(lambda: cf.ChainFlow(cfg, rngs=nnx.Rngs(0)))
    graphdef, abstract_state = nnx.split(abstract)
    state = model_bench.random_state(graphdef, abstract_state)
    steps = sizes.plan_steps

    def plan(s, batch):
        return cf.plan_module(nnx.merge(graphdef, s), batch, steps, check=False).trajectory

    rows = []
    for b in sizes.plan_batches:
        batch = model_bench.fake_plan_batch(cfg, b, sizes.plan_vlm_len)
        t0 = time.perf_counter()
        compiled = jax.jit(plan).lower(state, batch).compile()
        compile_s = time.perf_counter() - t0
        timing = common.median_time(lambda: compiled(state, batch), repeats=repeats)  # noqa: B023
        floor = sum(model_bench.plan_flops(cfg, b, sizes.plan_vlm_len, steps).values())
        row = {
            "batch": b, "ddim_steps": steps, "vlm_len": sizes.plan_vlm_len,
            "compile_s": compile_s, **timing, "floor_flops": floor,
            "achieved_flops_per_s": floor / timing["median_s"],
            "memory_peak_mib": common.memory_peak_mib(),
        }  # fmt: skip
        rows.append(row)
        print(
            f"plan        {sizes.preset:6} B={b} N={steps} L={sizes.plan_vlm_len}: "
            f"{1e3 * timing['median_s']:9.1f} ms  (compile {compile_s:.1f} s, "
            f"{floor / timing['median_s'] / 1e9:.1f} GFLOP/s)",
            flush=True,
        )
    return rows


def pdm_row(sizes: Sizes, repeats: int) -> dict:
    from cfjax.metrics.pdm import pdm_score

    scene, cands, _, _ = pdm_bench.world_batch(sizes.pdm_scenes, sizes.pdm_candidates, seed=0)
    row = pdm_bench.time_scores({"pdm_score": pdm_score}, scene, cands, repeats)["pdm_score"]
    row.pop("pdms", None)
    row.pop("fields", None)  # per-candidate arrays: not for the JSON
    row.update(
        scenes=sizes.pdm_scenes, candidates=sizes.pdm_candidates,
        memory_peak_mib=common.memory_peak_mib(),
    )  # fmt: skip
    print(
        f"pdm_score   {sizes.pdm_scenes} x {sizes.pdm_candidates}: "
        f"{1e3 * row['median_s']:9.1f} ms  ({row['candidates_per_s']:,.0f} candidates/s, "
        f"compile {row['compile_s']:.1f} s)",
        flush=True,
    )
    return row


def main(args: Args) -> dict:
    sizes = REDUCED if args.reduced else FULL
    dev = jax.devices()[0]
    print(f"device: {getattr(dev, 'device_kind', dev)} ({jax.default_backend()}), sizes {sizes}")
    ref = common.matmul_reference()
    print(f"float32 2048^3 matmul: {ref['gflops']:.1f} GFLOP/s", flush=True)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="cfjax_gpu_bench_") as tmp:
        config, manifest = _dataset(sizes, pathlib.Path(tmp))
        train = train_rows(sizes, config, manifest, args.repeats)
    plan = plan_rows(sizes, args.repeats)
    pdm = pdm_row(sizes, args.repeats)
    result = {
        "sizes": dataclasses.asdict(sizes),
        "matmul_reference_start": ref,
        "matmul_reference_end": common.matmul_reference(),
        "train_step": train,
        "plan": plan,
        "pdm_score": pdm,
        "wall_s": time.perf_counter() - start,
    }
    name = "gpu_reduced" if args.reduced else "gpu"
    path = common.write_json(name, result, args.out)
    print(f"wrote {path} ({result['wall_s']:.0f} s)")
    return result


if __name__ == "__main__":
    main(tyro.cli(Args))
