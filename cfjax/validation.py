"""Shape and value checks for datatypes at the API boundary (outside jit).

A spec is a string of dimension names, e.g. "... T 3": integers must match exactly, names
must agree across all fields checked by one `ShapeChecker`, and "..." matches any number of
leading dims (which must also agree across fields, up to broadcasting of size-1 dims).
Errors name the owner, the field, the shape received and the shape wanted.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np


class ShapeChecker:
    """Checks several arrays against shape specs with shared named dimensions."""

    def __init__(self, owner: str):
        self.owner = owner
        self.dims: dict[str, int] = {}
        self.batch: tuple[int, ...] | None = None

    def _fail(self, field: str, shape: tuple[int, ...], spec: str, why: str) -> None:
        bound = ", ".join(f"{k}={v}" for k, v in self.dims.items())
        raise ValueError(
            f"{self.owner}.{field}: got shape {shape}, wanted ({spec})"
            + (f" with {bound}" if bound else "")
            + (f" and batch dims {self.batch}" if self.batch is not None else "")
            + f": {why}"
        )

    def check(self, field: str, value: Any, spec: str, finite: bool = True) -> None:
        if value is None:
            raise ValueError(f"{self.owner}.{field}: missing (got None), wanted ({spec})")
        shape = tuple(np.shape(value))
        tokens = spec.split()
        has_batch = bool(tokens) and tokens[0] == "..."
        named = tokens[1:] if has_batch else tokens
        if len(shape) < len(named) or (not has_batch and len(shape) != len(named)):
            self._fail(field, shape, spec, f"rank {len(shape)} does not fit")
        tail = shape[len(shape) - len(named) :] if named else ()
        for token, size in zip(named, tail):
            if token.isdigit():
                if int(token) != size:
                    self._fail(field, shape, spec, f"dimension '{token}' is {size}")
            elif token in self.dims and self.dims[token] != size:
                self._fail(field, shape, spec, f"dimension '{token}' is {size}")
            else:
                self.dims[token] = size
        if has_batch:
            batch = shape[: len(shape) - len(named)]
            if self.batch is None:
                self.batch = batch
            else:
                try:
                    self.batch = tuple(np.broadcast_shapes(self.batch, batch))
                except ValueError:
                    self._fail(field, shape, spec, "batch dims do not broadcast")
        if finite:
            arr = np.asarray(value)
            if arr.dtype.kind in "fc" and not np.all(np.isfinite(arr)):
                bad = np.argwhere(~np.isfinite(arr))
                raise ValueError(
                    f"{self.owner}.{field}: {len(bad)} non-finite values, first at index "
                    f"{tuple(int(i) for i in bad[0])}"
                )


def check_fields(obj: Any, specs: dict[str, str], finite: bool = True) -> ShapeChecker:
    """Check dataclass fields `specs` (field -> spec) of `obj`; returns the bound dims."""
    checker = ShapeChecker(type(obj).__name__)
    for name, spec in specs.items():
        checker.check(name, getattr(obj, name), spec, finite=finite)
    return checker


def field_specs(cls: type) -> dict[str, str]:
    """The `shape` metadata of every dataclass field that has one."""
    return {f.name: f.metadata["shape"] for f in dataclasses.fields(cls) if "shape" in f.metadata}
