"""Evaluate a trained run folder: `cfjax-evaluate RUN_DIR [--split test] [--num-scenes N]
[--ddim-steps N] [--step S] [--stage 1|2] [--data-path PATH]
[--vlm-states own|shuffled|withheld]` (from a checkout also
`python -m cfjax.experiments.evaluate ...`).

Loads the run's planner (`cfjax.load_planner`: stage II if trained, else stage I, or the
--stage asked for; the best checkpoint by validation PDMS unless --step), plans every scene
of the split with the JAX PDM score and writes
<RUN_DIR>/evaluate/<split>[_stageN][_vlm_MODE][_ddimN][_stepS].{json,md}: PDMS and its
sub-scores, the extended columns where the data set has the semantic facts, and on the twin
split the decision accuracy per fact. Nothing is trained and the run folder's own eval.* are
left alone. Exit code 2 for a bad run folder, data set or option (one line).

--vlm-states shuffled / withheld plan every scene with another scene's VLM states, or none:
a VLM-reading planner that scores the same as with its own states does not use what they
say about its scene.
"""

from __future__ import annotations

import dataclasses
import pathlib
import sys

import tyro

PROG = "cfjax-evaluate"


@dataclasses.dataclass(frozen=True)
class EvaluateArgs:
    """What to evaluate and on which scenes."""

    run_dir: tyro.conf.Positional[str]
    """Run folder written by cfjax-train or the main job (config.json, stage1/, stage2/)."""
    split: str = "test"
    """Split of the data set to plan on (a folder of it: test, twin, ...)."""
    num_scenes: int = 0
    """Scenes to evaluate, in whole batches; 0: the whole split."""
    ddim_steps: int = 0
    """DDIM steps when planning; 0: the run's own (--model.ddim-steps)."""
    step: int = -1
    """Checkpoint step to load; -1: the best by validation PDMS, else the newest."""
    stage: int = 0
    """Stage to load: 1 (Chain + scorer) or 2 (with the Flow); 0: the newest trained."""
    data_path: str = ""
    """Data set folder; empty: the run's own (--data.path in its config.json)."""
    batch_size: int = 0
    """Scenes per batch; 0: the run's --eval.batch-size (at most the split's size)."""
    vlm_states: str = "own"
    """VLM states each scene plans with: own; shuffled (another scene's, a fixed random
    permutation over the evaluated scenes) or withheld (none): probes of whether a
    VLM-reading planner uses its own scene's states."""


def evaluate_run(args: EvaluateArgs) -> dict:
    """Evaluate (module docstring); returns the summary and writes the report."""
    from cfjax.training import evaluate as ev
    from cfjax.training import pipeline as P
    from cfjax.training.config import DataSetError

    if args.stage not in (0, 1, 2):
        raise ValueError(f"--stage: got {args.stage!r}, wanted 1, 2 or 0 (the newest)")
    for name, low in (("num_scenes", 0), ("ddim_steps", 0), ("step", -1), ("batch_size", 0)):
        value = getattr(args, name)
        if not isinstance(value, int) or isinstance(value, bool) or value < low:
            flag = "--" + name.replace("_", "-")
            raise ValueError(f"{flag}: got {value!r}, wanted an integer >= {low}")
    if args.vlm_states not in ev.VLM_PROBES:
        raise ValueError(f"--vlm-states: got {args.vlm_states!r}, wanted one of {ev.VLM_PROBES}")
    step = None if args.step < 0 else args.step
    graphdef, state, config = P.load_planner(args.run_dir, step, args.stage or None)
    # synthetic=False: evaluation reads a data set, it never generates one
    data = dataclasses.replace(
        config.data, path=args.data_path or config.data.path, synthetic=False
    )
    manifest = P.ensure_dataset(data)
    manifest_path = pathlib.Path(data.path) / "manifest.json"
    have = P.split_scenes(manifest, args.split)
    if have < 1 or not (pathlib.Path(data.path) / args.split).is_dir():
        raise DataSetError(
            f"{data.path} has no {args.split}/ split (manifest splits: "
            f"{sorted(manifest.get('splits', {}))})"
        )
    P.check_fits(config, manifest, manifest_path)
    for_data = dataclasses.replace(config, data=data)
    batch = min(args.batch_size or config.eval.batch_size, have)
    n = args.num_scenes or have
    steps = args.ddim_steps or config.model.ddim_steps
    model = dataclasses.replace(config.model, ddim_steps=steps)
    run = dataclasses.replace(
        for_data, model=model, eval=dataclasses.replace(config.eval, batch_size=batch)
    )
    result = ev.evaluate_model(run, graphdef, state, n, desc=args.split, split=args.split,
                               vlm_states=args.vlm_states,
                               inputs=P.scene_inputs(run, config.model))  # fmt: skip
    name = args.split + (f"_stage{args.stage}" if args.stage else "")
    name += f"_vlm_{args.vlm_states}" if args.vlm_states != "own" else ""
    name += f"_ddim{steps}" if args.ddim_steps else ""
    name += f"_step{step}" if step is not None else ""
    folder = pathlib.Path(args.run_dir) / "evaluate"
    table = ev.write_report(folder, {config.name: result.summary}, name=name)
    print(table)
    print(f"report: {folder / name}.md")
    return result.summary


class _UsageError(Exception):
    """A bad run folder or option (one line, exit code 2)."""


def main(argv: list[str] | None = None) -> int:
    from cfjax.experiments.launch import enable_compilation_cache, exit_code

    argv = sys.argv[1:] if argv is None else argv
    args = tyro.cli(EvaluateArgs, args=argv, prog=PROG, description=__doc__.split("\n\n")[0])
    enable_compilation_cache()

    def run(args):
        try:
            return evaluate_run(args)
        except (FileNotFoundError, ValueError) as err:  # the run folder's or the options'
            from cfjax.training.config import DataSetError

            if isinstance(err, DataSetError):
                raise
            print(f"error: {err}", file=sys.stderr)
            raise _UsageError from None

    try:
        return exit_code(run, args)
    except _UsageError:
        return 2


if __name__ == "__main__":
    sys.exit(main())
