"""Synthetic world benchmark: scene generation rate and loading rate.

    python benchmarks/world.py                      # 2,000 train scenes with 2 workers
    python benchmarks/world.py --train 20000        # the issue's full goal (< 5 min on 2 cores)

It also scores the expert and the stored reference of `pdm_scenes` test scenes with the PDM
score (`cfjax.metrics.pdm_score`) and reports the distribution (mean, share of perfect scores).

It also times the twin split (`--twin-pairs`, both scenes of a pair from one planning pass).

Writes benchmarks/results/world.json with the machine's load average beside the numbers:
the helpers of this project share 2 cores, so wall-clock rates depend on what else runs.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import tempfile
import time

import tyro

from cfjax.data import make_iterator
from cfjax.world import WorldConfig, generate_scenes
from cfjax.world.generate import GenerateArgs, generate_dataset


@dataclasses.dataclass
class Args:
    train: int = 2000
    workers: int = 2
    shard_size: int = 250
    batch_size: int = 32
    load_batches: int = 100
    single_scenes: int = 200
    twin_pairs: int = 50  # twin-split pairs timed in one process (0: skip)
    pdm_scenes: int = 256
    out: str = "benchmarks/results/world.json"


def expert_pdm(n: int, batch_size: int) -> dict:
    """PDM score of the expert and of the reference on test scenes 0 .. n-1."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from cfjax.data import PadConfig, pad_scene, to_pdm_scene
    from cfjax.metrics import pdm_score

    cfg = WorldConfig()
    records = generate_scenes(0, "test", range(n), cfg)
    score = jax.jit(pdm_score)
    out = {k: [] for k in ("expert", "reference", "scene_type")}
    subs = {k: [] for k in ("nc", "dac", "ttc", "ep", "comfort")}
    for lo in range(0, n - batch_size + 1, batch_size):
        padded = [pad_scene(r, PadConfig(), cfg.bev.size) for r in records[lo : lo + batch_size]]
        batch = {k: jnp.asarray(np.stack([p[k] for p in padded])) for k in padded[0]}
        cands = jnp.stack([batch["expert"], batch["reference"]], 1)
        res = score(to_pdm_scene(batch), cands)
        out["expert"].append(np.asarray(res.pdms[:, 0]))
        out["reference"].append(np.asarray(res.pdms[:, 1]))
        out["scene_type"].append(np.asarray(batch["scene_type"]))
        for k in subs:
            subs[k].append(np.asarray(getattr(res, k)[:, 0]))
    expert, ref = np.concatenate(out["expert"]), np.concatenate(out["reference"])
    types = np.concatenate(out["scene_type"])
    from cfjax.world import SCENE_TYPES

    return {
        "scenes": int(expert.size),
        "expert_pdms_mean": float(expert.mean()),
        "expert_share_pdms_1": float((expert >= 1 - 1e-6).mean()),
        "expert_share_pdms_ge_0.9": float((expert >= 0.9).mean()),
        "expert_submetric_means": {k: float(np.concatenate(v).mean()) for k, v in subs.items()},
        "expert_pdms_by_type": {
            t: float(expert[types == i].mean()) for i, t in enumerate(SCENE_TYPES)
        },
        "reference_pdms_mean": float(ref.mean()),
        "reference_share_pdms_1": float((ref >= 1 - 1e-6).mean()),
    }


def main(args: Args) -> dict:
    result: dict = {"machine": platform.processor() or platform.machine(),
                    "cpus": os.cpu_count()}  # fmt: skip
    cfg = WorldConfig()
    enc = cfg.encoder()
    generate_scenes(0, "train", range(3), cfg, enc)  # warm caches
    load0 = os.getloadavg()[0]
    t_wall, t_cpu = time.perf_counter(), time.process_time()
    generate_scenes(0, "train", range(args.single_scenes), cfg, enc)
    wall, cpu = time.perf_counter() - t_wall, time.process_time() - t_cpu
    result["single_process"] = {
        "scenes": args.single_scenes,
        "scenes_per_s_wall": args.single_scenes / wall,
        "cpu_ms_per_scene": 1e3 * cpu / args.single_scenes,
        "load_average_before": load0,
    }
    if args.twin_pairs:
        import cfjax.world.generator as gen_mod

        if hasattr(gen_mod, "TWIN_SPLIT"):  # absent in schema-v1 versions
            t_wall, t_cpu = time.perf_counter(), time.process_time()
            generate_scenes(0, gen_mod.TWIN_SPLIT, range(2 * args.twin_pairs), cfg, enc)
            wall, cpu = time.perf_counter() - t_wall, time.process_time() - t_cpu
            result["twin_split"] = {
                "pairs": args.twin_pairs,
                "scenes_per_s_wall": 2 * args.twin_pairs / wall,
                "cpu_ms_per_scene": 1e3 * cpu / (2 * args.twin_pairs),
            }
    with tempfile.TemporaryDirectory() as tmp:
        load0 = os.getloadavg()[0]
        t0 = time.perf_counter()
        gen = GenerateArgs(out=tmp, train=args.train, test=0, shard_size=args.shard_size,
                           workers=args.workers)  # fmt: skip
        manifest = generate_dataset(gen)
        wall = time.perf_counter() - t0
        cpu = manifest["splits"]["train"]["worker_cpu_seconds"]
        size = sum(os.path.getsize(os.path.join(tmp, "train", f))
                   for f in os.listdir(os.path.join(tmp, "train")))  # fmt: skip
        result["generate_command"] = {
            "scenes": args.train,
            "workers": args.workers,
            "seconds": wall,
            "scenes_per_s": args.train / wall,
            "projected_seconds_for_20000": 20000 / (args.train / wall),
            "worker_cpu_ms_per_scene": 1e3 * cpu / args.train,
            "projected_seconds_for_20000_on_2_free_cores": 20000 * cpu / args.train / 2,
            "bytes_per_scene": size / args.train,
            "load_average_before": load0,
            "load_average_after": os.getloadavg()[0],
        }
        for threads in (0, 2):
            it = make_iterator(os.path.join(tmp, "train"), args.batch_size, seed=0,
                               num_threads=threads)  # fmt: skip
            next(it)
            t0 = time.perf_counter()
            for _ in range(args.load_batches):
                next(it)
            wall = time.perf_counter() - t0
            result[f"load_threads{threads}"] = {
                "batch_size": args.batch_size,
                "batches_per_s": args.load_batches / wall,
                "scenes_per_s": args.load_batches * args.batch_size / wall,
            }
    if args.pdm_scenes:
        result["pdm"] = expert_pdm(args.pdm_scenes, args.batch_size)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump(result, fh, indent=2)
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main(tyro.cli(Args))
