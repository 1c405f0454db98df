"""The main job, `make train`: the whole method on the built-in synthetic world.

1. generate the synthetic data set if it is missing (data/synth);
2. stage I (Chain + scorer) and stage II (Chain + Flow with VLM context + scorer) with the
   `quickstart` config, and a second stage II whose Flow reads the BEV scene tokens instead
   of the VLM hidden states (Table 3's "Chain + DiT" row), both from the same stage I;
3. evaluate on the test split with the JAX PDM score and print one table: constant-velocity
   baseline, Chain only (stage I), Chain + Flow (BEV tokens), ChainFlow-VLA (full).

Everything lands in runs/main (eval.json, eval_paired.json, eval.md, pictures/; the two
sub-runs vlm/ and bev/ with config.json, per-stage metrics and checkpoints, each loadable
with `cfjax.load_planner`). Running it again resumes: finished stages are loaded, not
retrained; a changed config is refused (`--overwrite` starts over, `--allow-config-change`
continues anyway).
Each method's row of the table also gives its PDMS minus the row above's, paired scene by
scene, with the standard error of that mean difference, marked when within 2 SE (the two
rows are not told apart by these test scenes). Multi-host: CFJAX_DISTRIBUTED=1 and the
variables of `cfjax.experiments.launch`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

from cfjax.experiments.configs import get_config, with_model

METHODS = (
    "constant velocity",
    "Chain only (stage I)",
    "Chain + Flow (BEV tokens)",
    "ChainFlow-VLA (Chain + Flow + VLM)",
)


def main_job(
    run_dir: str = "runs/main", overwrite: bool = False, allow_config_change: bool = False,
    **overrides,
) -> dict:  # fmt: skip
    """The whole job in `run_dir` (see the module docstring); `overrides` replace fields of
    the quickstart config by section, e.g. `train={"stage1_steps": 10}`, `model={"use_flow":
    False, "flow__num_blocks": 2}` (`configs.with_model`). Returns {method: summary}."""
    import jax
    from flax import nnx

    from cfjax.experiments.launch import enable_compilation_cache
    from cfjax.training import evaluate as ev
    from cfjax.training import pipeline as P

    enable_compilation_cache()
    start = time.perf_counter()
    config = get_config("quickstart")
    for section, values in overrides.items():
        part = getattr(config, section)
        new = (
            with_model(part, **values)
            if section == "model"
            else dataclasses.replace(part, **values)
        )
        config = dataclasses.replace(config, **{section: new})
    config = dataclasses.replace(
        config, name="main", workdir=run_dir, resume=not overwrite, overwrite=overwrite,
        allow_config_change=allow_config_change,
    )  # fmt: skip
    root, manifest = P.prepare(config, how="python -m experiments.main --overwrite")
    timings = {"data": time.perf_counter() - start}

    t = time.perf_counter()
    full = dataclasses.replace(config, workdir=str(root / "vlm"))
    P.write_config(root / "vlm", full, manifest)  # each sub-run loads with cfjax.load_planner
    stage_one, stage_two_vlm, _ = P.train_stages(full, root / "vlm", manifest, None)
    timings["stage I + stage II (VLM)"] = time.perf_counter() - t
    t = time.perf_counter()
    bev = dataclasses.replace(
        config, workdir=str(root / "bev"), model=with_model(config.model, flow_context="bev")
    )
    P.write_config(root / "bev", bev, manifest)
    _, stage_two_bev, _ = P.train_stages(bev, root / "bev", manifest, stage_one)
    timings["stage II (BEV)"] = time.perf_counter() - t

    t = time.perf_counter()
    n = config.eval.num_scenes
    evaluations = {METHODS[0]: ev.evaluate_constant_velocity(config, n)}
    lead = jax.process_index() == 0
    for name, result in zip(METHODS[1:], (stage_one, stage_two_bev, stage_two_vlm)):
        state = nnx.merge_state(result.params, result.frozen)
        evaluations[name] = ev.evaluate_model(
            config, result.graphdef, state, n, keep_examples=config.eval.num_pictures, desc=name
        )
        tag = name.split(" (")[0].replace(" ", "_").replace("+", "plus").lower()
        if lead:
            ev.draw_examples(evaluations[name].examples, root / "pictures", tag)
    results = {name: e.summary for name, e in evaluations.items()}
    timings["evaluation"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - start
    if not lead:
        return results
    table = ev.write_report(root, results, ev.paired_differences(evaluations))
    (root / "timings.json").write_text(json.dumps(timings, indent=2))
    print(f"\nChainFlow-VLA on the synthetic world ({n} test scenes), mean over scenes in %:")
    print(table)
    print("\nwall-clock seconds: " + ", ".join(f"{k} {v:.0f}" for k, v in timings.items()))
    print(f"report: {root / 'eval.md'}, pictures: {root / 'pictures'}")
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.main",
        description="The main job (make train): data, stage I, two stage IIs, evaluation in "
        "runs/main; running it again resumes.",
    )
    parser.add_argument("--run-dir", default="runs/main", help="run folder (default runs/main)")
    parser.add_argument("--overwrite", action="store_true", help="delete the run folder first")
    parser.add_argument(
        "--allow-config-change", action="store_true",
        help="resume although the quickstart config changed since the run started",
    )  # fmt: skip
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    from cfjax.experiments.launch import distributed_from_env, exit_code

    distributed_from_env()  # before any JAX computation
    return exit_code(
        main_job, args.run_dir, overwrite=args.overwrite,
        allow_config_change=args.allow_config_change,
    )  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
