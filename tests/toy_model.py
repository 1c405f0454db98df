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
    noise = 0.01 * jax.random.normal(key, batch["y"].shape)
    err = model(batch["x"]) - batch["y"] - noise
    mse = jnp.mean(err**2)
    return mse, {"mse": mse, "l1": jnp.mean(jnp.abs(err))}


def toy_batch(step: int, batch_size: int = 16):
    rng = np.random.default_rng(step)
    x = rng.normal(size=(batch_size, 8)).astype(np.float32)
    return {"x": x, "y": np.tanh(x[:, :3] * 2.0).astype(np.float32)}
