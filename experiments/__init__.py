"""Checkout shims: `python -m experiments.train` and `python -m experiments.main` run the
launchers of `cfjax.experiments` (installed as `cfjax-train`). Not part of the wheel."""
