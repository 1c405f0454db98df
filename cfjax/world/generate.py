"""Write a synthetic data set to disk, with a progress bar.

    python -m cfjax.world.generate --out data/synth --train 20000 --test 2000 --seed 0

Layout: OUT/manifest.json, OUT/<split>/shard_00000.cfs, ... (format: `cfjax.data.shards`).
Scene i of a split depends only on (seed, split, i), so any worker count gives the same files.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import os
import time

import numpy as np
import tyro
from tqdm import tqdm

from cfjax.data.schema import SCHEMA_VERSION
from cfjax.data.shards import write_shard
from cfjax.world.bev import CHANNELS, BevConfig
from cfjax.world.generator import WorldConfig, generate_scenes
from cfjax.world.scenes import SCENE_TYPES


@dataclasses.dataclass
class GenerateArgs:
    """Synthetic driving world -> shards."""

    out: str = "data/synth"  # output folder (manifest.json, train/, test/)
    train: int = 20000  # training scenes
    test: int = 2000  # test scenes
    seed: int = 0  # data-set seed; scene i of a split depends only on (seed, split, i)
    shard_size: int = 500  # scenes per shard file
    workers: int = 2  # processes
    vlm_dim: int = 64  # width D of the VLM stand-in hidden states (1536 = ReCogDrive's)
    bev_size: int = 64  # BEV raster pixels per side
    bev_resolution: float = 1.0  # metres per BEV pixel
    reference_selector: str = "simple"  # "pdm": pick the reference with the PDM score (slow)
    overwrite: bool = False  # replace existing shards of a split


def _job(args):
    out_dir, split, shard, lo, hi, seed, cfg_dict = args
    cpu0 = time.process_time()
    cfg = WorldConfig.from_dict(cfg_dict)
    records = generate_scenes(seed, split, range(lo, hi), cfg)
    path = os.path.join(out_dir, f"shard_{shard:05d}.cfs")
    meta = {"world": cfg_dict, "seed": seed, "split": split, "bev_channels": list(CHANNELS)}
    write_shard(path, records, meta)
    types = np.bincount([int(r["scene_type"]) for r in records], minlength=len(SCENE_TYPES))
    attempts = int(sum(int(r["attempts"]) for r in records))
    return hi - lo, types.tolist(), attempts, time.process_time() - cpu0


def generate_dataset(args: GenerateArgs) -> dict:
    """Generate every split; returns the manifest (also written to OUT/manifest.json)."""
    cfg = WorldConfig(
        bev=BevConfig(args.bev_size, args.bev_resolution),
        vlm_dim=args.vlm_dim,
        reference_selector=args.reference_selector,
    )
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "seed": args.seed,
        "world": cfg.to_dict(),
        "bev_channels": list(CHANNELS),
        "splits": {},
    }
    # Workers only run numpy unless the PDM selector (JAX, which must not be forked) is on.
    use_fork = "fork" in mp.get_all_start_methods() and cfg.reference_selector == "simple"
    ctx = mp.get_context("fork" if use_fork else "spawn")
    for split, count in (("train", args.train), ("test", args.test)):
        if count <= 0:
            continue
        out_dir = os.path.join(args.out, split)
        if os.path.isdir(out_dir) and os.listdir(out_dir) and not args.overwrite:
            raise FileExistsError(f"{out_dir} is not empty; pass --overwrite to replace it")
        os.makedirs(out_dir, exist_ok=True)
        for old in os.listdir(out_dir):
            if old.endswith(".cfs"):
                os.remove(os.path.join(out_dir, old))
        bounds = list(range(0, count, args.shard_size)) + [count]
        jobs = [
            (out_dir, split, k, lo, hi, args.seed, cfg.to_dict())
            for k, (lo, hi) in enumerate(zip(bounds[:-1], bounds[1:]))
        ]
        start = time.perf_counter()
        types = np.zeros(len(SCENE_TYPES), np.int64)
        attempts = 0
        cpu = 0.0
        with tqdm(total=count, desc=f"{split}", unit="scene") as bar:
            if args.workers > 1:
                with ctx.Pool(args.workers) as pool:
                    for n, t, a, c in pool.imap_unordered(_job, jobs):
                        types += t
                        attempts += a
                        cpu += c
                        bar.update(n)
            else:
                for job in jobs:
                    n, t, a, c = _job(job)
                    types += t
                    attempts += a
                    cpu += c
                    bar.update(n)
        seconds = time.perf_counter() - start
        manifest["splits"][split] = {
            "scenes": count,
            "shards": len(jobs),
            "seconds": round(seconds, 2),
            "worker_cpu_seconds": round(cpu, 2),
            "scene_types": dict(zip(SCENE_TYPES, types.tolist())),
            "mean_attempts": attempts / count,
        }
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "manifest.json"), "w") as fh:
        json.dump(manifest, fh, indent=2)
    return manifest


def main() -> None:
    manifest = generate_dataset(tyro.cli(GenerateArgs))
    print(json.dumps(manifest["splits"], indent=2))


if __name__ == "__main__":
    main()
