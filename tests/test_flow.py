"""The Flow (residual DiT): official parity, adaLN-Zero init, masks, context caching, grads."""

from __future__ import annotations

import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import load_fixture
from flax import nnx

from cfjax import diffusion
from cfjax.models.flow import Flow, FlowConfig, rope_tables
from cfjax.models.layers import count_params, layer_at, sincos_embedding
from cfjax.models.torch_convert import load_flow, official_param_count

SMALL = FlowConfig(d_model=32, num_heads=4, d_ffn=64, num_blocks=2, num_poses=8, vlm_dim=24)


def rel_err(got, ref) -> float:
    """max |got - ref| / (1 + |ref|), the fixture README's measure."""
    got, ref = np.asarray(got, np.float64), np.asarray(ref, np.float64)
    return float(np.max(np.abs(got - ref) / (1.0 + np.abs(ref))))


def official(name: str):
    z = load_fixture(f"chainflow_official/{name}")
    cfg = FlowConfig.from_official(json.loads(str(z["meta/config_json"])))
    params = {k.removeprefix("param/"): v for k, v in z.items() if k.startswith("param/")}
    return z, cfg, params


@pytest.fixture(scope="module", params=["dit_decoder.npz", "dit_decoder_ext.npz"])
def loaded(request):
    z, cfg, params = official(request.param)
    return z, cfg, params, load_flow(params, cfg)


def abstract(cfg: FlowConfig) -> Flow:
    return nnx.eval_shape(lambda: Flow(cfg, rngs=nnx.Rngs(0)))


def randomized(cfg: FlowConfig, seed: int = 0, std: float = 0.3) -> Flow:
    """A Flow with every parameter random (zero-initialised ones included), no init compiles."""
    graphdef, state = nnx.split(abstract(cfg))
    rng = np.random.default_rng(seed)
    state = jax.tree.map(lambda a: jnp.asarray(std * rng.standard_normal(a.shape), a.dtype), state)
    return nnx.merge(graphdef, state)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _apply(graphdef, method, state, *args):
    return getattr(nnx.merge(graphdef, state), method)(*args)


def jitted(flow: Flow, method: str = "__call__"):
    """flow.method(*args) via nnx.split / jax.jit / nnx.merge; compiles are shared between
    tests that use the same config and shapes."""
    graphdef, state = nnx.split(flow)
    return functools.partial(_apply, graphdef, method, state)


def inputs(cfg: FlowConfig, batch=2, modes=3, length=5, seed=0):
    ks = jax.random.split(jax.random.key(seed), 5)
    return dict(
        noisy=jax.random.normal(ks[0], (batch, modes, cfg.num_poses, 3)),
        t=jax.random.randint(ks[1], (batch,), 0, 1000),
        ego_status=jax.random.normal(ks[2], (batch, 11)),
        vlm=jax.random.normal(ks[3], (batch, length, cfg.vlm_dim)),
        proposals=jax.random.normal(ks[4], (batch, modes, cfg.num_poses, 3)),
    )


# ----------------------------------------------------------------------------- official parity


def test_official_forward_parity_and_param_count(loaded):
    z, cfg, params, flow = loaded
    assert count_params(flow) == official_param_count(params)
    graphdef, state = nnx.split(flow)

    @jax.jit
    def run(state, noisy, t, ego, vlm, proposals):
        fl = nnx.merge(graphdef, state)
        ctx = fl.encode_context(vlm)
        return fl.denoise(noisy, t, ego, ctx, proposals), fl.condition(t, ego), ctx.pooled

    eps, cond, pooled = run(
        state,
        z["input/noisy_sample"],
        z["input/timesteps"],
        z["input/ego_status_last"],
        z["input/vlm_hidden_state"],
        z["input/ar_proposals"],
    )
    assert rel_err(eps, z["output/eps_pred"]) < 1e-4
    assert rel_err(cond, z["inter/time_embed"] + z["inter/ego_condition"]) < 1e-4
    assert rel_err(pooled, z["inter/vlm_tokens"].mean(1)) < 1e-5


def test_official_embeddings():
    z, cfg, _ = official("dit_decoder_ext.npz")
    sin = sincos_embedding(z["emb/sinusoidal_t"], cfg.d_model)
    assert rel_err(sin, z["emb/sinusoidal_out"]) < 1e-4
    cos, sin = rope_tables(z["emb/rope_cos"].shape[2], cfg.head_dim)
    assert rel_err(cos, z["emb/rope_cos"][0, 0]) < 1e-6
    assert rel_err(sin, z["emb/rope_sin"][0, 0]) < 1e-6


def test_loader_rejects_bad_state_dicts():
    _, cfg, params = official("dit_decoder.npz")
    with pytest.raises(ValueError, match="missing"):
        load_flow({k: v for k, v in params.items() if "blocks.1." not in k}, cfg)
    with pytest.raises(ValueError, match="unexpected"):
        load_flow({**params, "extra.weight": np.zeros(3)}, cfg)
    bad = dict(params)
    rows, cols = params["blocks.0.ffn.0.weight"].shape
    bad["blocks.0.ffn.0.weight"] = np.zeros((rows - 1, cols), np.float32)
    with pytest.raises(ValueError, match="blocks.0.ffn.0.weight"):
        load_flow(bad, cfg)
    prefixed = {f"trajectory_decoder.diffusion_decoder.{k}": v for k, v in params.items()}
    prefixed["score_decoder.x"] = np.zeros(2)
    flow = load_flow(prefixed, cfg, prefix="trajectory_decoder.diffusion_decoder.")
    assert count_params(flow) == official_param_count(params)


# ----------------------------------------------------------------------------- properties

PROPOSAL_CFG = FlowConfig(**{**SMALL.__dict__, "use_proposal_tokens": True})


def test_adaln_zero_outputs_exactly_zero_at_init():
    cfg = PROPOSAL_CFG  # every module, the proposal encoder included
    x = inputs(cfg)
    # init in one jit (one compile instead of one per initialiser)
    state = jax.jit(lambda: nnx.state(Flow(cfg, rngs=nnx.Rngs(0))))()
    flow = nnx.merge(nnx.graphdef(abstract(cfg)), state)
    eps = jitted(flow)(x["noisy"], x["t"], x["ego_status"], x["vlm"], None, x["proposals"])
    assert eps.shape == x["noisy"].shape
    assert np.all(np.asarray(eps) == 0.0)
    # the modulations and the output layer start at zero, the rest does not
    for layer in (flow.blocks.adaln, flow.final_adaln, flow.output):  # every block's adaLN
        assert np.all(np.asarray(layer.kernel[...]) == 0.0)
    assert np.any(np.asarray(layer_at(flow.blocks, 1).ffn_in.kernel[...]) != 0.0)


def test_paper_preset_shapes():
    cfg = FlowConfig()

    def run(noisy, t, ego, vlm):
        return Flow(cfg, rngs=nnx.Rngs(0))(noisy, t, ego, vlm)

    out = jax.eval_shape(
        run,
        jax.ShapeDtypeStruct((2, 64, 8, 3), jnp.float32),
        jax.ShapeDtypeStruct((2,), jnp.int32),
        jax.ShapeDtypeStruct((2, 11), jnp.float32),
        jax.ShapeDtypeStruct((2, 256, 1536), jnp.float32),
    )
    assert out.shape == (2, 64, 8, 3)
    per_block = 9 * 256 * 257 + 2 * (4 * 256 * 256 + 256 + 2 * 32) + 2 * 256 * 1024 + 1024 + 256
    assert count_params(abstract(cfg)) > cfg.num_blocks * per_block


def test_jit_and_vmap_equivalence():
    cfg = SMALL
    flow = randomized(cfg)
    x = inputs(cfg)
    args = (x["noisy"], x["t"], x["ego_status"], x["vlm"])
    run = jitted(flow)
    batched = run(*args)
    rows = [run(*(a[i : i + 1] for a in args)) for i in range(2)]
    np.testing.assert_allclose(np.concatenate(rows), batched, atol=1e-5, rtol=1e-5)
    # modes are exchangeable: permuting them permutes the predictions
    perm = np.array([2, 0, 1])
    permuted = run(x["noisy"][:, perm], *args[1:])
    np.testing.assert_allclose(permuted, batched[:, perm], atol=1e-5, rtol=1e-5)


def test_padding_tokens_do_not_change_the_output():
    cfg = SMALL
    release_cfg = FlowConfig(**{**cfg.__dict__, "honour_vlm_mask": False})
    graphdef, state = nnx.split(randomized(cfg))
    release_graphdef = nnx.graphdef(abstract(release_cfg))
    x = inputs(cfg, length=5)
    pad = 10.0 * jax.random.normal(jax.random.key(9), (2, 4, cfg.vlm_dim))
    valid, padding = jnp.ones((2, 5), bool), jnp.zeros((2, 4), bool)

    @jax.jit
    def run(state):
        def eps(gd, vlm, mask):
            return nnx.merge(gd, state)(x["noisy"], x["t"], x["ego_status"], vlm, mask)

        appended = (jnp.concatenate([x["vlm"], pad], 1), jnp.concatenate([valid, padding], 1))
        prepended = (jnp.concatenate([pad, x["vlm"]], 1), jnp.concatenate([padding, valid], 1))
        return (
            eps(graphdef, x["vlm"], valid),
            eps(graphdef, *appended),
            eps(graphdef, *prepended),
            eps(release_graphdef, *appended),  # the release ignores the mask
        )

    ref, appended, prepended, unmasked = run(state)
    np.testing.assert_allclose(appended, ref, atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(prepended, ref, atol=1e-5, rtol=1e-5)
    assert np.max(np.abs(np.asarray(unmasked) - np.asarray(ref))) > 1e-3


def test_fully_padded_context_contributes_nothing():
    flow = randomized(SMALL)
    x = inputs(SMALL, length=5)
    ctx = jitted(flow, "encode_context")(x["vlm"], jnp.zeros((2, 5), bool)).validate()
    assert np.all(np.asarray(ctx.pooled) == 0.0)
    assert ctx.keys.shape == (SMALL.num_blocks, 2, 5, 4, 8)  # (NB, B, L, H, hd)
    with pytest.raises(ValueError, match=r"FlowContext.*values"):
        ctx.replace(values=ctx.values[:, :, :3]).validate()
    eps = jitted(flow, "denoise")(x["noisy"], x["t"], x["ego_status"], ctx)
    assert np.all(np.isfinite(np.asarray(eps)))


def test_cached_context_matches_per_call_projection():
    """One encode_context serves every mode and step: same result as re-projecting per call."""
    from cfjax import diffusion

    cfg = PROPOSAL_CFG
    flow = randomized(cfg, std=0.1)
    x = inputs(cfg, length=6)
    mask = jnp.array([[True] * 6, [True] * 4 + [False] * 2])
    schedule = diffusion.scaled_linear_schedule()
    graphdef, state = nnx.split(flow)

    @jax.jit
    def both(state, t):
        fl = nnx.merge(graphdef, state)
        ctx = fl.encode_context(x["vlm"], mask)
        cached = fl.denoise(x["noisy"], t, x["ego_status"], ctx, x["proposals"])
        naive = fl(x["noisy"], t, x["ego_status"], x["vlm"], mask, x["proposals"])
        refined = fl.sample(x["proposals"], x["ego_status"], ctx, x["noisy"], 3, schedule)

        def naive_eps(z, step_t):
            t_b = jnp.broadcast_to(step_t, (2,))
            return fl(z, t_b, x["ego_status"], x["vlm"], mask, x["proposals"])

        naive_x0 = diffusion.ddim_sample(naive_eps, x["noisy"], schedule, 3)
        return cached, naive, refined, x["proposals"] + naive_x0

    cached, naive, refined, naive_refined = both(state, jnp.array([5, 700]))
    np.testing.assert_allclose(cached, naive, atol=1e-6, rtol=1e-6)
    np.testing.assert_allclose(refined, naive_refined, atol=1e-5, rtol=1e-5)


def test_proposal_tokens_option_and_spaces():
    x = inputs(SMALL)
    shifted = x["proposals"] + 1.0
    args = (x["noisy"], x["t"], x["ego_status"], x["vlm"], None)
    off = jitted(randomized(SMALL))
    np.testing.assert_array_equal(off(*args, x["proposals"]), off(*args, shifted))
    on = jitted(randomized(PROPOSAL_CFG))
    assert np.max(np.abs(np.asarray(on(*args, x["proposals"]) - on(*args, shifted)))) > 1e-3
    with pytest.raises(ValueError, match="proposals"):
        on(*args, None)
    gt = x["proposals"][:, 0] + 0.5
    for space, delta_scale in (("residual", 1.0), ("trajectory", 2.0)):
        cfg = FlowConfig(**{**SMALL.__dict__, "space": space, "delta_scale": delta_scale})
        flow = abstract(cfg)
        y0 = flow.target(gt, x["proposals"])
        back = flow.decode(y0, x["proposals"])
        np.testing.assert_allclose(back, jnp.broadcast_to(gt[:, None], back.shape), atol=1e-6)
        zero = np.asarray(flow.decode(jnp.zeros_like(y0), x["proposals"]))
        np.testing.assert_array_equal(zero, x["proposals"] if space == "residual" else 0.0)


def test_bad_inputs_are_named():
    graphdef, state = nnx.split(abstract(SMALL))
    x = inputs(SMALL)

    def trace(noisy, ego, vlm):
        return jax.eval_shape(lambda s: nnx.merge(graphdef, s)(noisy, x["t"], ego, vlm), state)

    with pytest.raises(ValueError, match="ego_status"):
        trace(x["noisy"], x["ego_status"][:, 3:], x["vlm"])
    with pytest.raises(ValueError, match="vlm_hidden"):
        trace(x["noisy"], x["ego_status"], x["vlm"][..., :10])
    with pytest.raises(ValueError, match="noisy"):
        trace(x["noisy"][:, :, :4], x["ego_status"], x["vlm"])
    with pytest.raises(ValueError, match="head_dim"):
        FlowConfig(d_model=12, num_heads=4)


def test_gradient_matches_finite_differences(x64):
    """d/dtheta of <w, eps_hat> along a random direction, autodiff vs central differences."""
    cfg = FlowConfig(**{**PROPOSAL_CFG.__dict__, "num_blocks": 1})
    flow = randomized(cfg, std=0.2)
    graphdef, params, rest = nnx.split(flow, nnx.Param, ...)
    params = jax.tree.map(lambda a: jnp.asarray(np.asarray(a, np.float64)), params)
    x = {
        k: jnp.asarray(np.asarray(a, np.float64 if k != "t" else a.dtype))
        for k, a in inputs(cfg).items()
    }
    mask = jnp.array([[True] * 5, [True] * 3 + [False] * 2])
    w = jax.random.normal(jax.random.key(4), x["noisy"].shape, jnp.float64)

    def objective(params, noisy):
        fl = nnx.merge(graphdef, params, rest)
        eps = fl(noisy, x["t"], x["ego_status"], x["vlm"], mask, x["proposals"])
        return jnp.sum(w * eps)

    leaves, treedef = jax.tree.flatten(params)
    rng = np.random.default_rng(5)
    v = [jnp.asarray(rng.standard_normal(a.shape)) for a in leaves]
    v_noisy = jnp.asarray(rng.standard_normal(x["noisy"].shape))
    h = 1e-5

    @jax.jit
    def check(params, noisy):
        grads = jax.grad(objective, argnums=(0, 1))(params, noisy)

        def at(s):
            p = jax.tree.unflatten(treedef, [a + s * d for a, d in zip(leaves, v)])
            return objective(p, noisy + s * v_noisy)

        ad = sum(jnp.sum(g * d) for g, d in zip(jax.tree.leaves(grads[0]), v))
        return grads[0], ad + jnp.sum(grads[1] * v_noisy), (at(h) - at(-h)) / (2 * h)

    grads, ad, fd = check(params, x["noisy"])
    for path, g in jax.tree_util.tree_leaves_with_path(grads):
        assert np.any(np.asarray(g) != 0.0), f"no gradient reaches {jax.tree_util.keystr(path)}"
    assert abs(float(fd - ad)) <= 1e-6 * (1.0 + abs(float(ad)))


def _sample_and_train(flow, x, steps):
    ctx = flow.encode_context(x["vlm"], None)
    schedule = diffusion.scaled_linear_schedule(flow.config.num_train_timesteps)
    out = flow.sample(x["proposals"], x["ego_status"], ctx, x["noisy"], steps, schedule)
    gt = x["proposals"][:, 0] + 0.3
    train = flow.train_forward(
        gt, x["proposals"], x["ego_status"], ctx, x["noisy"], x["t"], schedule
    )
    return out, train


def test_sample_prediction_starts_as_the_identity_and_trains_on_y0():
    # Zero-initialised output: an eps model then blows the noise up through DDIM, a sample
    # model returns the proposals unchanged.
    cfg = FlowConfig(**{**SMALL.__dict__, "prediction": "sample"})
    x = inputs(cfg)
    init = jax.jit(lambda: nnx.state(Flow(cfg, rngs=nnx.Rngs(0))))()
    flow = nnx.merge(nnx.graphdef(abstract(cfg)), init)
    out, train = jax.jit(_sample_and_train, static_argnums=2)(flow, x, 4)
    np.testing.assert_allclose(out, x["proposals"], atol=1e-5)
    eps_init = nnx.merge(nnx.graphdef(abstract(SMALL)), init)
    out_eps, _ = jax.jit(_sample_and_train, static_argnums=2)(eps_init, x, 4)
    assert float(jnp.std(out_eps - x["proposals"])) > 5.0  # ~ std(x_T) / sqrt(abar_T)
    # The loss pair is (y0_hat, y0); the implied eps reproduces y0_hat through predict_x0.
    np.testing.assert_array_equal(train.denoiser_pred, train.x0_pred)
    np.testing.assert_array_equal(train.denoiser_target, train.clean_sample)
    schedule = diffusion.scaled_linear_schedule(cfg.num_train_timesteps)
    back = diffusion.predict_x0(schedule, train.noisy_sample, train.eps_pred, x["t"])
    np.testing.assert_allclose(back, train.x0_pred, atol=1e-4)
    # A trained-looking (random) sample model: DDIM with 1 step returns its y0 prediction.
    rand = randomized(cfg)
    out1, _ = jax.jit(_sample_and_train, static_argnums=2)(rand, x, 1)
    t_top = jnp.full((2,), 0, jnp.int32)  # 1 step: t = 0 ("leading" spacing)
    y0 = rand.denoise(x["noisy"], t_top, x["ego_status"], rand.encode_context(x["vlm"], None),
                      x["proposals"])  # fmt: skip
    np.testing.assert_allclose(out1, rand.decode(y0, x["proposals"]), atol=1e-4)
    with pytest.raises(ValueError, match="prediction"):
        FlowConfig(prediction="v")


def test_flow_context_take_selects_samples_on_each_fields_batch_axis():
    from cfjax.models.flow import FlowContext

    rng = np.random.default_rng(0)
    nb, b, length, h, hd, d = 2, 5, 3, 2, 4, 6
    ctx = FlowContext(
        keys=jnp.asarray(rng.standard_normal((nb, b, length, h, hd)), jnp.float32),
        values=jnp.asarray(rng.standard_normal((nb, b, length, h, hd)), jnp.float32),
        pooled=jnp.asarray(rng.standard_normal((b, d)), jnp.float32),
        mask=jnp.asarray(rng.random((b, length)) > 0.5),
    )
    idx = jnp.asarray([4, 0, 0])
    sub = ctx.take(idx).validate()
    np.testing.assert_array_equal(sub.keys, np.asarray(ctx.keys)[:, [4, 0, 0]])
    np.testing.assert_array_equal(sub.values, np.asarray(ctx.values)[:, [4, 0, 0]])
    np.testing.assert_array_equal(sub.pooled, np.asarray(ctx.pooled)[[4, 0, 0]])
    np.testing.assert_array_equal(sub.mask, np.asarray(ctx.mask)[[4, 0, 0]])


def _scene_context_inputs(cfg: FlowConfig, b=2, n=5, length=6, k=3, seed=0):
    rng = np.random.default_rng(seed)
    f32 = functools.partial(jnp.asarray, dtype=jnp.float32)
    return {
        "noisy": f32(rng.standard_normal((b, k, cfg.num_poses, 3))),
        "t": jnp.asarray(rng.integers(0, 1000, b), jnp.int32),
        "ego_status": f32(rng.standard_normal((b, 11))),
        "vlm": f32(rng.standard_normal((b, length, cfg.vlm_dim))),
        "mask": jnp.asarray(np.arange(length)[None] < np.array([[length], [length - 2]])),
        "scene": f32(rng.standard_normal((b, n, cfg.d_model))),
    }


def test_bev_plus_vlm_context_puts_the_scene_tokens_before_the_vlm_tokens():
    import dataclasses

    cfg = dataclasses.replace(SMALL, scene_tokens=True)
    flow = randomized(cfg, seed=3)
    x = _scene_context_inputs(cfg)
    b, n, length = x["scene"].shape[0], x["scene"].shape[1], x["vlm"].shape[1]
    ctx = flow.encode_context(x["vlm"], x["mask"], scene=x["scene"]).validate()
    assert ctx.keys.shape == (cfg.num_blocks, b, n + length, cfg.num_heads, cfg.head_dim)
    # scene tokens are always valid; the VLM mask follows them
    np.testing.assert_array_equal(ctx.mask[:, :n], True)
    np.testing.assert_array_equal(ctx.mask[:, n:], x["mask"])
    # each part's keys are the blocks' projections of that part alone
    vlm = jnp.where(x["mask"][..., None], x["vlm"], 0.0)  # padding is zeroed before use
    tokens = jnp.concatenate([flow.scene_proj(x["scene"]), flow.vlm_proj(vlm)], axis=1)
    for i in range(cfg.num_blocks):
        k, v = layer_at(flow.blocks, i).cross_attn.project_kv(tokens)
        np.testing.assert_allclose(ctx.keys[i], k, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(ctx.values[i], v, rtol=1e-5, atol=1e-5)
    valid = np.asarray(ctx.mask, np.float32)[..., None]
    pooled = (np.asarray(tokens) * valid).sum(1) / valid.sum(1)
    np.testing.assert_allclose(ctx.pooled, pooled, rtol=1e-5, atol=1e-5)
    # NaN in the VLM padding does not reach the context
    vlm = jnp.where(x["mask"][..., None], x["vlm"], jnp.nan)
    again = flow.encode_context(vlm, x["mask"], scene=x["scene"])
    np.testing.assert_allclose(again.keys, ctx.keys, rtol=1e-6, atol=1e-6)
    # the scene is needed exactly when the config says so
    with pytest.raises(ValueError, match="scene_tokens"):
        flow.encode_context(x["vlm"], x["mask"])
    with pytest.raises(ValueError, match=r"scene: got \(2, 5, 7\)"):
        flow.encode_context(x["vlm"], x["mask"], scene=x["scene"][..., :7])
    with pytest.raises(ValueError, match="scene_tokens is False"):
        randomized(SMALL).encode_context(x["vlm"], x["mask"], scene=x["scene"])


def test_bev_plus_vlm_denoiser_is_invariant_to_the_order_of_context_tokens():
    """Cross-attention has no positions on the keys: permuting the scene tokens, or the valid
    VLM tokens, leaves every mode's prediction unchanged; the gradient reaches neither the
    scene tokens nor the VLM states (the Flow does not train what made them)."""
    import dataclasses

    cfg = dataclasses.replace(SMALL, scene_tokens=True)
    flow = randomized(cfg, seed=4)
    x = _scene_context_inputs(cfg)

    def predict(scene, vlm):
        ctx = flow.encode_context(vlm, x["mask"], scene=scene)
        return flow.denoise(x["noisy"], x["t"], x["ego_status"], ctx)

    base = predict(x["scene"], x["vlm"])
    perm = np.random.default_rng(1).permutation(x["scene"].shape[1])
    np.testing.assert_allclose(predict(x["scene"][:, perm], x["vlm"]), base, rtol=2e-5, atol=2e-5)
    vlm_perm = jnp.asarray(x["vlm"]).at[:, :2].set(x["vlm"][:, 1::-1])  # 2 valid tokens swapped
    np.testing.assert_allclose(predict(x["scene"], vlm_perm), base, rtol=2e-5, atol=2e-5)
    # the scene tokens matter: a different scene changes the prediction
    assert not np.allclose(predict(x["scene"] + 1.0, x["vlm"]), base, atol=1e-3)
    grads = jax.grad(lambda s, v: jnp.sum(predict(s, v) ** 2), argnums=(0, 1))(x["scene"], x["vlm"])
    np.testing.assert_array_equal(grads[0], 0.0)
    np.testing.assert_array_equal(grads[1], 0.0)
