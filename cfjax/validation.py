"""Input checks at the API boundary, from the jaxtyping annotations the code already carries.

`check_arrays(owner, {field: (value, annotation)})` checks dtype and shape of every value
against its jaxtyping annotation (e.g. `Float[Array, "... T 3"]`) with dimension names shared
across the fields of one call; a leading "..." must agree across fields up to broadcasting
(it is checked as jaxtyping's "*#batch"). NumPy arrays are accepted wherever the annotation
says `Array`. Finiteness is checked only for concrete values: under `jax.jit` the inputs are
tracers, the shape / dtype part runs once at trace time and the value part costs nothing.
Errors name the owner, the field, the dtype and shape received and the annotation wanted.

`check_dataclass(obj)` does the same for every annotated array field of a dataclass.
"""

from __future__ import annotations

import dataclasses
import functools
import typing
from collections.abc import Iterable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import jaxtyped


def is_concrete(value: Any) -> bool:
    """False for a tracer (inside jit / vmap / grad), whose values are unknown."""
    return not isinstance(value, jax.core.Tracer)


@functools.cache
def _spec(annotation, array_type):
    """The annotation with a shared, broadcastable batch, for a jax or a NumPy array."""
    dims = annotation.dim_str.split()
    if dims and dims[0] == "...":
        dims[0] = "*#batch"
    return annotation.dtype[array_type, " ".join(dims)]


def _bindings() -> str:
    try:  # jaxtyping keeps the names bound so far in a per-call memo (private API)
        from jaxtyping._storage import get_shape_memo

        single, variadic, *_ = get_shape_memo()
        named = {**single, **{k: v[1] for k, v in variadic.items()}}
        return ", ".join(f"{k}={v}" for k, v in named.items())
    except Exception:
        return ""


def _fail_shape(owner: str, field: str, value, annotation, bound: str) -> None:
    dtype = getattr(value, "dtype", None)
    dtype = np.asarray(value).dtype if dtype is None else dtype
    kinds = annotation.dtypes
    why = (
        f"dtype {dtype} is not one of {annotation.dtype.__name__} ({', '.join(kinds[-4:])}, ..)"
        if str(dtype) not in kinds
        else "the shape does not fit"
    )
    raise ValueError(
        f"{owner}.{field}: got {dtype} shape {tuple(np.shape(value))}, wanted "
        f"{annotation.dtype.__name__}[{annotation.dim_str}]"
        + (f" with {bound}" if bound else "")
        + f": {why}"
    )


def check_finite(owner: str, field: str, value, where=None) -> None:
    """Raise if a concrete float `value` holds NaN / inf (only where `where` is True)."""
    if value is None or not is_concrete(value):
        return
    arr = np.asarray(value)
    if arr.dtype.kind not in "fc" and arr.dtype != jnp.bfloat16:
        return
    bad = ~np.isfinite(arr.astype(np.float32) if arr.dtype.itemsize < 4 else arr)
    if where is not None:
        w = np.asarray(where)
        bad = bad & np.broadcast_to(w.reshape(w.shape + (1,) * (bad.ndim - w.ndim)), bad.shape)
    if np.any(bad):
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(
            f"{owner}.{field}: {int(bad.sum())} non-finite values (NaN / inf), first at index "
            f"{first}; fix the input, or pass check=False to skip the checks"
        )


def check_arrays(
    owner: str,
    fields: Mapping[str, tuple[Any, Any]],
    finite: bool | Iterable[str] = True,
) -> None:
    """Check `{field: (value, jaxtyping annotation)}` together (shared dimension names).

    finite: True checks every float field, False none, or the names of the fields to check.
    A value None is an error (a missing field).
    """

    @jaxtyped(typechecker=None)
    def run():  # returns the first misfit, raised outside so jaxtyping adds no note
        for field, (value, annotation) in fields.items():
            if value is None:
                raise ValueError(
                    f"{owner}.{field}: missing (got None), wanted "
                    f"{annotation.dtype.__name__}[{annotation.dim_str}]"
                )
            if not isinstance(value, jax.Array | np.ndarray):
                value = np.asarray(value)
            array_type = jax.Array if isinstance(value, jax.Array) else np.ndarray
            if not isinstance(value, _spec(annotation, array_type)):
                return field, value, annotation, _bindings()
        return None

    misfit = run()
    if misfit is not None:
        _fail_shape(owner, *misfit)
    names = fields if finite is True else () if finite is False else finite
    for field in names:
        check_finite(owner, field, fields[field][0])


def annotated_fields(cls: type) -> dict[str, Any]:
    """The jaxtyping array annotation of every dataclass field that has one."""
    hints = typing.get_type_hints(cls)
    return {
        f.name: hints[f.name]
        for f in dataclasses.fields(cls)
        if hasattr(hints.get(f.name), "dim_str")
    }


def check_dataclass(obj: Any, finite: bool | Iterable[str] = True) -> None:
    """`check_arrays` over the annotated array fields of a dataclass instance."""
    specs = annotated_fields(type(obj))
    owner = type(obj).__name__
    check_arrays(owner, {n: (getattr(obj, n), a) for n, a in specs.items()}, finite)


def check_scalar(owner: str, name: str, value, *, positive: bool = False) -> None:
    """A scalar: any array of rank > 0 is refused (also under jit, where the shape is known);
    a concrete one must be finite (and > 0 with `positive`)."""
    if np.ndim(value) != 0:
        raise ValueError(f"{owner}: {name} must be a scalar, got shape {tuple(np.shape(value))}")
    if not is_concrete(value):
        return
    v = float(value)
    if not np.isfinite(v) or (positive and v <= 0):
        want = "a finite number > 0" if positive else "a finite number"
        raise ValueError(f"{owner}: {name} must be {want}, got {value!r}")
