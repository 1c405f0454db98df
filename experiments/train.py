"""Launch a named config:
`python -m experiments.train <name> [--resume | --overwrite] [--allow-config-change] [overrides]`.

Overrides are tyro flags over `cfjax.training.config.RunConfig`, e.g.
`--train.stage1-steps 100 --model.dit-blocks 8`. `python -m experiments.train --list` lists
the names; `python -m experiments.train <name> --help` shows every field. Multi-host:
set CFJAX_DISTRIBUTED=1 and the variables of `experiments.launch` in every process.
"""

from __future__ import annotations

import dataclasses
import sys

import tyro

from experiments.configs import REGISTRY, get_config

USAGE = (
    "usage: python -m experiments.train <name> [--resume | --overwrite] "
    "[--allow-config-change] [overrides]"
)
RUN_FLAGS = {
    "--resume": "continue the run folder's newest readable checkpoint",
    "--overwrite": "delete the run folder and start over",
    "--allow-config-change": "resume although a field that changes the run differs from "
    "the run folder's config.json",
}


def _help_text(name: str) -> str:
    lines = [f"  {flag:<22}  {text}" for flag, text in RUN_FLAGS.items()]
    return f"run folder flags of experiments.train {name}:\n" + "\n".join(lines)


@dataclasses.dataclass(frozen=True)
class Launch:
    """What the command line asks for."""

    config: object
    resume: bool
    overwrite: bool
    allow_config_change: bool


def parse(argv: list[str]):
    """(config, resume, overwrite) from the command line (`parse_launch` has every flag)."""
    launch = parse_launch(argv)
    return launch.config, launch.resume, launch.overwrite


def parse_launch(argv: list[str]) -> Launch:
    """The config and the run-folder flags from the command line; exits on a bad one."""
    if not argv or argv[0] in ("-h", "--help", "--list"):
        width = max(len(n) for n in REGISTRY)
        lines = [f"  {n:<{width}}  {c.description}" for n, c in sorted(REGISTRY.items())]
        print(USAGE)
        print("configs:\n" + "\n".join(lines))
        print(_help_text("<name>"))
        sys.exit(0 if argv else 2)
    name, rest = argv[0], list(argv[1:])
    try:
        base = get_config(name)
    except KeyError as err:
        print(f"error: {err.args[0]}", file=sys.stderr)
        sys.exit(2)
    flags = {f: f in rest for f in RUN_FLAGS}
    rest = [a for a in rest if a not in RUN_FLAGS]
    if flags["--resume"] and flags["--overwrite"]:
        print("error: --resume and --overwrite exclude each other", file=sys.stderr)
        sys.exit(2)
    if "-h" in rest or "--help" in rest:
        print(_help_text(name) + "\n")
    try:
        config = tyro.cli(type(base), default=base, args=rest, prog=f"experiments.train {name}")
    except ValueError as err:  # a field's check (cfjax.training.config), naming its flag
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    return Launch(config, *(flags[f] for f in RUN_FLAGS))


def run(argv: list[str]) -> dict:
    """Parse, start jax.distributed if asked, train and evaluate; returns the results."""
    launch = parse_launch(argv)
    from experiments.launch import distributed_from_env

    distributed_from_env()  # before any JAX computation
    from cfjax.training import chainflow

    return chainflow.train_and_evaluate(
        launch.config, resume=launch.resume, overwrite=launch.overwrite,
        allow_config_change=launch.allow_config_change,
    )  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    from experiments.launch import exit_code

    return exit_code(run, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    sys.exit(main())
