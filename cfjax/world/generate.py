"""Write a synthetic data set to disk, with a progress bar.

    python -m cfjax.world.generate --out data/synth --train 20000 --test 2000 --seed 0
    python -m cfjax.world.generate ... --twin 200            # + OUT/twin: 200 twin pairs

Layout: OUT/manifest.json, OUT/<split>/shard_00000.cfs, ... (format: `cfjax.data.shards`).
Scene i of a split depends only on (seed, split, i), so any worker count gives the same files.

Nothing of an existing data set is touched without `--overwrite`, and `--overwrite` replaces
the whole set: everything is written into the sibling folder OUT.partial-<pid> (manifest last,
so a folder without one is incomplete) and only then swapped in for OUT. An interrupted run
therefore leaves the old set as it was (plus the partial folder, which nothing reads).
"""

from __future__ import annotations

import dataclasses
import errno
import glob
import json
import math
import multiprocessing as mp
import os
import shutil
import sys
import time
import warnings

import numpy as np
import tyro
from tqdm import tqdm

from cfjax.data.schema import SCHEMA_VERSION
from cfjax.data.shards import write_shard
from cfjax.world.bev import CHANNELS, BevConfig
from cfjax.world.generator import SPLITS, TWIN_SPLIT, WorldConfig, generate_scenes
from cfjax.world.scenes import FACTS, SCENE_TYPES

GENERATOR = "cfjax.world.generate"  # the manifest's "generator": what --overwrite may replace
MAX_BEV_SIZE = 1024  # pixels per side; a larger raster is a typo, not a data set


@dataclasses.dataclass
class GenerateArgs:
    """Synthetic driving world -> shards."""

    out: str = "data/synth"  # output folder (manifest.json, train/, test/)
    train: int = 20000  # training scenes (>= 0; --train and --test not both 0)
    test: int = 2000  # test scenes (>= 0)
    twin: int = 0  # twin pairs (>= 0): OUT/twin holds 2 scenes per pair, fact on / off
    twin_facts: tuple[str, ...] = FACTS  # facts the pairs cycle through (each has a twin)
    seed: int = 0  # data-set seed (>= 0); scene i of a split depends only on (seed, split, i)
    shard_size: int = 500  # scenes per shard file
    workers: int = 2  # processes
    vlm_dim: int = 64  # VLM stand-in width D, a multiple of 4 (1536 = ReCogDrive's)
    bev_size: int = 64  # BEV raster pixels per side
    bev_resolution: float = 1.0  # metres per BEV pixel
    reference_selector: str = "simple"  # "pdm": pick the reference with the PDM score (slow)
    overwrite: bool = False  # replace the whole existing data set at --out


def check_args(args: GenerateArgs) -> WorldConfig:
    """Raise ValueError naming the option for any value out of range; returns the world."""

    def need(ok: bool, option: str, value, wanted: str) -> None:
        if not ok:
            raise ValueError(f"generate: --{option} {value!r}: wanted {wanted}")

    def is_int(v) -> bool:
        return isinstance(v, (int, np.integer)) and not isinstance(v, bool)

    need(isinstance(args.out, str) and args.out.strip() != "", "out", args.out, "a folder path")
    for option in ("train", "test", "twin"):
        value = getattr(args, option)
        need(is_int(value) and value >= 0, option, value, "a scene count >= 0")
    if args.train == 0 and args.test == 0 and args.twin == 0:
        raise ValueError("generate: --train 0, --test 0 and --twin 0: nothing to generate; ask "
                         "for at least one scene")  # fmt: skip
    facts = args.twin_facts
    need(isinstance(facts, (tuple, list)) and len(facts) > 0 and not isinstance(facts, str),
         "twin-facts", facts, f"one or more of {' '.join(FACTS)}")  # fmt: skip
    for fact in facts:
        need(fact in FACTS, "twin-facts", fact, f"a fact with a twin, one of {' '.join(FACTS)}")
    need(len(set(facts)) == len(facts), "twin-facts", facts, "each fact at most once")
    need(is_int(args.seed) and args.seed >= 0, "seed", args.seed, "an integer >= 0")
    need(is_int(args.shard_size) and args.shard_size >= 1, "shard-size", args.shard_size, ">= 1")
    need(is_int(args.workers) and args.workers >= 1, "workers", args.workers, ">= 1")
    heads = WorldConfig.vlm_heads
    need(is_int(args.vlm_dim) and args.vlm_dim >= heads and args.vlm_dim % heads == 0,
         "vlm-dim", args.vlm_dim, f"a positive multiple of {heads} (the text encoder's "
         "attention heads)")  # fmt: skip
    need(is_int(args.bev_size) and 1 <= args.bev_size <= MAX_BEV_SIZE, "bev-size",
         args.bev_size, f"pixels per side in [1, {MAX_BEV_SIZE}]")  # fmt: skip
    res = args.bev_resolution
    need(isinstance(res, (int, float)) and math.isfinite(res) and res > 0, "bev-resolution",
         res, "a finite number of metres per pixel > 0")  # fmt: skip
    need(args.reference_selector in ("simple", "pdm"), "reference-selector",
         args.reference_selector, "'simple' or 'pdm'")  # fmt: skip
    return WorldConfig(
        bev=BevConfig(int(args.bev_size), float(res)),
        vlm_dim=int(args.vlm_dim),
        reference_selector=args.reference_selector,
        twin_facts=tuple(facts),
    )


def _job(args):
    out_dir, split, shard, lo, hi, seed, cfg_dict = args
    cpu0 = time.process_time()
    cfg = WorldConfig.from_dict(cfg_dict)
    records = generate_scenes(seed, split, range(lo, hi), cfg)
    name = f"shard_{shard:05d}.cfs"
    meta = {"world": cfg_dict, "seed": seed, "split": split, "bev_channels": list(CHANNELS)}
    write_shard(os.path.join(out_dir, name), records, meta)
    types = np.bincount([int(r["scene_type"]) for r in records], minlength=len(SCENE_TYPES))
    attempts = int(sum(int(r["attempts"]) for r in records))
    return shard, hi - lo, types.tolist(), attempts, time.process_time() - cpu0


def _is_generated(manifest: dict) -> bool:
    """A manifest this generator wrote (older versions had no "generator" but a "world")."""
    if "generator" in manifest:
        return manifest["generator"] == GENERATOR
    return isinstance(manifest.get("world"), dict) and "vlm_layers" in manifest["world"]


def _check_target(out: str, overwrite: bool) -> None:
    """Refuse to touch an existing data set without --overwrite, and with it anything that
    is not a data set of this generator (a converted real set, a folder of other files)."""
    if not os.path.lexists(out):
        return
    if not os.path.isdir(out):
        raise FileExistsError(f"generate: --out {out} exists and is not a folder")
    entries = sorted(os.listdir(out))
    if not entries:
        return
    if not overwrite:
        raise FileExistsError(
            f"generate: {out} is not empty (it holds {', '.join(entries[:4])}); pass "
            "--overwrite to replace the whole data set, or choose another --out"
        )
    manifest_path = os.path.join(out, "manifest.json")
    try:
        with open(manifest_path) as fh:
            manifest = json.load(fh)
    except (OSError, ValueError) as err:
        raise FileExistsError(
            f"generate: --overwrite refuses to replace {out}: no readable manifest.json "
            f"({type(err).__name__}), so it is not known to be a data set of {GENERATOR}; "
            "delete or move it yourself, or choose another --out"
        ) from None
    if not isinstance(manifest, dict) or not _is_generated(manifest):
        raise FileExistsError(
            f"generate: --overwrite refuses to replace {out}: its manifest was not written by "
            f"{GENERATOR} (a converted data set?); delete or move it yourself, or choose "
            "another --out"
        )
    odd = [e for e in entries if e != "manifest.json" and e not in SPLITS]
    odd += [e for e in entries if e in SPLITS and not os.path.isdir(os.path.join(out, e))]
    for split in SPLITS:
        d = os.path.join(out, split)
        if os.path.isdir(d):
            odd += [os.path.join(split, f) for f in sorted(os.listdir(d)) if ".cfs" not in f]
    if odd:
        raise FileExistsError(
            f"generate: --overwrite refuses to replace {out}: it holds {', '.join(odd[:4])}, "
            "which a data set does not; move them away or choose another --out"
        )


def _swap_in(tmp: str, out: str, overwrite: bool) -> None:
    """Put the finished folder `tmp` at `out`, replacing what is there only if `overwrite`
    (without it a rename, which fails rather than replace a folder that filled meanwhile)."""
    if not overwrite:
        try:
            os.rename(tmp, out)
        except OSError as err:
            if err.errno in (errno.ENOTEMPTY, errno.EEXIST, errno.ENOTDIR):
                raise FileExistsError(f"generate: {out} was filled by someone else meanwhile; "
                                      "pass --overwrite to replace it") from None  # fmt: skip
            raise
        return
    if os.path.isdir(out) and os.listdir(out):
        old = f"{out}.replaced-{os.getpid()}"
        os.rename(out, old)
        try:
            os.rename(tmp, out)
        except BaseException:
            os.rename(old, out)  # never leave OUT missing
            raise
        shutil.rmtree(old)
    else:
        if os.path.isdir(out):
            os.rmdir(out)
        os.rename(tmp, out)


def _write_split(tmp: str, split: str, count: int, args: GenerateArgs, cfg: WorldConfig, ctx):
    out_dir = os.path.join(tmp, split)
    os.makedirs(out_dir)
    step = args.shard_size
    if split == TWIN_SPLIT:  # a pair never straddles two shards
        step = max(2, step + step % 2)
    bounds = list(range(0, count, step)) + [count]
    jobs = [
        (out_dir, split, k, lo, hi, args.seed, cfg.to_dict())
        for k, (lo, hi) in enumerate(zip(bounds[:-1], bounds[1:]))
    ]
    start = time.perf_counter()
    types = np.zeros(len(SCENE_TYPES), np.int64)
    attempts, cpu = 0, 0.0
    sizes = {}
    with tqdm(total=count, desc=f"{split}", unit="scene") as bar:
        if args.workers > 1:
            with ctx.Pool(args.workers) as pool:
                results = pool.imap_unordered(_job, jobs)
                for shard, n, t, a, c in results:
                    sizes[shard] = n
                    types += t
                    attempts += a
                    cpu += c
                    bar.update(n)
        else:
            for job in jobs:
                shard, n, t, a, c = _job(job)
                sizes[shard] = n
                types += t
                attempts += a
                cpu += c
                bar.update(n)
    return {
        "scenes": count,
        "shards": len(jobs),
        "files": {f"shard_{k:05d}.cfs": sizes[k] for k in sorted(sizes)},
        "seconds": round(time.perf_counter() - start, 2),
        "worker_cpu_seconds": round(cpu, 2),
        "scene_types": dict(zip(SCENE_TYPES, types.tolist())),
        "mean_attempts": attempts / count,
    }


def generate_dataset(args: GenerateArgs) -> dict:
    """Generate every split; returns the manifest (also written to OUT/manifest.json).

    Raises ValueError for an option out of range and FileExistsError when OUT holds anything
    and `overwrite` is off (or OUT is not a data set of this generator).
    """
    cfg = check_args(args)
    # The real path: a symlinked --out is replaced at its target, on the target's disk.
    out = os.path.realpath(args.out)
    _check_target(out, args.overwrite)
    manifest = {
        "generator": GENERATOR,
        "schema_version": SCHEMA_VERSION,
        "seed": args.seed,
        "world": cfg.to_dict(),
        "bev_channels": list(CHANNELS),
        "splits": {},
    }
    # Workers only run numpy unless the PDM selector (JAX, which must not be forked) is on.
    use_fork = "fork" in mp.get_all_start_methods() and cfg.reference_selector == "simple"
    ctx = mp.get_context("fork" if use_fork else "spawn")
    os.makedirs(os.path.dirname(out), exist_ok=True)
    stale = sorted(glob.glob(f"{glob.escape(out)}.partial-*"))
    if stale:
        warnings.warn(f"generate: {', '.join(stale)} left by an interrupted run (never read: "
                      "no manifest); delete them to free the space", stacklevel=2)  # fmt: skip
    tmp = f"{out}.partial-{os.getpid()}"
    if os.path.lexists(tmp):
        shutil.rmtree(tmp)
    os.makedirs(tmp)
    try:
        for split, count in (("train", args.train), ("test", args.test),
                             (TWIN_SPLIT, 2 * args.twin)):  # fmt: skip
            if count > 0:
                manifest["splits"][split] = _write_split(tmp, split, count, args, cfg, ctx)
        # The manifest goes last: a folder without one is incomplete (the loader refuses it).
        path = os.path.join(tmp, "manifest.json")
        with open(path + ".tmp", "w") as fh:
            json.dump(manifest, fh, indent=2)
        os.replace(path + ".tmp", path)
        _swap_in(tmp, out, args.overwrite)
    except BaseException as err:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(err, OSError) and err.errno in (errno.ENOSPC, errno.EDQUOT):
            free = shutil.disk_usage(os.path.dirname(out)).free / 2**20
            kept = f"the data set at {out} is untouched" if os.path.exists(out) else "nothing kept"
            raise OSError(err.errno, f"generate: no space left writing {tmp} ({free:.0f} MiB "
                          f"free on {os.path.dirname(out)}); {kept}") from None  # fmt: skip
        raise
    return manifest


def main() -> None:
    args = tyro.cli(GenerateArgs)
    try:
        manifest = generate_dataset(args)
    except (ValueError, FileExistsError, OSError) as err:
        # A bad option or a refused folder is the user's to fix: one line, no traceback.
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    print(json.dumps(manifest["splits"], indent=2))


if __name__ == "__main__":
    main()
