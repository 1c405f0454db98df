"""Optimiser and learning-rate schedule (paper section 5).

lr_peak = base_lr * sqrt(global_batch / 64), linear warm-up over the first 10 % of steps from
0, then cosine decay to 0; AdamW, no gradient clipping (as the release).
"""

from __future__ import annotations

import math

import numpy as np
import optax


def _is_int(x) -> bool:
    return isinstance(x, int | np.integer) and not isinstance(x, bool)


def _is_real(x) -> bool:
    return isinstance(x, int | float | np.integer | np.floating) and not isinstance(x, bool)


def check_hyperparameters(
    total_steps: int = 1,
    global_batch: int = 1,
    base_lr: float = 2e-4,
    weight_decay: float = 0.0,
    warmup_fraction: float = 0.0,
) -> None:
    """Raise ValueError naming the first argument out of range (before anything is built)."""
    if not _is_int(total_steps) or total_steps < 1:
        raise ValueError(f"total_steps must be an integer >= 1, got {total_steps!r}")
    if not _is_int(global_batch) or global_batch < 1:
        raise ValueError(f"global_batch must be an integer >= 1, got {global_batch!r}")
    if not _is_real(base_lr) or not math.isfinite(base_lr) or base_lr <= 0:
        raise ValueError(f"base_lr must be a finite number > 0, got {base_lr!r}")
    if not _is_real(weight_decay) or not math.isfinite(weight_decay) or weight_decay < 0:
        raise ValueError(f"weight_decay must be a finite number >= 0, got {weight_decay!r}")
    if not _is_real(warmup_fraction) or not 0.0 <= warmup_fraction < 1.0:
        raise ValueError(f"warmup_fraction must be in [0, 1), got {warmup_fraction!r}")


def peak_learning_rate(global_batch: int, base_lr: float = 2e-4) -> float:
    """base_lr * sqrt(B / 64)."""
    check_hyperparameters(global_batch=global_batch, base_lr=base_lr)
    return base_lr * math.sqrt(global_batch / 64)


def learning_rate_schedule(
    total_steps: int, global_batch: int, base_lr: float = 2e-4, warmup_fraction: float = 0.1
) -> optax.Schedule:
    """Linear warm-up for `warmup_fraction` of `total_steps`, cosine to 0 at `total_steps`."""
    check_hyperparameters(total_steps, global_batch, base_lr, warmup_fraction=warmup_fraction)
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
    """AdamW with the paper's schedule; returns (optimizer, schedule) for logging the lr.

    Raises ValueError naming the argument for a non-finite or non-positive learning rate, a
    negative or non-finite weight decay, a warm-up fraction outside [0, 1), or non-positive
    step / batch counts.
    """
    check_hyperparameters(total_steps, global_batch, base_lr, weight_decay, warmup_fraction)
    schedule = learning_rate_schedule(total_steps, global_batch, base_lr, warmup_fraction)
    return optax.adamw(schedule, weight_decay=weight_decay), schedule
