"""Train state and the pure, jitted train step.

The model is a Flax NNX module used functionally: `nnx.split(model, trainable, ...)` gives
(graphdef, params, frozen); the train step is a pure function of (TrainState, batch, rng)
that merges them inside jit, differentiates the trainable part only and applies AdamW.
The step's key is `fold_in(rng, step)`, so a resumed run draws the same noise.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import nnx, struct
from jax.sharding import Mesh, NamedSharding

from cfjax.training import sharding as shd

LossFn = Callable[[nnx.Module, Any, jax.Array], tuple[jax.Array, dict[str, jax.Array]]]


@struct.dataclass
class TrainState:
    """step: () int32; params: trainable nnx.State; frozen: the rest; opt_state: optax state."""

    step: jax.Array
    params: nnx.State
    frozen: nnx.State
    opt_state: Any


class NonFiniteLossError(FloatingPointError):
    """Raised on the host when a train step returns a non-finite loss term."""


class NonFiniteStateError(NonFiniteLossError):
    """Raised before a save when a parameter or optimiser-state leaf is not finite."""


def _strong(x):
    return jax.lax.convert_element_type(x, jnp.result_type(x)) if hasattr(x, "dtype") else x


def init_train_state(
    make_model: Callable[[nnx.Rngs], nnx.Module],
    trainable: Any,
    tx: optax.GradientTransformation,
    mesh: Mesh,
    seed: int,
    min_fsdp_size: int = 2**14,
    init_params: Callable[[nnx.State, nnx.State], tuple[nnx.State, nnx.State]] | None = None,
    abstract: bool = False,
) -> tuple[nnx.GraphDef, TrainState, Any]:
    """Build the model and optimiser state straight into their target shardings.

    `jax.eval_shape` traces the initialiser once to get shapes; the FSDP shardings derived
    from them are then the `out_shardings` of the jitted initialiser, so no full copy of a
    big parameter ever lives on one device. `init_params(params, frozen)` may rewrite the
    fresh state inside the initialiser (e.g. to start stage II from stage I). `abstract`:
    the state as `jax.ShapeDtypeStruct`s only (nothing is computed), e.g. to compile a
    train step ahead. Returns (graphdef, state, state_shardings).
    """
    graphdef_box: list[nnx.GraphDef] = []

    def init(key):
        model = make_model(nnx.Rngs(params=key, dropout=jax.random.fold_in(key, 1)))
        graphdef, params, frozen = nnx.split(model, trainable, ...)
        if init_params is not None:
            params, frozen = init_params(params, frozen)
        graphdef_box.append(graphdef)
        # A weak-typed initial value (e.g. jnp.full(n, 1.0)) becomes strong after the first
        # update, which would recompile the train step; make every leaf strong up front.
        params, frozen = jax.tree.map(_strong, (params, frozen))
        return TrainState(jnp.zeros((), jnp.int32), params, frozen, tx.init(params))

    key = jax.random.key(seed)
    shapes = jax.eval_shape(init, key)
    shardings = shd.fsdp_shardings(shapes, mesh, min_fsdp_size)
    if abstract:
        state = jax.tree.map(
            lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s, weak_type=x.weak_type),
            shapes, shardings,
        )  # fmt: skip
        return graphdef_box[0], state, shardings
    state = jax.jit(init, out_shardings=shardings)(key)
    return graphdef_box[0], state, shardings


def make_train_step(
    graphdef: nnx.GraphDef,
    tx: optax.GradientTransformation,
    loss_fn: LossFn,
    mesh: Mesh,
    state_shardings: Any,
) -> Callable[[TrainState, Any, jax.Array], tuple[TrainState, dict[str, jax.Array]]]:
    """`train_step(state, batch, rng) -> (state, metrics)`, jitted with explicit shardings.

    The state is donated (updated in place); the batch is split over the (data, fsdp) axes;
    metrics (loss, every loss term, the gradient norm) come back replicated.
    """

    def train_step(state: TrainState, batch: Any, rng: jax.Array):
        key = jax.random.fold_in(rng, state.step)

        def objective(params):
            model = nnx.merge(graphdef, params, state.frozen)
            return loss_fn(model, batch, key)

        (loss, terms), grads = jax.value_and_grad(objective, has_aux=True)(state.params)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = {"loss": loss, **terms, "grad_norm": optax.tree.norm(grads)}
        return state.replace(step=state.step + 1, params=params, opt_state=opt_state), metrics

    replicated = NamedSharding(mesh, jax.sharding.PartitionSpec())
    return jax.jit(
        train_step,
        in_shardings=(state_shardings, shd.batch_sharding(mesh), replicated),
        out_shardings=(state_shardings, replicated),
        donate_argnums=(0,),
    )


def check_finite(metrics: dict[str, Any], step: int, newest: str | None = None) -> None:
    """Raise `NonFiniteLossError` naming the step and the first non-finite loss term.

    `newest`: a phrase naming the newest checkpoint on disk, for the message (the caller
    knows it; default: "the last saved checkpoint is left as it was").
    """
    bad = [k for k, v in metrics.items() if not bool(jnp.all(jnp.isfinite(v)))]
    if bad:
        terms = ", ".join(f"{k}={float(jnp.asarray(metrics[k]).ravel()[0])}" for k in bad)
        newest = newest or "the last saved checkpoint is left as it was"
        raise NonFiniteLossError(f"non-finite loss at step {step}: {terms}; stopping, {newest}.")


FiniteWatch = tuple[jax.Array, dict[str, jax.Array]]


@jax.jit
def start_finite_watch(metrics: dict[str, jax.Array]) -> FiniteWatch:
    """(first bad step () int32 = 0: none yet, metrics of that step), on the metrics' devices."""
    return jnp.zeros((), jnp.int32), jax.tree.map(jnp.zeros_like, metrics)


@jax.jit
def watch_finite(watch: FiniteWatch, metrics: dict[str, jax.Array], step: jax.Array):
    """Keep the first step (and its metrics) with a non-finite metric, on the device.

    The loop reads the watch on log and save steps only, so no step waits for the host;
    `check_finite` on the host copy then names the step and the term.
    """
    bad_step, bad_metrics = watch
    finite = jnp.stack([jnp.all(jnp.isfinite(v)) for v in jax.tree.leaves(metrics)]).all()
    first = (bad_step == 0) & ~finite
    bad_metrics = jax.tree.map(lambda old, new: jnp.where(first, new, old), bad_metrics, metrics)
    return jnp.where(first, step.astype(jnp.int32), bad_step), bad_metrics


def check_watch(watch: FiniteWatch, newest: Callable[[], str] | None = None) -> None:
    """Raise `NonFiniteLossError` for the first non-finite step the watch saw (a host sync).

    `newest()`: the phrase naming the newest checkpoint for the message, asked for only then.
    """
    bad_step, bad_metrics = jax.device_get(watch)
    if int(bad_step):
        check_finite(bad_metrics, int(bad_step), newest() if newest else None)


def merge_pure(dst: dict, src: dict, path: tuple[str, ...] = ()) -> tuple[dict, list[str]]:
    """Copy leaves of nested dict `src` into `dst` where the path and shape match.

    Returns the new dict and the list of copied paths (to start stage II from stage I).
    """
    out, copied = {}, []
    for k, v in dst.items():
        if isinstance(v, dict):
            sub, c = merge_pure(v, src.get(k, {}) if isinstance(src, dict) else {}, path + (k,))
            out[k], copied = sub, copied + c
        elif isinstance(src, dict) and k in src and jnp.shape(src[k]) == jnp.shape(v):
            out[k] = jnp.asarray(src[k], dtype=jnp.asarray(v).dtype)
            copied.append("/".join(map(str, path + (k,))))
        else:
            out[k] = v
    return out, copied
