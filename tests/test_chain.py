"""The Chain: AR decoder and multi-stage Chain against the official fixtures, plus properties."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import load_fixture
from fixture_config import chainflow_config
from flax import nnx
from procs import O0_COMPILER_OPTIONS

from cfjax.kinematics import rollout_bicycle_chain, rollout_unicycle
from cfjax.models import torch_convert as tc
from cfjax.models.chain import ARDecoder, Chain, ChainConfig, initial_speed
from cfjax.models.encoder import EgoEncoder
from cfjax.models.layers import count_params, layer_at
from cfjax.models.losses import trajectory_loss

SMALL = ChainConfig(
    d_model=16, d_ffn=32, num_heads=2, num_modes=3, num_poses=4, num_refiner_layers=1,
    refiner_num_heads=2,
)  # fmt: skip


def assert_parity(got, want, tol=1e-4, name=""):
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    assert got.shape == want.shape, name
    rel_l2 = np.linalg.norm(got - want) / max(np.linalg.norm(want), 1e-12)
    worst = np.max(np.abs(got - want) / (1.0 + np.abs(want)))
    assert rel_l2 < tol and worst < tol, f"{name}: rel L2 {rel_l2:.2e}, max {worst:.2e}"


# Tests run each tiny program once or twice, so XLA's compile time dominates: compile
# with the CPU backend's cheap settings (numerics are unchanged up to float rounding).
CHEAP_COMPILE = O0_COMPILER_OPTIONS


def fast_jit(fn):
    """`jax.jit(fn)` compiled with `CHEAP_COMPILE`, cached per input structure and shapes."""
    jitted, cache = jax.jit(fn), {}

    def call(*args):
        leaves, tree = jax.tree.flatten(args)
        key = (tree, tuple((np.shape(x), str(getattr(x, "dtype", type(x)))) for x in leaves))
        if key not in cache:
            cache[key] = jitted.lower(*args).compile(compiler_options=CHEAP_COMPILE)
        return cache[key](*args)

    return call


def normal(seed, shape):
    """Standard-normal float32 test inputs (numpy: no XLA compile per shape)."""
    return np.random.default_rng(seed).standard_normal(shape).astype(np.float32)


def build(factory):
    """A module from its constructor, with the random init compiled as one cheap program."""
    graphdef, _ = nnx.split(nnx.eval_shape(factory))
    return nnx.merge(graphdef, fast_jit(lambda: nnx.split(factory())[1])())


def abstract(factory):
    """A module without its random init (every parameter is then loaded from a fixture)."""
    return nnx.eval_shape(factory)


def apply(module, *args, **kwargs):
    """Run a module functionally: split once, merge inside a jitted function."""
    graphdef, state = nnx.split(module)
    run = fast_jit(lambda state, args, kwargs: nnx.merge(graphdef, state)(*args, **kwargs))
    return run(state, args, kwargs)


@pytest.fixture(scope="module")
def ar_fixture():
    z = load_fixture("chainflow_official/ar_decoder.npz")
    config = chainflow_config(z).chain
    decoder = abstract(lambda: ARDecoder(config, rngs=nnx.Rngs(0)))
    tc.load_ar_decoder(decoder, tc.fixture_state_dict(z))
    return z, decoder, config


def test_ar_decoder_parity(ar_fixture):
    z, decoder, config = ar_fixture
    inputs = (z["input/traj_tokens"], z["input/scene_features"], z["input/ego_status_last"])
    out = apply(decoder, *inputs)
    checks = {
        "output/poses": out.poses,
        "output/controls": out.controls,
        "inter/controls_raw_preclamp": out.controls_raw,
        "inter/speed_before_step": out.speed_before,
        "inter/speed_after_step": out.speed_after,
        "inter/query_after_blocks": out.queries,
        "inter/hidden_after_update": out.hiddens,
        "inter/state_embed": out.state_embeds,
    }
    for key, got in checks.items():
        assert_parity(got, z[key], name=key)
    assert_parity(decoder.time_embedding(), z["inter/time_emb_all"], name="time_emb_all")
    # The poses are the Chain integrator's rollout of the clamped controls.
    speed0 = initial_speed(jnp.asarray(z["input/ego_status_last"]), 3)[:, None]
    np.testing.assert_allclose(
        out.poses, rollout_unicycle(speed0, out.controls, config.dt)[0], atol=1e-5
    )
    no_ego = apply(decoder, *inputs[:2], None)
    assert_parity(no_ego.poses, z["output/poses_no_ego_status"], name="poses_no_ego_status")


def test_ar_decoder_param_count_and_loader_is_strict(ar_fixture):
    z, decoder, _ = ar_fixture
    sd = tc.fixture_state_dict(z)
    assert count_params(decoder) == sum(v.size for v in sd.values())
    assert tc.unmatched_keys(sd, tc.ar_decoder_map()) == []
    fresh = nnx.clone(decoder)
    with pytest.raises(KeyError, match="cross_attn.in_proj_bias"):
        tc.load_ar_decoder(fresh, {k: v for k, v in sd.items() if k != "cross_attn.in_proj_bias"})
    bad = dict(sd, **{"ffn.0.weight": sd["ffn.0.weight"][:, :-1]})
    bad = {k: (v if k == "ffn.0.weight" else v + 1.0) for k, v in bad.items()}
    with pytest.raises(ValueError, match="ffn.0.weight"):
        tc.load_ar_decoder(fresh, bad)
    # A failed load changes nothing.
    np.testing.assert_array_equal(fresh.cross_norm.bias[...], sd["cross_norm.bias"])


def test_chain_e2e_parity():
    z = load_fixture("chainflow_official/e2e_heads.npz")
    sd = tc.fixture_state_dict(z)
    config = chainflow_config(z).chain
    chain = tc.load_chain(abstract(lambda: Chain(config, rngs=nnx.Rngs(0))), sd)
    ego = tc.load_ego_encoder(abstract(lambda: EgoEncoder(config.d_model, rngs=nnx.Rngs(0))), sd)
    chain_keys = [k for k in sd if k.startswith("trajectory_decoder.") and "diffusion" not in k]
    assert count_params(chain) == sum(sd[k].size for k in chain_keys)
    assert (
        tc.unmatched_keys(
            {k: sd[k] for k in chain_keys},
            tc.chain_map(config.num_refiner_layers),
            "trajectory_decoder.",
        )
        == []
    )
    ego_token = apply(ego, z["input/ego_status_last"])
    assert_parity(ego_token, z["inter/ego_token"], name="ego_token")
    out = apply(chain, ego_token, z["input/scene_features"], z["input/ego_status_last"])
    assert_parity(out.refiner_tokens, z["inter/refiner_tokens"], name="refiner_tokens")
    assert_parity(out.proposal_list, z["output/proposal_list"], name="proposal_list")


def _small_inputs(batch=3, num_scene=7, seed=0):
    ego_token = normal(seed, (batch, 1, SMALL.d_model))
    scene = normal(seed + 1, (batch, num_scene, SMALL.d_model))
    ego_status = normal(seed + 2, (batch, 11)) * 3.0
    return ego_token, scene, ego_status


@pytest.fixture(scope="module")
def small_chain():
    """One small Chain shared by the property tests (building modules compiles XLA code)."""
    return build(lambda: Chain(SMALL, rngs=nnx.Rngs(0)))


def test_shapes_paper_preset_eval_shape():
    config = ChainConfig()
    shapes = nnx.eval_shape(lambda: Chain(config, rngs=nnx.Rngs(0)))
    graphdef, state = nnx.split(shapes)
    b, n = 2, 64
    out = jax.eval_shape(
        lambda s, e, sc, eg: nnx.merge(graphdef, s)(e, sc, eg),
        state,
        jax.ShapeDtypeStruct((b, 1, 256), jnp.float32),
        jax.ShapeDtypeStruct((b, n, 256), jnp.float32),
        jax.ShapeDtypeStruct((b, 11), jnp.float32),
    )
    assert out.proposal_list.shape == (5, b, 64, 8, 3)
    assert out.controls_list.shape == (5, b, 64, 8, 2)
    assert out.refiner_tokens.shape == (4, b, 64, 256)


def test_jit_vmap_equivalence(small_chain):
    chain = small_chain
    ego_token, scene, ego_status = _small_inputs()
    batched = apply(chain, ego_token, scene, ego_status).proposal_list
    graphdef, state = nnx.split(chain)

    def one(e, s, g):
        return nnx.merge(graphdef, state)(e[None], s[None], g[None]).proposal_list[:, 0]

    per_sample = fast_jit(jax.vmap(one, out_axes=1))(ego_token, scene, ego_status)
    np.testing.assert_allclose(per_sample, batched, atol=2e-5)


def test_scene_mask_equals_dropping_the_padded_tokens(small_chain):
    chain = small_chain
    ego_token, scene, ego_status = _small_inputs(num_scene=7)
    mask = jnp.arange(7)[None, :] < 5
    masked = apply(chain, ego_token, scene, ego_status, scene_mask=jnp.repeat(mask, 3, 0))
    cut = apply(chain, ego_token, scene[:, :5], ego_status)
    np.testing.assert_allclose(masked.proposal_list, cut.proposal_list, atol=2e-5)


def test_control_head_small_init(small_chain):
    """Xavier gain 0.01 on the last layer: at init the rollout is nearly constant-speed
    straight driving at v0."""
    decoder = layer_at(small_chain.ar_decoders, 0)
    kernel = np.asarray(decoder.delta_head.fc2.kernel[...])
    bound = SMALL.control_init_gain * np.sqrt(6.0 / (SMALL.d_model + 2))  # Xavier uniform
    assert np.abs(kernel).max() <= bound
    ego_token, scene, ego_status = _small_inputs()
    tokens = jnp.broadcast_to(ego_token, (3, SMALL.num_modes, SMALL.d_model))
    out = apply(decoder, tokens, scene, ego_status)
    assert np.abs(out.controls).max() < 0.05
    assert np.abs(out.poses[..., 2]).max() < 0.05 * SMALL.dt * SMALL.num_poses
    np.testing.assert_allclose(out.speed_after, out.speed_before, atol=0.05 * SMALL.dt)


def test_dropout_is_keyed_and_off_without_key(small_chain):
    decoder = layer_at(small_chain.ar_decoders, 0)
    assert SMALL.dropout_rate == 0.1
    ego_token, scene, ego_status = _small_inputs()
    tokens = jnp.broadcast_to(ego_token, (3, SMALL.num_modes, SMALL.d_model))
    graphdef, state = nnx.split(decoder)
    run = fast_jit(lambda key: nnx.merge(graphdef, state)(tokens, scene, ego_status, None, key))
    keys = jax.random.split(jax.random.key(3), 2)
    train_a, train_b, other = run(keys[0]).queries, run(keys[0]).queries, run(keys[1]).queries
    evaluated = apply(decoder, tokens, scene, ego_status).queries
    np.testing.assert_array_equal(train_a, train_b)
    assert not np.allclose(train_a, evaluated) and not np.allclose(train_a, other)


def test_gradients_reach_every_parameter(small_chain):
    chain = small_chain
    ego_token, scene, ego_status = _small_inputs()
    target = normal(9, (3, SMALL.num_poses, 3))
    graphdef, params, rest = nnx.split(chain, nnx.Param, ...)

    def loss(params, prev_weight):
        out = nnx.merge(graphdef, params, rest)(ego_token, scene, ego_status)
        return trajectory_loss(out.proposal_list, target, prev_weight=prev_weight).loss

    grad_fn = fast_jit(jax.grad(loss))
    grads = grad_fn(params, 0.5)
    norms = {
        ".".join(map(str, p)): float(jnp.abs(v[...]).sum()) for p, v in nnx.to_flat_state(grads)
    }
    assert all(n > 0 for n in norms.values()), [k for k, n in norms.items() if n == 0]
    # The release's prev_weight = 0 keeps only the last stage: AR_0 (row 0 of the stacked
    # AR decoders) gets no gradient, every other parameter does.
    for path, v in nnx.to_flat_state(grad_fn(params, 0.0)):
        g = np.abs(np.asarray(v[...]))
        if path[0] == "ar_decoders":
            assert g[0].sum() == 0.0 and all(g[i].sum() > 0 for i in range(1, len(g))), path
        else:
            assert g.sum() > 0, path


def test_state_embedding_is_detached(small_chain):
    """The state embedding sees the pose through stop_gradient: the control head influences
    later state embeddings only through the pose, so their gradient wrt it is exactly 0,
    while the poses themselves stay differentiable wrt the control head."""
    decoder = layer_at(small_chain.ar_decoders, 0)
    ego_token, scene, ego_status = _small_inputs()
    tokens = jnp.broadcast_to(ego_token, (3, SMALL.num_modes, SMALL.d_model))
    graphdef, head, rest = nnx.split(decoder, nnx.PathContains("delta_head"), ...)

    def outputs(head):
        return nnx.merge(graphdef, head, rest)(tokens, scene, ego_status)

    @fast_jit
    def grads(head):
        return jax.grad(lambda h: outputs(h).state_embeds.sum())(head), jax.grad(
            lambda h: outputs(h).poses.sum()
        )(head)

    g_state, g_poses = grads(head)

    def total(field):
        grads = {"state_embeds": g_state, "poses": g_poses}[field]
        return sum(float(jnp.abs(g).sum()) for g in jax.tree.leaves(grads))

    assert total("state_embeds") == 0.0
    assert total("poses") > 0.0


def test_bicycle_kinematics_option(small_chain):
    """With kinematics='bicycle' the poses are `rollout_bicycle_chain` of the controls."""
    config = ChainConfig(**{**SMALL.__dict__, "kinematics": "bicycle"})
    decoder = nnx.merge(
        nnx.graphdef(abstract(lambda: ARDecoder(config, rngs=nnx.Rngs(0)))),
        nnx.state(layer_at(small_chain.ar_decoders, 0)),
    )
    # Scale the small-init control head up so that steering and the clip are exercised.
    kernel = decoder.delta_head.fc2.kernel
    kernel.set_value(kernel[...] * 1000.0)
    ego_token, scene, ego_status = _small_inputs()
    tokens = np.broadcast_to(ego_token, (3, SMALL.num_modes, SMALL.d_model))
    out = apply(decoder, tokens, scene, ego_status)
    speed0 = initial_speed(jnp.asarray(ego_status), 3)[:, None]
    want, _ = rollout_bicycle_chain(speed0, out.controls, SMALL.dt, config.wheelbase)
    # float32, two compiled programs: a last-bit difference in a heading's sin / cos / tan
    # moves later positions by up to ~v dt ulp(theta) per step (1.4e-5 m at 1.7 m measured
    # under the suite's XLA flags), so the bound is relative as well as absolute.
    np.testing.assert_allclose(out.poses, want, rtol=1e-5, atol=1e-5)
    assert np.abs(out.controls[..., 1]).max() > config.max_steer
    with pytest.raises(ValueError, match="kinematics"):
        ChainConfig(kinematics="tricycle")
