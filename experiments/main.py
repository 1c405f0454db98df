"""The main job, `make train`: the whole method on the built-in synthetic world.

1. generate the synthetic data set if it is missing (data/synth);
2. stage I (Chain + scorer) and stage II (Chain + Flow with VLM context + scorer) with the
   `quickstart` config, and a second stage II whose Flow reads the BEV scene tokens instead
   of the VLM hidden states (Table 3's "Chain + DiT" row), both from the same stage I;
3. evaluate on the test split with the JAX PDM score and print one table: constant-velocity
   baseline, Chain only (stage I), Chain + Flow (BEV tokens), ChainFlow-VLA (full).

Everything lands in runs/main (eval.json, eval.md, pictures/, per-stage metrics and
checkpoints). Running it again resumes: finished stages are loaded, not retrained; a changed
config is refused (`--overwrite` starts over, `--allow-config-change` continues anyway).
Multi-host: CFJAX_DISTRIBUTED=1 and the variables of `experiments.launch`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time

from experiments.configs import get_config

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
    import jax
    from flax import nnx

    from cfjax.training import chainflow as C
    from cfjax.training import evaluate as ev

    jax.config.update("jax_compilation_cache_dir", str(pathlib.Path(".cache/jax").absolute()))
    start = time.perf_counter()
    config = get_config("quickstart")
    for section, values in overrides.items():
        config = dataclasses.replace(
            config, **{section: dataclasses.replace(getattr(config, section), **values)}
        )
    config = dataclasses.replace(config, name="main", workdir=run_dir)
    how = "python -m experiments.main --overwrite"
    root, manifest = C.prepare(
        config, resume=not overwrite, overwrite=overwrite,
        allow_config_change=allow_config_change, how=how,
    )  # fmt: skip
    timings = {"data": time.perf_counter() - start}

    t = time.perf_counter()
    full = dataclasses.replace(config, workdir=str(root / "vlm"))
    stage_one, stage_two_vlm, _ = C.train_stages(
        full, root / "vlm", manifest, None, allow_config_change
    )
    timings["stage I + stage II (VLM)"] = time.perf_counter() - t
    t = time.perf_counter()
    bev = dataclasses.replace(
        config,
        workdir=str(root / "bev"),
        model=dataclasses.replace(config.model, flow_context="bev"),
    )
    _, stage_two_bev, _ = C.train_stages(
        bev, root / "bev", manifest, stage_one, allow_config_change
    )
    timings["stage II (BEV)"] = time.perf_counter() - t

    t = time.perf_counter()
    n = config.eval.num_scenes
    results = {METHODS[0]: C.evaluate_constant_velocity(config, n)}
    lead = jax.process_index() == 0
    for name, result in zip(METHODS[1:], (stage_one, stage_two_bev, stage_two_vlm)):
        state = nnx.merge_state(result.params, result.frozen)
        summary, examples = C.evaluate_model(
            config, result.graphdef, state, n, keep_examples=config.eval.num_pictures, desc=name
        )
        results[name] = summary
        tag = name.split(" (")[0].replace(" ", "_").replace("+", "plus").lower()
        if lead:
            C.draw_examples(examples, root / "pictures", tag)
    timings["evaluation"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - start
    if not lead:
        return results
    table = ev.write_report(root, results)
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
    from experiments.launch import distributed_from_env, exit_code

    distributed_from_env()  # before any JAX computation
    return exit_code(
        main_job, args.run_dir, overwrite=args.overwrite,
        allow_config_change=args.allow_config_change,
    )  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
