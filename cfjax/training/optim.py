"""Optimiser and learning-rate schedule (paper section 5, REFERENCE.md section 5).

lr_peak = base_lr * sqrt(global_batch / 64), linear warm-up over the first 10 % of steps from
0, then cosine decay to 0; AdamW, no gradient clipping (as the release).
"""

from __future__ import annotations

import math

import optax


def peak_learning_rate(global_batch: int, base_lr: float = 2e-4) -> float:
    """base_lr * sqrt(B / 64)."""
    if global_batch < 1:
        raise ValueError(f"global_batch must be >= 1, got {global_batch}")
    return base_lr * math.sqrt(global_batch / 64)


def learning_rate_schedule(
    total_steps: int, global_batch: int, base_lr: float = 2e-4, warmup_fraction: float = 0.1
) -> optax.Schedule:
    """Linear warm-up for `warmup_fraction` of `total_steps`, cosine to 0 at `total_steps`."""
    if total_steps < 1:
        raise ValueError(f"total_steps must be >= 1, got {total_steps}")
    peak = peak_learning_rate(global_batch, base_lr)
    warmup = max(1, int(round(warmup_fraction * total_steps)))
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=peak,
        warmup_steps=warmup,
        decay_steps=max(total_steps, warmup + 1),
        end_value=0.0,
    )


def make_optimizer(
    total_steps: int,
    global_batch: int,
    base_lr: float = 2e-4,
    weight_decay: float = 1e-4,
    warmup_fraction: float = 0.1,
) -> tuple[optax.GradientTransformation, optax.Schedule]:
    """AdamW with the paper's schedule; returns (optimizer, schedule) for logging the lr."""
    schedule = learning_rate_schedule(total_steps, global_batch, base_lr, warmup_fraction)
    return optax.adamw(schedule, weight_decay=weight_decay), schedule
