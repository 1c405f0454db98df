"""A tiny NNX regression model for testing the training infrastructure on its own."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx


class Toy(nnx.Module):
    def __init__(self, rngs: nnx.Rngs, width: int = 256):
        self.encoder = nnx.Linear(8, width, rngs=rngs)
        self.head = nnx.LoRALinear(width, 3, lora_rank=2, rngs=rngs)

    def __call__(self, x):
        return self.head(jax.nn.gelu(self.encoder(x)))


def toy_loss(model: Toy, batch, key):
    """Mean squared error; a batch with `nan_grad` = 1 gives a finite loss but NaN gradients
    (d sqrt(u) / du is infinite at u = 0), so the step's update poisons the parameters."""
    noise = 0.01 * jax.random.normal(key, batch["y"].shape)
    pred = model(batch["x"])
    err = pred - batch["y"] - noise
    mse = jnp.mean(err**2)
    if "nan_grad" in batch:
        g = jnp.mean(batch["nan_grad"])
        mse = mse + 0.0 * jnp.sqrt(0.0 * jnp.sum(pred) + (1.0 - g))
    return mse, {"mse": mse, "l1": jnp.mean(jnp.abs(err))}


def toy_batch(step: int, batch_size: int = 16):
    rng = np.random.default_rng(step)
    x = rng.normal(size=(batch_size, 8)).astype(np.float32)
    return {"x": x, "y": np.tanh(x[:, :3] * 2.0).astype(np.float32)}


class ToyData:
    """Deterministic, checkpointable batches: the state is the next batch index."""

    def __init__(self, batch_size: int = 16):
        self.batch_size = batch_size
        self.position = 0

    def __next__(self):
        batch = toy_batch(self.position, self.batch_size)
        self.position += 1
        return batch

    def get_state(self) -> dict:
        return {"position": self.position}

    def set_state(self, state: dict) -> None:
        self.position = int(state["position"])


def toy_stage(
    total_steps: int = 30,
    checkpoint_every: int = 5,
    poison_step: int | None = None,
    nan_grad_step: int | None = None,
    validate=None,
    **overrides,
):
    """A StageSpec of the toy model; `poison_step` makes that step's batch NaN (a NaN loss),
    `nan_grad_step` gives that step NaN gradients but a finite loss (NaN parameters after it).
    `validate` replaces the constant validation; `overrides` set other StageSpec fields or
    TrainConfig fields (log_every, fsdp, ...)."""
    import dataclasses

    from cfjax.training.config import TrainConfig
    from cfjax.training.loop import StageSpec

    class Data(ToyData):
        def __next__(self):
            batch = super().__next__()
            if poison_step is not None and self.position == poison_step:
                batch["y"] = batch["y"] * np.nan
            if nan_grad_step is not None:
                batch["nan_grad"] = np.full((self.batch_size,), self.position == nan_grad_step,
                                            np.float32)  # fmt: skip
            return batch

    train_fields = {f.name for f in dataclasses.fields(TrainConfig)}
    train = dict(batch_size=16, base_lr=1e-2, log_every=5, checkpoint_every=checkpoint_every)
    train.update({k: v for k, v in overrides.items() if k in train_fields})
    fields = dict(
        name="toy",
        make_model=lambda rngs: Toy(rngs),
        trainable=nnx.Param,
        loss_fn=toy_loss,
        make_data=Data,
        total_steps=total_steps,
        train=TrainConfig(**train),
        stage=0,
        validate=validate or (lambda g, p, f: {"val_pdms": 0.5}),
        progress=False,
    )
    fields.update({k: v for k, v in overrides.items() if k not in train_fields})
    return StageSpec(**fields)
