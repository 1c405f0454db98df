"""Diffusion schedule, DDIM and flow-matching samplers, and evaluation noise."""

from __future__ import annotations

import json
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import load_fixture
from fixture_config import meta_config
from flax import nnx

from cfjax import diffusion
from cfjax.models.flow import FlowConfig
from cfjax.models.torch_convert import load_flow

SCHEDULE = diffusion.scaled_linear_schedule()


def rel_err(got, ref) -> float:
    """max |got - ref| / (1 + |ref|), the fixture README's measure."""
    got, ref = np.asarray(got, np.float64), np.asarray(ref, np.float64)
    return float(np.max(np.abs(got - ref) / (1.0 + np.abs(ref))))


def test_schedule_matches_fixture():
    z = load_fixture("chainflow_official/dit_decoder.npz")
    SCHEDULE.validate()
    assert rel_err(SCHEDULE.betas, z["sched/betas"]) < 1e-7
    assert rel_err(SCHEDULE.alphas_cumprod, z["sched/alphas_cumprod"]) < 1e-6
    assert float(z["sched/final_alpha_cumprod"]) == 1.0
    bad = diffusion.DiffusionSchedule(SCHEDULE.betas, SCHEDULE.alphas_cumprod[::-1])
    with pytest.raises(ValueError, match="alphas_cumprod"):
        bad.validate()


def test_leading_timesteps():
    z = load_fixture("chainflow_official/dit_decoder.npz")
    for n in (4, 12):
        ts, ratio = diffusion.ddim_timesteps(n)
        np.testing.assert_array_equal(ts, z[f"ddim{n}/timesteps"])
    for n in range(1, 17):
        ts, ratio = diffusion.ddim_timesteps(n)
        assert ts.shape == (n,) and ts[-1] == 0 and ratio == 1000 // n
        assert int(ts[0]) == (n - 1) * (1000 // n)
        assert np.all(np.diff(ts) == -(1000 // n))
    with pytest.raises(ValueError, match="num_steps"):
        diffusion.ddim_timesteps(0)
    with pytest.raises(TypeError, match="max_steps"):
        diffusion.ddim_timesteps(jnp.int32(4))


def test_noising_and_x0_estimate_invert():
    rng = np.random.default_rng(0)
    y0 = rng.standard_normal((4, 5, 8, 3)).astype(np.float32)
    eps = rng.standard_normal(y0.shape).astype(np.float32)
    t = np.array([0, 1, 500, 999], np.int32)

    @jax.jit
    def run(key):
        z_t = diffusion.add_noise(SCHEDULE, y0, eps, t)
        return (
            z_t,
            diffusion.predict_x0(SCHEDULE, z_t, eps, t),
            diffusion.sample_timesteps(key, 256),
        )

    z_t, x0, drawn = run(jax.random.key(0))
    np.testing.assert_allclose(x0, y0, atol=2e-4)
    # at t = 0 almost no noise, at t = 999 almost no signal
    assert np.max(np.abs(z_t[0] - y0[0])) < 0.05
    assert np.sqrt(np.asarray(SCHEDULE.alphas_cumprod)[999]) < 0.03
    assert drawn.dtype == jnp.int32 and int(drawn.min()) >= 0 and int(drawn.max()) <= 999


def _point_mass_eps(y0):
    """The exact eps prediction when the data distribution is a point mass at y0."""

    def eps_fn(x, t):
        abar = SCHEDULE.alphas_cumprod[t]
        return (x - jnp.sqrt(abar) * jnp.broadcast_to(y0, x.shape)) / jnp.sqrt(1.0 - abar)

    return eps_fn


@pytest.mark.parametrize("num_steps", [1, 4, 12, 16])
def test_ddim_with_exact_eps_recovers_the_data(num_steps):
    y0 = jnp.linspace(-3.0, 3.0, 24).reshape(8, 3)
    x_T = jax.random.normal(jax.random.key(num_steps), (5, 8, 3))
    x0 = jax.jit(lambda x: diffusion.ddim_sample(_point_mass_eps(y0), x, SCHEDULE, num_steps))(x_T)
    np.testing.assert_allclose(x0, jnp.broadcast_to(y0, x0.shape), atol=1e-4)


def test_runtime_num_steps_matches_static_and_vmap_over_modes():
    def eps_fn(x, t):  # any deterministic function of (x, t)
        return jnp.tanh(0.7 * x) + 1e-3 * t.astype(x.dtype)

    x_T = jax.random.normal(jax.random.key(1), (3, 6, 8, 3))
    dynamic = jax.jit(lambda x, n: diffusion.ddim_sample(eps_fn, x, SCHEDULE, n, max_steps=16))
    for n in (1, 5, 12, 16):
        static = jax.jit(lambda x, n=n: diffusion.ddim_sample(eps_fn, x, SCHEDULE, n))(x_T)
        np.testing.assert_allclose(dynamic(x_T, n), static, atol=1e-5, rtol=1e-5)
    per_mode = jax.vmap(lambda x: diffusion.ddim_sample(eps_fn, x, SCHEDULE, 4), in_axes=1)
    np.testing.assert_allclose(
        jnp.moveaxis(per_mode(x_T), 0, 1),
        diffusion.ddim_sample(eps_fn, x_T, SCHEDULE, 4),
        atol=1e-5,
        rtol=1e-5,
    )
    with pytest.raises(ValueError, match="return_trace"):
        diffusion.ddim_sample(eps_fn, x_T, SCHEDULE, 4, max_steps=16, return_trace=True)
    with pytest.raises(ValueError, match="num_steps"):
        diffusion.ddim_sample(eps_fn, x_T, SCHEDULE, 17, max_steps=16)


@pytest.mark.parametrize("num_steps", [4, 5])
def test_flow_matching_with_exact_velocity_reaches_the_data(num_steps):
    y0 = jnp.linspace(-3.0, 3.0, 24).reshape(8, 3)

    def velocity(x, t):  # x_t = (1 - t) noise + t y0  =>  v = (y0 - x) / (1 - t)
        return (jnp.broadcast_to(y0, x.shape) - x) / (1.0 - t / 1000.0)

    @jax.jit
    def run(key):
        k1, k2 = jax.random.split(key)
        x1 = diffusion.flow_matching_sample(velocity, jax.random.normal(k1, (4, 8, 3)), num_steps)
        t = diffusion.flow_matching_train_time(k2, 512)
        return (
            x1,
            t,
            *diffusion.flow_matching_interpolate(jnp.ones((512, 8, 3)), jnp.zeros((512, 8, 3)), t),
        )

    x1, t, x_t, v = run(jax.random.key(num_steps))
    np.testing.assert_allclose(x1, np.broadcast_to(y0, x1.shape), atol=1e-4)
    # b in (0, 1) puts t in ((s - 1) / s, 1]: the release's formula dips just below 0
    assert float(t.min()) >= (0.999 - 1.0) / 0.999 and float(t.max()) <= 1.0
    np.testing.assert_allclose(x_t[:, 0, 0], t, atol=1e-6)
    np.testing.assert_array_equal(v, 1.0)


def test_scene_noise_is_a_function_of_the_scene_id():
    z = load_fixture("chainflow_official/dit_decoder.npz")
    meta = meta_config(z)
    seed = int(meta["diffusion_eval_noise_seed"])
    shape = (int(meta["proposal_num"]), int(meta["num_poses"]), 3)
    tokens = z["input/scenario_tokens"]
    seeds = [diffusion.release_scene_seed(str(s), seed) for s in tokens]
    np.testing.assert_array_equal(np.array(seeds, np.int64), z["input/stable_seeds"])
    ids = np.array([diffusion.scene_id_from_token(str(s)) for s in tokens])
    key = jax.random.key(seed)
    noise = diffusion.scene_noise(key, ids, shape)
    assert noise.shape == (len(tokens), *shape)
    reordered = diffusion.scene_noise(key, ids[::-1], shape)
    np.testing.assert_array_equal(reordered, noise[::-1])
    np.testing.assert_array_equal(diffusion.scene_noise(key, ids[:1], shape)[0], noise[0])
    assert not np.allclose(noise[0], noise[1])


def _official_flow(name):
    z = load_fixture(f"chainflow_official/{name}")
    cfg = FlowConfig.from_official(json.loads(str(z["meta/config_json"])))
    params = {k.removeprefix("param/"): v for k, v in z.items() if k.startswith("param/")}
    return z, load_flow(params, cfg)


@pytest.mark.parametrize("name", ["dit_decoder.npz", "dit_decoder_ext.npz"])
def test_sampling_runs_match_fixture(name):
    """DDIM (N = 4, 12), flow matching (N = 4) and the training forward, official weights."""
    z, flow = _official_flow(name)
    graphdef, state = nnx.split(flow)
    meta = meta_config(z)
    assert meta.get("ddim_beta_schedule", "scaled_linear") == "scaled_linear"
    schedule = diffusion.scaled_linear_schedule(int(meta.get("ddim_num_train_timesteps", 1000)))
    # Every sampling run the fixture holds (ddim<N>/, fm<N>/), whatever its step counts.
    runs = sorted(int(m[1]) for k in z if (m := re.fullmatch(r"ddim(\d+)/initial_noise", k)))
    fm_runs = sorted(int(m[1]) for k in z if (m := re.fullmatch(r"fm(\d+)/initial_noise", k)))
    assert runs, f"{name} holds no DDIM run"
    ego, vlm, proposals = (
        z["input/ego_status_last"],
        z["input/vlm_hidden_state"],
        z["input/ar_proposals"],
    )

    @jax.jit
    def run(state):
        fl = nnx.merge(graphdef, state)
        ctx = fl.encode_context(vlm)  # projected once for every run, mode and step

        def eps_fn(x, t):
            return fl.denoise(x, jnp.broadcast_to(t, (x.shape[0],)), ego, ctx, proposals)

        out = {}
        for n in runs:
            noise = z[f"ddim{n}/initial_noise"]
            _, out[f"ddim{n}"] = diffusion.ddim_sample(
                eps_fn, noise, schedule, n, return_trace=True
            )
            out[f"ddim{n}/decoded"] = fl.sample(proposals, ego, ctx, noise, n, schedule)
        for n in fm_runs:
            out[f"fm{n}"] = fl.sample(
                proposals, ego, ctx, z[f"fm{n}/initial_noise"], n, method="flow_matching"
            )
        out["train"] = fl.train_forward(
            z["train/gt_trajectory"],
            proposals,
            ego,
            ctx,
            z["train/noise"],
            z["train/timesteps"],
            schedule,
        )
        return out

    out = run(state)
    for n in runs:
        trace = out[f"ddim{n}"].validate()
        np.testing.assert_array_equal(trace.timesteps, z[f"ddim{n}/timesteps"])
        assert rel_err(trace.prediction, z[f"ddim{n}/eps_per_step"]) < 1e-3
        assert rel_err(trace.sample_in, z[f"ddim{n}/sample_in_per_step"]) < 1e-3
        assert rel_err(trace.pred_x0, z[f"ddim{n}/pred_x0_per_step"]) < 1e-3
        assert rel_err(trace.sample_out, z[f"ddim{n}/sample_out_per_step"]) < 1e-3
        assert rel_err(trace.sample_out[-1], z[f"ddim{n}/final_sample"]) < 1e-3
        assert rel_err(out[f"ddim{n}/decoded"], z[f"ddim{n}/decoded_proposals"]) < 1e-3
    for n in fm_runs:
        np.testing.assert_array_equal(
            diffusion.flow_matching_timesteps(n), z[f"fm{n}/timesteps"][:, 0]
        )
        assert rel_err(out[f"fm{n}"], z[f"fm{n}/decoded_proposals"]) < 1e-3
    train = out["train"].validate()
    assert rel_err(train.noisy_sample, z["train/noisy_sample"]) < 1e-4
    assert rel_err(train.eps_pred, z["train/pred_eps"]) < 1e-4
    assert rel_err(train.decoded, z["train/decoded_proposals"]) < 1e-3
