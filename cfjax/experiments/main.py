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
   (the second is a compilation-cache hit);
3. evaluate on the test split and on the twin split with the JAX PDM score and print two
   tables: constant-velocity baseline, Chain only (stage I), Chain + Flow (BEV), Chain + Flow
   (BEV + VLM). The test table adds the extended score's columns (traffic-light and
   closed-road compliance, `cfjax.metrics.extended`) beside the NAVSIM v1 PDMS; the twin
   table gives each method's decision accuracy per fact (a plan blind to the fact is right
   on at most half of the twin scenes: both twins of a pair see the same inputs).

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
import dataclasses
import json
import re
import sys
import time
import warnings

from cfjax.experiments.configs import get_config, with_model

METHODS = (
    "constant velocity",
    "Chain only (stage I)",
    "Chain + Flow (BEV)",
    "Chain + Flow (BEV + VLM)",
)
TWIN_SPLIT = "twin"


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
    return dataclasses.replace(config, name="main", workdir=run_dir)


def stage_one_reads_vlm(model) -> bool:
    """Whether stage I (Chain + scorer, no Flow) reads the VLM states: with the scorer's
    `serial_vlm_context` (the release's option: its modes cross-attend the VLM states after
    the scene tokens)."""
    return bool(model.scorer.serial_vlm_context)


def main_job(
    run_dir: str = "runs/main", overwrite: bool = False, allow_config_change: bool = False,
    **overrides,
) -> dict:  # fmt: skip
    """The whole job in `run_dir` (see the module docstring); `overrides` replace fields of
    the quickstart config by section, e.g. `train={"stage1_steps": 10}`, `model={"use_flow":
    False, "flow__num_blocks": 2}` (`configs.with_model`). Returns {split: {method: summary}}
    for "test" and, when the data set has a twin split, "twin"."""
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

    runs, configs, stage_ones = {}, {}, {}
    model = with_model(config.model, flow_context="bev+vlm")
    # A scorer that reads the VLM states learns from them in stage I already: the BEV row then
    # trains its own stage I with the states withheld, or it would inherit what they taught.
    shared_stage_one = not stage_one_reads_vlm(model)
    for tag, withhold in (("bev_vlm", False), ("bev", True)):
        t = time.perf_counter()
        sub = dataclasses.replace(
            config, workdir=str(root / tag), model=model,
            data=dataclasses.replace(config.data, withhold_vlm=withhold),
        )  # fmt: skip
        P.write_config(root / tag, sub, manifest)  # each sub-run loads with cfjax.load_planner
        given = stage_ones.get("bev_vlm") if shared_stage_one else None
        stage_ones[tag], runs[tag], _ = P.train_stages(sub, root / tag, manifest, given)
        configs[tag] = sub
        row = "BEV + VLM" if tag == "bev_vlm" else "BEV"
        timings[f"stage II ({row})" if given else f"stage I + stage II ({row})"] = (
            time.perf_counter() - t
        )
    # The Chain-only row is the stage I blind to the VLM states whenever there are two.
    stage_one = stage_ones["bev"] if not shared_stage_one else stage_ones["bev_vlm"]
    chain_config = configs["bev"] if not shared_stage_one else config

    t = time.perf_counter()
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
    evaluations = {split: {} for split in splits}
    for split, n in splits.items():
        evaluations[split][METHODS[0]] = ev.evaluate_constant_velocity(config, n, split)
        models = ((stage_one, chain_config), (runs["bev"], configs["bev"]),
                  (runs["bev_vlm"], configs["bev_vlm"]))  # fmt: skip
        for name, (result, sub) in zip(METHODS[1:], models):
            state = nnx.merge_state(result.params, result.frozen)
            keep = config.eval.num_pictures if split == "test" else 0
            evaluations[split][name] = ev.evaluate_model(
                sub, result.graphdef, state, n, keep_examples=keep, desc=f"{name} ({split})",
                split=split,
            )  # fmt: skip
            tag = re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_")  # one file name per row
            if lead and keep:
                ev.draw_examples(evaluations[split][name].examples, root / "pictures", tag)
    results = {s: {m: e.summary for m, e in by.items()} for s, by in evaluations.items()}
    timings["evaluation"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - start
    if not lead:
        return results
    for split, by in evaluations.items():
        name = "eval" if split == "test" else f"eval_{split}"
        table = ev.write_report(root, results[split], ev.paired_differences(by), name=name)
        count = next(iter(by.values())).summary["num_scenes"]
        what = "test scenes" if split == "test" else "twin-split scenes"
        print(f"\nChainFlow-VLA on the synthetic world ({count} {what}), mean over scenes in %:")
        print(table)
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
        allow_config_change=args.allow_config_change, **overrides,
    )  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
