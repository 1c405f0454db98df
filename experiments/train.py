"""Launch a named config: `python -m experiments.train <name> [--resume|--overwrite] [overrides]`.

Overrides are tyro flags over `cfjax.training.config.RunConfig`, e.g.
`--train.stage1-steps 100 --model.dit-blocks 8`. `python -m experiments.train --list` lists
the names; `python -m experiments.train <name> --help` shows every field.
"""

from __future__ import annotations

import sys

import tyro

from experiments.configs import REGISTRY, get_config


def parse(argv: list[str]):
    """(config, resume, overwrite) from the command line."""
    if not argv or argv[0] in ("-h", "--help", "--list"):
        width = max(len(n) for n in REGISTRY)
        lines = [f"  {n:<{width}}  {c.description}" for n, c in sorted(REGISTRY.items())]
        print("usage: python -m experiments.train <name> [--resume|--overwrite] [overrides]")
        print("configs:\n" + "\n".join(lines))
        sys.exit(0 if argv else 2)
    name, rest = argv[0], list(argv[1:])
    try:
        base = get_config(name)
    except KeyError as err:
        print(f"error: {err.args[0]}", file=sys.stderr)
        sys.exit(2)
    resume = "--resume" in rest
    overwrite = "--overwrite" in rest
    rest = [a for a in rest if a not in ("--resume", "--overwrite")]
    config = tyro.cli(type(base), default=base, args=rest, prog=f"experiments.train {name}")
    return config, resume, overwrite


def main(argv: list[str] | None = None) -> int:
    config, resume, overwrite = parse(sys.argv[1:] if argv is None else argv)
    from cfjax.training import chainflow

    chainflow.train_and_evaluate(config, resume=resume, overwrite=overwrite)
    return 0


if __name__ == "__main__":
    sys.exit(main())
