"""Launch a named config: `cfjax-train <name> [--field.sub value ...]` (from a checkout also
`python -m experiments.train ...`).

The command line is tyro's overridable-config CLI over `cfjax.training.config.RunConfig`:
the name picks a config of `cfjax.experiments.configs`, flags override its fields, e.g.
`cfjax-train quickstart --train.stage1-steps 100 --model.flow.num-blocks 8 --resume`.
`cfjax-train --list` (or --help) lists the names, `cfjax-train <name> --help` shows every field with
its docstring and its value in that config. Multi-host: set CFJAX_DISTRIBUTED=1 and the
variables of `cfjax.experiments.launch` in every process.
"""

from __future__ import annotations

import sys

from cfjax.experiments.configs import REGISTRY, get_config
from cfjax.training.config import RunConfig

PROG = "cfjax-train"


def parse(argv: list[str]) -> RunConfig:
    """The config the command line asks for; exits (code 2) on a bad name, flag or value,
    and after --help (code 0)."""
    import tyro

    if argv[:1] == ["--list"]:
        width = max(len(n) for n in REGISTRY)
        for name, config in sorted(REGISTRY.items()):
            print(f"  {name:<{width}}  {config.description}")
        sys.exit(0)
    if argv and not argv[0].startswith("-"):
        try:
            get_config(argv[0])
        except KeyError as err:  # close names, which tyro's own message lacks
            print(f"error: {err.args[0]}", file=sys.stderr)
            sys.exit(2)
    # Given a name, only that config is offered: tyro builds one parser per config it is
    # given (about a second each), and the others cannot match anyway.
    names = [argv[0]] if argv and argv[0] in REGISTRY else sorted(REGISTRY)
    configs = {name: (REGISTRY[name].description, REGISTRY[name]) for name in names}
    try:
        return tyro.extras.overridable_config_cli(
            configs, args=argv, prog=PROG, description=__doc__.split("\n\n")[0]
        )
    except ValueError as err:  # a field's check (cfjax.training.config), naming its flag
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)


def run(argv: list[str]) -> dict:
    """Parse, start jax.distributed if asked, train and evaluate; returns the results."""
    config = parse(argv)
    from cfjax.experiments.launch import distributed_from_env, enable_compilation_cache

    distributed_from_env()  # before any JAX computation
    enable_compilation_cache()
    from cfjax.training import pipeline

    return pipeline.train_and_evaluate(config)


def main(argv: list[str] | None = None) -> int:
    from cfjax.experiments.launch import exit_code

    return exit_code(run, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    sys.exit(main())
