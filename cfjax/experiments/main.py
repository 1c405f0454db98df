"""The main job, `make train`: the whole method on the built-in synthetic world.

1. generate the synthetic data set if it is missing (data/synth): train, test and a twin
   split (pairs of scenes whose model inputs differ only in one semantic fact, which only the
   caption and so the VLM states carry);
2. stage I (Chain + scorer) with the `quickstart` config, then two stage IIs from it, of one
   network whose Flow cross-attends to the BEV scene tokens and the VLM hidden states
   together (`flow_context` "bev+vlm"): ChainFlow-VLA, and its BEV-only ablation (Table 3's
   "Chain + DiT"), trained and evaluated with the VLM states withheld (every VLM token masked
   out, `--data.withhold-vlm`). The two differ only in that input: same architecture, same
   initialisation, data order and noise; and one compiled train step and planner serve both
   (compiled once, ahead, beside stage I, and loaded from the compilation cache; with
   `--in-turn` the first stage II compiles it and the second loads it);
3. evaluate on the test split and on the twin split with the JAX PDM score and print two
   tables: constant-velocity baseline, Chain only (stage I), Chain + Flow (BEV), Chain + Flow
   (BEV + VLM). With one device in one process the rows after stage I (each stage II with its
   evaluation, and the baselines' evaluation) run side by side in threads (`run_tasks`;
   `--in-turn` runs them one after another, with the same tables). The test table adds the
   extended score's columns (traffic-light and closed-road compliance,
   `cfjax.metrics.extended`) beside the NAVSIM v1 PDMS; the twin table gives each method's
   decision accuracy per fact (a plan blind to the fact is right on at most half of the
   twin scenes: both twins of a pair see the same inputs).

Everything lands in runs/main (eval.json / eval_paired.json / eval.md for the test split,
eval_twin.* for the twin split, pictures/, timings.json; the two sub-runs bev_vlm/ and bev/
with config.json, per-stage metrics and checkpoints, each loadable with
`cfjax.load_planner`; stage I lives in bev_vlm/). Running it again resumes: finished stages are
loaded, not retrained; a changed config is refused (`--overwrite` starts over,
`--allow-config-change` continues anyway). `--seed N --run-dir runs/seedN` trains every
stage with another train seed on the same data set and evaluation noise, for the spread
between seeds.
Each method's row of a table also gives its PDMS minus the row above's, paired scene by
scene, with the standard error of that mean difference, marked when within 2 SE (the two
rows are not told apart by these scenes). Multi-host: CFJAX_DISTRIBUTED=1 and the variables
of `cfjax.experiments.launch`.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import json
import re
import sys
import threading
import time
import warnings
from collections.abc import Callable
from typing import Any

from cfjax.experiments.configs import get_config, with_model

METHODS = (
    "constant velocity",
    "Chain only (stage I)",
    "Chain + Flow (BEV)",
    "Chain + Flow (BEV + VLM)",
)
TWIN_SPLIT = "twin"
ROW_LABELS = {"bev_vlm": "BEV + VLM", "bev": "BEV"}


def rows_side_by_side() -> bool:
    """Whether the main job runs its rows (the two stage IIs, each with its evaluation, and
    the baselines' evaluation) in threads side by side: with one device in one process.

    Why: at the main job's shapes one train step keeps a CPU's cores only partly busy, and
    a compile keeps one; two rows side by side fill the cores. Not with several devices or
    processes: every device and process must then meet each collective in the same order,
    which threads do not promise."""
    import jax

    return jax.process_count() == 1 and jax.local_device_count() == 1


def compile_ahead(lower: Callable[..., Any], *args) -> threading.Thread:
    """`lower(*args).compile()` in a started daemon thread. A failure becomes a warning:
    compiling ahead only saves time, and whatever failed fails again, reported, where it is
    needed."""

    def run():
        try:
            lower(*args).compile()
        except Exception as err:  # noqa: BLE001 - reported, and met again where it matters
            warnings.warn(f"compiling ahead failed ({type(err).__name__}: {err})", stacklevel=1)

    thread = threading.Thread(target=run, name="cfjax-compile-ahead", daemon=True)
    thread.start()
    return thread


def run_tasks(
    tasks: dict[str, Callable[[threading.Event], Any]], side_by_side: bool
) -> tuple[dict[str, Any], dict[str, float]]:
    """Run every task (name -> fn(stop)), each in its own thread when `side_by_side`, else
    in turn. Returns ({name: result}, {name: wall seconds}).

    A failing task does not stop the others (what they train is saved as they go); it is
    reported on stderr when it fails, and the first failure is raised once every task has
    ended. Ctrl-C sets `stop`, which the training loops read between steps
    (`loop.StageStopped`), and is raised once the tasks have wound down."""
    stop = threading.Event()
    took: dict[str, float] = {}

    def timed(name: str, fn):
        t = time.perf_counter()
        try:
            return fn(stop)
        finally:
            took[name] = time.perf_counter() - t

    if not side_by_side:
        return {name: timed(name, fn) for name, fn in tasks.items()}, took
    failures, futures = [], {}
    pool = concurrent.futures.ThreadPoolExecutor(len(tasks), "cfjax-row")
    try:
        for name, fn in tasks.items():
            futures[pool.submit(timed, name, fn)] = name
        for future in concurrent.futures.as_completed(futures):
            err = future.exception()
            if err is not None:
                failures.append(err)
                others = ", ".join(n for f, n in futures.items() if not f.done())
                print(f"{futures[future]} failed ({type(err).__name__}: {err})"
                      + (f"; still running: {others}" if others else ""),
                      file=sys.stderr, flush=True)  # fmt: skip
    except KeyboardInterrupt:
        stop.set()
        raise
    finally:
        pool.shutdown(wait=True)  # after Ctrl-C: the training loops stop between steps
    if failures:
        raise failures[0]
    return {name: future.result() for future, name in futures.items()}, took


def main_config(run_dir: str = "runs/main", **overrides):
    """The main job's RunConfig: `quickstart` with `overrides` by section (see `main_job`)."""
    config = get_config("quickstart")
    for section, values in overrides.items():
        part = getattr(config, section)
        new = (
            with_model(part, **values)
            if section == "model"
            else dataclasses.replace(part, **values)
        )
        config = dataclasses.replace(config, **{section: new})
    if not (config.model.use_flow and config.train.stage2_steps > 0):
        raise ValueError(
            "the main job's Chain + Flow rows need a Flow trained in stage II: got "
            f"model.use_flow {config.model.use_flow}, train.stage2_steps "
            f"{config.train.stage2_steps} (`make train` compares all four rows; a Chain-only "
            "run is the `table3_chain_only` config of `python -m experiments.train`)"
        )
    return dataclasses.replace(config, name="main", workdir=run_dir)


def stage_one_reads_vlm(model) -> bool:
    """Whether stage I (Chain + scorer, no Flow) reads the VLM states: with the scorer's
    `serial_vlm_context` (the release's option: its modes cross-attend the VLM states after
    the scene tokens)."""
    return bool(model.scorer.serial_vlm_context)


def main_job(
    run_dir: str = "runs/main", overwrite: bool = False, allow_config_change: bool = False,
    side_by_side: bool | None = None, **overrides,
) -> dict:  # fmt: skip
    """The whole job in `run_dir` (see the module docstring); `overrides` replace fields of
    the quickstart config by section, e.g. `train={"stage1_steps": 10}`, `model={"ddim_steps":
    2, "flow__num_blocks": 2}` (`configs.with_model`). Returns {split: {method: summary}}
    for "test" and, when the data set has a twin split, "twin". side_by_side: run the rows
    after stage I in threads side by side (default `rows_side_by_side()`); the tables are
    the same either way."""
    import jax
    from flax import nnx

    from cfjax.experiments.launch import enable_compilation_cache
    from cfjax.training import evaluate as ev
    from cfjax.training import pipeline as P

    enable_compilation_cache()
    start = time.perf_counter()
    config = dataclasses.replace(
        main_config(run_dir, **overrides), resume=not overwrite, overwrite=overwrite,
        allow_config_change=allow_config_change,
    )  # fmt: skip
    root, manifest = P.prepare(config, how="python -m experiments.main --overwrite")
    timings = {"data": time.perf_counter() - start}

    lead = jax.process_index() == 0
    splits = {"test": config.eval.num_scenes}
    have_twins = P.split_scenes(manifest, TWIN_SPLIT)
    if have_twins >= config.eval.batch_size:
        splits[TWIN_SPLIT] = have_twins
    else:
        warnings.warn(
            f"{config.data.path} has {have_twins} twin scenes (fewer than one eval batch of "
            f"{config.eval.batch_size}): no twin-split evaluation; regenerate the data set "
            "(--overwrite) for one",
            stacklevel=2,
        )

    def evaluate(name: str, result, sub) -> dict:
        """{split: Evaluation} of one trained method."""
        state = nnx.merge_state(result.params, result.frozen)
        return {
            split: ev.evaluate_model(
                sub, result.graphdef, state, n, split=split, desc=f"{name} ({split})",
                keep_examples=config.eval.num_pictures if split == "test" else 0,
            )
            for split, n in splits.items()
        }  # fmt: skip

    model = with_model(config.model, flow_context="bev+vlm")
    subs = {
        tag: dataclasses.replace(
            config, workdir=str(root / tag), model=model,
            data=dataclasses.replace(config.data, withhold_vlm=withhold),
        )
        for tag, withhold in (("bev_vlm", False), ("bev", True))
    }  # fmt: skip
    for tag, sub in subs.items():
        P.write_config(root / tag, sub, manifest)  # each sub-run loads with cfjax.load_planner
    # A scorer that reads the VLM states learns from them in stage I already: the BEV row then
    # trains its own stage I with the states withheld, or it would inherit what they taught.
    shared = not stage_one_reads_vlm(model)
    parallel = rows_side_by_side() if side_by_side is None else side_by_side
    if shared:  # one stage I (in bev_vlm/), the start of both stage IIs and the Chain row
        t = time.perf_counter()
        # Compiling a train step keeps one core busy for tens of seconds: the stage-II step
        # compiles beside stage I (into the compilation cache both stage IIs load it from).
        ahead = None
        if parallel and not any((root / "bev_vlm" / "stage2").rglob("checkpoints/*")):
            ahead = compile_ahead(P.lower_stage_two, subs["bev_vlm"], manifest)
        shared_one = P.train_stages(subs["bev_vlm"], root / "bev_vlm", manifest, None,
                                    stage_two=False)[0]  # fmt: skip
        if ahead is not None:
            ahead.join()
        timings["stage I"] = time.perf_counter() - t

    def row(tag: str, method: str, chain: bool):
        """Train one row's stages, then evaluate it (and, with `chain`, its stage I: the
        Chain-only row)."""

        def run(stop: threading.Event) -> dict:
            given = shared_one if shared else None
            one, two, _ = P.train_stages(subs[tag], root / tag, manifest, given,
                                         label=ROW_LABELS[tag], stop=stop)  # fmt: skip
            done = {method: evaluate(method, two, subs[tag])}
            if chain:
                done[METHODS[1]] = evaluate(METHODS[1], one, subs[tag])
            return done

        return run

    def baselines(stop: threading.Event) -> dict:
        done = {METHODS[0]: {s: ev.evaluate_constant_velocity(config, n, s)
                             for s, n in splits.items()}}  # fmt: skip
        if shared:
            done[METHODS[1]] = evaluate(METHODS[1], shared_one, config)
        return done

    tasks = {
        ROW_LABELS["bev_vlm"]: row("bev_vlm", METHODS[3], chain=False),
        # The Chain-only row is the stage I blind to the VLM states whenever there are two.
        ROW_LABELS["bev"]: row("bev", METHODS[2], chain=not shared),
        "baselines": baselines,
    }
    t = time.perf_counter()
    done, took = run_tasks(tasks, parallel)
    timings.update({f"{name} ({'side by side' if parallel else 'in turn'})": v
                    for name, v in took.items()})  # fmt: skip
    timings["rows"] = time.perf_counter() - t
    by_method = {m: e for part in done.values() for m, e in part.items()}
    evaluations = {split: {m: by_method[m][split] for m in METHODS} for split in splits}
    t = time.perf_counter()
    if lead:
        for name in METHODS[1:]:
            tag = re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_")  # one file name per row
            if evaluations["test"][name].examples:
                ev.draw_examples(evaluations["test"][name].examples, root / "pictures", tag)
    results = {s: {m: e.summary for m, e in by.items()} for s, by in evaluations.items()}
    if not lead:
        return results
    for split, by in evaluations.items():
        name = "eval" if split == "test" else f"eval_{split}"
        table = ev.write_report(root, results[split], ev.paired_differences(by), name=name)
        count = next(iter(by.values())).summary["num_scenes"]
        what = "test scenes" if split == "test" else "twin-split scenes"
        print(f"\nChainFlow-VLA on the synthetic world ({count} {what}), mean over scenes in %:")
        print(table)
    timings["report"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - start
    (root / "timings.json").write_text(json.dumps(timings, indent=2))
    print("\nwall-clock seconds: " + ", ".join(f"{k} {v:.0f}" for k, v in timings.items()))
    print(f"report: {root / 'eval.md'}, pictures: {root / 'pictures'}")
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.main",
        description="The main job (make train): data, stage I, two stage IIs (BEV, BEV + "
        "VLM), evaluation on the test and twin splits in runs/main; running it again resumes.",
    )
    parser.add_argument("--run-dir", default="runs/main", help="run folder (default runs/main)")
    parser.add_argument("--overwrite", action="store_true", help="delete the run folder first")
    parser.add_argument(
        "--allow-config-change", action="store_true",
        help="resume although the quickstart config changed since the run started",
    )  # fmt: skip
    parser.add_argument(
        "--scorer-vlm", action="store_true",
        help="the scorer cross-attends the VLM states too (the release's serial_vlm_context); "
        "the BEV row then trains its own stage I with the states withheld",
    )  # fmt: skip
    parser.add_argument(
        "--seed", type=int, default=None,
        help="train.seed of every stage (initialisation, dropout, noise, data order; default "
        "quickstart's 0); the data set and the evaluation noise stay fixed, so runs of "
        "several seeds are compared scene by scene. Give each seed its own --run-dir",
    )  # fmt: skip
    parser.add_argument(
        "--data-path", default=None,
        help="the synthetic data set's folder (default data/synth; generated if missing)",
    )  # fmt: skip
    parser.add_argument(
        "--in-turn", action="store_true",
        help="train and evaluate the rows after stage I one after another, not side by side "
        "in threads (the default with one device in one process); the tables are the same",
    )  # fmt: skip
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    from cfjax.experiments.launch import distributed_from_env, exit_code

    overrides = {}
    if args.scorer_vlm:
        overrides["model"] = {"scorer__serial_vlm_context": True}
    if args.data_path:
        overrides["data"] = {"path": args.data_path}
    if args.seed is not None:
        overrides["train"] = {"seed": args.seed}
    try:  # a bad value is one line naming its flag, before anything runs
        main_config(args.run_dir, **overrides)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    distributed_from_env()  # before any JAX computation
    return exit_code(
        main_job, args.run_dir, overwrite=args.overwrite,
        allow_config_change=args.allow_config_change,
        side_by_side=False if args.in_turn else None, **overrides,
    )  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
