"""Diffusion for the Flow: the scaled-linear schedule, forward noising, DDIM and flow matching.

Schedule (diffusers `DDIMScheduler`, as the release builds it: 1000 train steps,
`scaled_linear`, epsilon prediction, no clipping, `set_alpha_to_one`):

    beta_t   = linspace(sqrt(1e-4), sqrt(0.02), T)_t^2        (float32)
    abar_t   = prod_{s <= t} (1 - beta_s)                     (float32, sequential)

Forward noising of a clean sample y0 (the residual dY* = Y* - Y_AR in residual space):

    z_t = sqrt(abar_t) y0 + sqrt(1 - abar_t) eps,    eps ~ N(0, I)

The denoiser predicts eps; the clean-sample estimate is

    x0_hat = (z_t - sqrt(1 - abar_t) eps_hat) / sqrt(abar_t).

DDIM with eta = 0 and "leading" spacing over N steps: r = T // N, t_i = (N - 1 - i) r, and

    x <- sqrt(abar_prev) x0_hat + sqrt(1 - abar_prev) eps_hat,   abar_prev = abar[t_i - r] or 1,

so the last step (t_prev < 0) returns x0_hat exactly. Flow matching (the release's option):
Euler steps x <- x + v_hat(x, floor(T i / N)) / N for i = 0 .. N-1, starting from noise.

Evaluation noise is a pure function of (key, scene id): `scene_noise` folds the id into the key,
so a scene gets the same noise in every run, batch position and device.

Precision: the schedule and every update run in at least float32. A denoiser computing in
bfloat16 has its prediction cast up before it enters the arithmetic (`at_least_f32`), and the
samplers carry the sample in at least float32.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax import lax
from jaxtyping import Array, Float, Int, PRNGKeyArray

from cfjax.models.layers import at_least_f32
from cfjax.validation import check_arrays

NUM_TRAIN_TIMESTEPS = 1000
MAX_SAMPLING_STEPS = 16  # the largest N the paper evaluates

EpsFn = Callable[[Array, Array], Array]  # (x, timestep int32 scalar) -> prediction, x's shape


@struct.dataclass
class DiffusionSchedule:
    """Noise schedule tables, indexed by the integer train timestep t in 0 .. T-1.

    Attributes:
      betas: (T,) beta_t.
      alphas_cumprod: (T,) abar_t = prod_{s<=t} (1 - beta_s).
    """

    betas: Float[Array, " T"]
    alphas_cumprod: Float[Array, " T"]

    @property
    def num_train_timesteps(self) -> int:
        return self.betas.shape[-1]

    def validate(self) -> DiffusionSchedule:
        for name in ("betas", "alphas_cumprod"):
            value = np.asarray(getattr(self, name))
            if value.ndim != 1 or value.shape[0] < 1:
                raise ValueError(f"DiffusionSchedule.{name}: got shape {value.shape}, wanted (T,)")
        if self.betas.shape != self.alphas_cumprod.shape:
            raise ValueError(
                f"DiffusionSchedule.alphas_cumprod: got shape {self.alphas_cumprod.shape}, "
                f"wanted {self.betas.shape} like betas"
            )
        abar = np.asarray(self.alphas_cumprod)
        if not (np.all(abar > 0) and np.all(abar <= 1) and np.all(np.diff(abar) <= 0)):
            raise ValueError("DiffusionSchedule.alphas_cumprod: must decrease within (0, 1]")
        return self


def scaled_linear_schedule(
    num_train_timesteps: int = NUM_TRAIN_TIMESTEPS,
    beta_start: float = 1e-4,
    beta_end: float = 0.02,
) -> DiffusionSchedule:
    """The `scaled_linear` schedule in float32, with a sequential cumulative product.

    Built on the host with NumPy, so the tables are identical on every backend.
    """
    if num_train_timesteps < 1:
        raise ValueError(f"num_train_timesteps must be >= 1, got {num_train_timesteps}")
    root = np.linspace(math.sqrt(beta_start), math.sqrt(beta_end), num_train_timesteps)
    betas = root.astype(np.float32) ** 2
    alphas_cumprod = np.cumprod(np.float32(1.0) - betas, dtype=np.float32)
    return DiffusionSchedule(betas=jnp.asarray(betas), alphas_cumprod=jnp.asarray(alphas_cumprod))


def _abar(schedule: DiffusionSchedule, t: Int[Array, "..."]) -> Float[Array, "..."]:
    """abar_t, with abar = 1 for t < 0 (the final step of DDIM, `set_alpha_to_one`)."""
    t = jnp.asarray(t)
    table = schedule.alphas_cumprod
    return jnp.where(t >= 0, table[jnp.clip(t, 0, table.shape[0] - 1)], jnp.ones((), table.dtype))


def _per_sample(coef: Float[Array, " B"], x: Array) -> Array:
    """Broadcast a per-sample coefficient (B,) against x (B, ...)."""
    return coef.reshape(coef.shape + (1,) * (x.ndim - coef.ndim))


def add_noise(
    schedule: DiffusionSchedule,
    y0: Float[Array, " B *rest"],
    noise: Float[Array, " B *rest"],
    t: Int[Array, " B"],
) -> Float[Array, " B *rest"]:
    """Forward noising q(z_t | y0): z_t = sqrt(abar_t) y0 + sqrt(1 - abar_t) eps, t per sample."""
    abar = _per_sample(_abar(schedule, t).astype(y0.dtype), y0)
    return jnp.sqrt(abar) * y0 + jnp.sqrt(1.0 - abar) * noise


def predict_x0(
    schedule: DiffusionSchedule,
    z_t: Float[Array, " B *rest"],
    eps_hat: Float[Array, " B *rest"],
    t: Int[Array, " B"],
) -> Float[Array, " B *rest"]:
    """x0_hat = (z_t - sqrt(1 - abar_t) eps_hat) / max(sqrt(abar_t), 1e-12), t per sample."""
    z_t = at_least_f32(z_t)
    eps_hat = at_least_f32(eps_hat).astype(z_t.dtype)
    abar = _per_sample(_abar(schedule, t).astype(z_t.dtype), z_t)
    return (z_t - jnp.sqrt(1.0 - abar) * eps_hat) / jnp.maximum(jnp.sqrt(abar), 1e-12)


def eps_from_x0(
    schedule: DiffusionSchedule,
    z_t: Float[Array, " B *rest"],
    x0_hat: Float[Array, " B *rest"],
    t: Int[Array, " B"],
) -> Float[Array, " B *rest"]:
    """eps_hat = (z_t - sqrt(abar_t) x0_hat) / max(sqrt(1 - abar_t), 1e-12): the noise a
    sample-predicting model implies, so DDIM serves both parameterisations (t per sample)."""
    z_t = at_least_f32(z_t)
    x0_hat = at_least_f32(x0_hat).astype(z_t.dtype)
    abar = _per_sample(_abar(schedule, t).astype(z_t.dtype), z_t)
    return (z_t - jnp.sqrt(abar) * x0_hat) / jnp.maximum(jnp.sqrt(1.0 - abar), 1e-12)


def sample_timesteps(
    key: PRNGKeyArray, batch: int, num_train_timesteps: int = NUM_TRAIN_TIMESTEPS
) -> Int[Array, " B"]:
    """One training timestep t ~ U{0 .. T-1} per sample (shared by its K modes)."""
    return jax.random.randint(key, (batch,), 0, num_train_timesteps, dtype=jnp.int32)


def ddim_timesteps(
    num_steps: int, num_train_timesteps: int = NUM_TRAIN_TIMESTEPS
) -> tuple[np.ndarray, int]:
    """The "leading" DDIM timesteps t_i = (N - 1 - i) r with r = T // N (int32, (N,)), and r.

    `num_steps` must be a Python int here (it fixes the array length); `ddim_sample` also takes
    a traced N.
    """
    n = _check_static_steps(num_steps, num_train_timesteps)
    ratio = num_train_timesteps // n
    return np.arange(n - 1, -1, -1, dtype=np.int32) * ratio, ratio


def _check_static_steps(num_steps, num_train_timesteps: int) -> int:
    if not isinstance(num_steps, int | np.integer):
        raise TypeError(
            f"num_steps must be a Python int without max_steps, got {type(num_steps).__name__}; "
            "pass max_steps to choose N at run time"
        )
    if not 1 <= int(num_steps) <= num_train_timesteps:
        raise ValueError(f"num_steps must be in 1..{num_train_timesteps}, got {num_steps}")
    return int(num_steps)


def ddim_step(
    schedule: DiffusionSchedule,
    x: Float[Array, "*shape"],
    eps_hat: Float[Array, "*shape"],
    t: Int[Array, ""],
    t_prev: Int[Array, ""],
) -> tuple[Float[Array, "*shape"], Float[Array, "*shape"]]:
    """One deterministic DDIM step (eta = 0) from t to t_prev. Returns (x_prev, x0_hat).

    Runs in at least float32: a lower-precision x or eps_hat is cast up first.
    """
    x = at_least_f32(x)
    eps_hat = at_least_f32(eps_hat).astype(x.dtype)
    abar = _abar(schedule, t).astype(x.dtype)
    abar_prev = _abar(schedule, t_prev).astype(x.dtype)
    x0_hat = (x - jnp.sqrt(1.0 - abar) * eps_hat) / jnp.sqrt(abar)
    x_prev = jnp.sqrt(abar_prev) * x0_hat + jnp.sqrt(1.0 - abar_prev) * eps_hat
    return x_prev, x0_hat


@struct.dataclass
class SamplingTrace:
    """Per-step record of a sampling run, step axis first (N, *x.shape)."""

    timesteps: Int[Array, " N"]
    sample_in: Array
    prediction: Array
    pred_x0: Array
    sample_out: Array

    def validate(self) -> SamplingTrace:
        n = np.shape(self.timesteps)
        for name in ("sample_in", "prediction", "pred_x0", "sample_out"):
            shape = np.shape(getattr(self, name))
            if len(n) != 1 or shape[:1] != n or shape != np.shape(self.sample_in):
                raise ValueError(
                    f"SamplingTrace.{name}: got shape {shape}, wanted (N, ...) with N = {n} "
                    f"and the shape of sample_in {np.shape(self.sample_in)}"
                )
        return self


def ddim_sample(
    eps_fn: EpsFn,
    x_T: Float[Array, "*shape"],
    schedule: DiffusionSchedule,
    num_steps: int | Int[Array, ""],
    *,
    max_steps: int | None = None,
    return_trace: bool = False,
) -> Float[Array, "*shape"] | tuple[Float[Array, "*shape"], SamplingTrace]:
    """DDIM (eta = 0, leading spacing) from x_T, looping over the denoising steps in XLA.

    Args:
      eps_fn: (x, t) -> eps_hat with x's shape; t an int32 scalar shared by the whole batch.
        Vmap over modes and samples inside it (the Flow's `denoise` does).
      x_T: initial noise, any shape; the sample is carried in at least float32.
      schedule: the train-time schedule.
      num_steps: N. A Python int gives a `lax.scan` of exactly N steps (one compilation per
        N, reverse-differentiable). With `max_steps`, N may be a traced int32 in
        1..max_steps (clipped into that range): a `lax.fori_loop` with a run-time trip count
        then serves every N with one compilation (forward only, no reverse-mode gradient).
      max_steps: the largest run-time N (e.g. `MAX_SAMPLING_STEPS`).
      return_trace: also return a `SamplingTrace` (static N only).
    Returns:
      x_0, the final sample (x0_hat of the last step), shape of x_T; and the trace if asked.
    """
    T = schedule.num_train_timesteps
    # x_T's dtype / shape at trace time, its values when concrete (a NaN start never recovers).
    check_arrays("ddim_sample", {"x_T": (x_T, Float[Array, "..."])})
    x_T = at_least_f32(x_T)

    def one_step(x, i, n, ratio):
        t = (n - 1 - i) * ratio
        eps_hat = at_least_f32(eps_fn(x, t)).astype(x.dtype)
        x_prev, x0_hat = ddim_step(schedule, x, eps_hat, t, t - ratio)
        return x_prev, (t, x, eps_hat, x0_hat, x_prev)

    if max_steps is not None:
        if return_trace:
            raise ValueError("return_trace needs a static num_steps (leave max_steps unset)")
        if not 1 <= max_steps <= T:
            raise ValueError(f"max_steps must be in 1..{T}, got {max_steps}")
        if isinstance(num_steps, int | np.integer) and not 1 <= num_steps <= max_steps:
            raise ValueError(f"num_steps must be in 1..{max_steps}, got {num_steps}")
        n = jnp.clip(jnp.asarray(num_steps, jnp.int32), 1, max_steps)
        ratio = jnp.int32(T) // n
        return lax.fori_loop(0, n, lambda i, x: one_step(x, i, n, ratio)[0], x_T)

    timesteps, ratio = ddim_timesteps(num_steps, T)
    n, ratio = jnp.int32(timesteps.shape[0]), jnp.int32(ratio)
    steps = jnp.arange(timesteps.shape[0], dtype=jnp.int32)
    x0, (ts, xin, eps, px0, xout) = lax.scan(lambda x, i: one_step(x, i, n, ratio), x_T, steps)
    if return_trace:
        return x0, SamplingTrace(ts, xin, eps, px0, xout)
    return x0


def flow_matching_timesteps(
    num_steps: int, num_timestep_buckets: int = NUM_TRAIN_TIMESTEPS
) -> np.ndarray:
    """Discrete times of the Euler steps, floor(buckets * i / N) for i = 0 .. N-1 (int32)."""
    n = _check_static_steps(num_steps, num_timestep_buckets)
    return (np.arange(n, dtype=np.int32) * num_timestep_buckets) // n


def flow_matching_sample(
    velocity_fn: EpsFn,
    x_noise: Float[Array, "*shape"],
    num_steps: int,
    num_timestep_buckets: int = NUM_TRAIN_TIMESTEPS,
) -> Float[Array, "*shape"]:
    """Euler integration of the learned velocity from t = 0 (noise) to t = 1 (data).

    x <- x + (1/N) v_hat(x, floor(buckets * i / N)), i = 0 .. N-1, as a `lax.scan`, with x
    and v_hat in at least float32.
    """
    timesteps = flow_matching_timesteps(num_steps, num_timestep_buckets)
    dt = 1.0 / timesteps.shape[0]
    x_noise = at_least_f32(x_noise)

    def step(x, t):
        return x + dt * at_least_f32(velocity_fn(x, t)).astype(x.dtype), None

    x1, _ = lax.scan(step, x_noise, jnp.asarray(timesteps))
    return x1


def flow_matching_train_time(
    key: PRNGKeyArray,
    batch: int,
    alpha: float = 1.5,
    beta: float = 1.0,
    noise_scale: float = 0.999,
) -> Float[Array, " B"]:
    """Training time t = (s - b) / s with b ~ Beta(alpha, beta), s = noise_scale (release).

    t lies in ((s - 1) / s, 1]: slightly below 0 for b > s, as in the release.
    """
    b = jax.random.beta(key, alpha, beta, (batch,))
    return (noise_scale - b) / noise_scale


def flow_matching_interpolate(
    y0: Float[Array, " B *rest"], noise: Float[Array, " B *rest"], t: Float[Array, " B"]
) -> tuple[Float[Array, " B *rest"], Float[Array, " B *rest"]]:
    """x_t = (1 - t) noise + t y0 and its target velocity y0 - noise, t per sample."""
    tt = _per_sample(t.astype(y0.dtype), y0)
    return (1.0 - tt) * noise + tt * y0, y0 - noise


def release_scene_seed(scene_token: str, eval_seed: int = 27) -> int:
    """The release's evaluation seed: int(md5("{token}:{seed}")[:16], 16) mod (2^63 - 1)."""
    digest = hashlib.md5(f"{scene_token}:{eval_seed}".encode()).hexdigest()
    return int(digest[:16], 16) % (2**63 - 1)


def scene_id_from_token(scene_token: str, eval_seed: int = 27) -> int:
    """A 32-bit scene id for `scene_noise`: the low 32 bits of `release_scene_seed`."""
    return release_scene_seed(scene_token, eval_seed) & 0xFFFFFFFF


def scene_noise(
    key: PRNGKeyArray,
    scene_ids: Int[Array, " B"],
    shape: tuple[int, ...],
    dtype=jnp.float32,
) -> Float[Array, " B *shape"]:
    """Standard normal noise of `shape` per scene, from fold_in(key, scene_id).

    Depends only on (key, id), not on the batch position, so evaluation is reproducible.
    Ids are taken modulo 2^32 (uint32).
    """
    if not isinstance(scene_ids, jax.Array):  # host ids may exceed int32: wrap on the host
        scene_ids = np.asarray(scene_ids, np.uint64).astype(np.uint32)
    ids = jnp.asarray(scene_ids).astype(jnp.uint32)
    if ids.ndim != 1:
        raise ValueError(f"scene_noise.scene_ids: got shape {ids.shape}, wanted (B,)")
    return jax.vmap(lambda i: jax.random.normal(jax.random.fold_in(key, i), shape, dtype))(ids)
