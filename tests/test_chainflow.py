"""The whole model: official end-to-end parity, preset shapes, jit == eager, stage-I filter."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import load_fixture
from fixture_config import chainflow_config, meta_config, tiny_encoder
from flax import nnx

from cfjax.models import chainflow as cf
from cfjax.models import convert
from cfjax.models import torch_convert as tc
from cfjax.training.objectives import stage_one_loss, stage_two_loss

BEV_CHANNELS, BEV_SIZE, VLM_DIM = 3, 16, 24


def assert_parity(got, want, tol, name):
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    assert got.shape == want.shape, f"{name}: {got.shape} vs {want.shape}"
    rel_l2 = np.linalg.norm(got - want) / max(np.linalg.norm(want), 1e-12)
    worst = np.max(np.abs(got - want) / (1.0 + np.abs(want)))
    assert rel_l2 < tol and worst < tol, f"{name}: rel L2 {rel_l2:.2e}, max {worst:.2e}"


@pytest.fixture(scope="module")
def official():
    z = load_fixture("chainflow_official/e2e_heads.npz")
    sd = tc.fixture_state_dict(z)
    config = chainflow_config(z, encoder=tiny_encoder(z))
    return z, sd, config, convert.load_chainflow(sd, config)


@jax.jit
def _chain_stages(model_state, graphdef, ego_status, scene):
    model = nnx.merge(graphdef, model_state)
    return model.chain(model.ego_encoder(ego_status), scene, ego_status).proposal_list


def test_e2e_parity_with_the_official_heads(official):
    z, sd, config, model = official
    meta = meta_config(z)
    assert config.flow.honour_vlm_mask is False
    assert config.num_modes == meta["proposal_num"]
    assert config.chain.refiner_num_heads == config.scorer.num_heads == meta["refiner_num_heads"]
    graphdef, state = nnx.split(model)
    scene = jnp.asarray(z["input/scene_features"])
    ego_status = jnp.asarray(z["input/ego_status_last"])

    steps = config.ddim_steps  # the fixture's diffusion_num_inference_steps

    def plan(s, scene, ego_status, noise, vlm_hidden):
        return nnx.merge(graphdef, s).plan_from_tokens(scene, ego_status, noise, steps, vlm_hidden)

    noise = jnp.asarray(z["inter/diffusion_initial_noise"])
    out = jax.jit(plan)(state, scene, ego_status, noise, jnp.asarray(z["input/vlm_hidden_state"]))
    stages = _chain_stages(state, graphdef, ego_status, scene)
    tol = 1e-3  # the README's tolerance for the end-to-end file (chained float32 modules)
    assert_parity(stages, z["output/proposal_list"], tol, "proposal_list")
    assert_parity(out.proposals, z["output/proposal_list"][-1], tol, "AR proposals")
    assert_parity(out.candidates, z["output/proposals"], tol, "proposals (after the DiT)")
    assert_parity(out.score, z["output/pdm_score"], tol, "pdm_score")
    np.testing.assert_array_equal(out.selected, z["output/selected_idx"])
    assert_parity(out.trajectory, z["output/trajectory"], tol, "trajectory")
    for i, head in enumerate(("no_at_fault_collisions", "drivable_area_compliance",
                              "time_to_collision_within_bound", "ego_progress",
                              "driving_direction_compliance", "comfort")):  # fmt: skip
        assert_parity(out.logits[..., i], z[f"output/logit/{head}"], tol, head)


def test_loaded_parameter_counts_equal_the_state_dict(official):
    z, sd, config, model = official
    heads = {k: v for k, v in nnx.to_flat_state(nnx.state(model, nnx.Param)) if k[0] != "encoder"}
    n_heads = sum(int(v.get_value().size) for v in heads.values())
    rope = "trajectory_decoder.diffusion_decoder.rotary_embedder.inv_freq"
    want = sum(v.size for k, v in sd.items() if k != rope)
    assert n_heads == convert.official_heads_param_count(sd) == want
    assert cf.count_params(model) == want + cf.count_params(model.encoder)
    assert convert.official_head_names(sd) == sorted(sd)  # the fixture has no backbone


def test_load_is_strict(official):
    z, sd, config, _ = official
    missing = {k: v for k, v in sd.items() if k != "score_decoder.pos_embed.0.bias"}
    with pytest.raises(KeyError, match="pos_embed.0.bias"):
        convert.load_chainflow(missing, config)
    with pytest.raises(KeyError, match="unused"):
        convert.load_chainflow({**sd, "score_decoder.extra.weight": np.zeros(3)}, config)
    with pytest.raises(ValueError, match="use_flow"):
        convert.load_chainflow(sd, dataclasses.replace(config, use_flow=False))


def fake_batch(batch: int, config: cf.ChainFlowConfig, seed: int = 0, vlm_len: int = 5):
    rng = np.random.default_rng(seed)
    mask = np.arange(vlm_len)[None] < rng.integers(1, vlm_len + 1, batch)[:, None]
    c, h = config.encoder.in_channels, config.encoder.image_size[0]
    expert = np.cumsum(rng.uniform(0, 2, (batch, 8, 3)) * [1, 0.1, 0.01], 1)
    return {
        "bev": jnp.asarray(rng.standard_normal((batch, c, h, h)), jnp.float32),
        "ego_status": jnp.asarray(rng.standard_normal((batch, 11)), jnp.float32),
        "scene_id": jnp.arange(batch, dtype=jnp.int32) + 7,
        "vlm_hidden": jnp.asarray(rng.standard_normal((batch, vlm_len, config.flow.vlm_dim))),
        "vlm_mask": jnp.asarray(mask),
        "expert": jnp.asarray(expert, jnp.float32),
        "expert_long": jnp.asarray(expert * 1.2, jnp.float32),
    }


def abstract_batch(batch: int, config: cf.ChainFlowConfig, vlm_len: int):
    enc = config.encoder
    return {
        "images": jax.ShapeDtypeStruct((batch, enc.num_views, *enc.image_size, 3), jnp.float32),
        "ego_status": jax.ShapeDtypeStruct((batch, 11), jnp.float32),
        "scene_id": jax.ShapeDtypeStruct((batch,), jnp.int32),
        "vlm_hidden": jax.ShapeDtypeStruct((batch, vlm_len, config.flow.vlm_dim), jnp.bfloat16),
        "vlm_mask": jax.ShapeDtypeStruct((batch, vlm_len), jnp.bool_),
    }


@pytest.mark.parametrize("preset", ["small", "paper"])
def test_plan_shapes_of_both_presets(preset):
    if preset == "small":
        config = cf.ChainFlowConfig.small(3, bev_size=BEV_SIZE, vlm_dim=VLM_DIM)
        config = dataclasses.replace(
            config, encoder=dataclasses.replace(config.encoder, in_channels=3)
        )
    else:
        config = cf.ChainFlowConfig.paper()
    model = nnx.eval_shape(lambda: cf.ChainFlow(config, rngs=nnx.Rngs(0)))
    graphdef, state = nnx.split(model)
    b, k, p = 2, config.num_modes, config.chain.num_poses
    out = jax.eval_shape(
        lambda s, batch: cf.plan(graphdef, s, batch, 4), state, abstract_batch(b, config, 11)
    )
    assert out.trajectory.shape == (b, p, 3) and out.selected.shape == (b,)
    assert out.candidates.shape == out.proposals.shape == (b, k, p, 3)
    assert out.score.shape == (b, k) and out.logits.shape == (b, k, 6)
    assert out.trajectory.dtype == jnp.float32
    if preset == "paper":
        assert (config.encoder.d_model, k, config.flow.num_blocks) == (256, 64, 12)
        assert config.encoder.num_output_tokens == 64  # 4 cameras x 16 scene tokens
        n = cf.count_params(model)
        assert 50_000_000 < n < 70_000_000, n  # ViT-S/14 (22 M) + LoRA + heads


def small_config(**overrides) -> cf.ChainFlowConfig:
    """The small preset, one ViT block and two DiT blocks fewer (keeps eager runs short)."""
    config = cf.ChainFlowConfig.small(BEV_CHANNELS, bev_size=BEV_SIZE, vlm_dim=VLM_DIM)
    return dataclasses.replace(
        config, encoder=dataclasses.replace(config.encoder, depth=1),
        flow=dataclasses.replace(config.flow, num_blocks=2), **overrides,
    )  # fmt: skip


def random_model(config: cf.ChainFlowConfig, seed: int) -> cf.ChainFlow:
    """Every parameter random (zero-initialised ones and LoRA's B included), no init compiles;
    LayerNorm scales near 1, kernels (..., fan_in, out) with std 1 / sqrt(fan_in), so that the
    activations stay O(1) and no sigmoid saturates (a saturated scorer head has no gradient)."""
    graphdef, state = nnx.split(nnx.eval_shape(lambda: cf.ChainFlow(config, rngs=nnx.Rngs(0))))
    rng = np.random.default_rng(seed)
    flat = []
    for path, var in nnx.to_flat_state(state):
        std = 1.0 / np.sqrt(var.shape[-2]) if path[-1] == "kernel" else 0.2
        value = std * rng.standard_normal(var.shape)
        value = value + (path[-1] == "scale")
        flat.append((path, var.replace(jnp.asarray(value, var.dtype))))
    return nnx.merge(graphdef, nnx.from_flat_state(flat))


@pytest.fixture(scope="module")
def small_model():
    config = small_config()
    return config, random_model(config, 3)


def test_plan_jit_equals_eager_and_is_deterministic(small_model):
    config, model = small_model
    batch = fake_batch(2, config)
    graphdef, state = nnx.split(model)
    jitted = jax.jit(cf.plan, static_argnums=(0, 3))(graphdef, state, batch, 2)
    eager = cf.plan(graphdef, state, batch, 2)
    for name in ("trajectory", "candidates", "proposals", "score", "logits"):
        np.testing.assert_allclose(
            getattr(jitted, name), getattr(eager, name), rtol=2e-4, atol=2e-4, err_msg=name
        )
    np.testing.assert_array_equal(jitted.selected, eager.selected)
    chosen = np.take_along_axis(
        np.asarray(jitted.candidates), np.asarray(jitted.selected)[:, None, None, None], 1
    )[:, 0]
    np.testing.assert_array_equal(jitted.trajectory, chosen)
    again = jax.jit(cf.plan, static_argnums=(0, 3))(graphdef, state, batch, 2)
    np.testing.assert_array_equal(again.trajectory, jitted.trajectory)
    # A traced N (one compilation for every N) gives the static-N plan.
    traced = jax.jit(lambda s, b, n: cf.plan_module(nnx.merge(graphdef, s), b, n, max_steps=16))
    out = traced(state, batch, jnp.int32(2))
    np.testing.assert_allclose(out.candidates, jitted.candidates, rtol=2e-4, atol=2e-4)
    # Bad inputs are named before any work is done.
    scene = jnp.zeros((2, config.encoder.num_output_tokens, config.encoder.d_model))
    noise = cf.eval_noise(batch["scene_id"], config.num_modes, 8)
    with pytest.raises(ValueError, match="noise"):
        model.plan_from_tokens(scene, batch["ego_status"], noise[:, :3], 2, batch["vlm_hidden"])
    with pytest.raises(ValueError, match="scene"):
        model.plan_from_tokens(scene[..., :5], batch["ego_status"], noise, 2)


def test_stage_one_trains_lora_and_heads_only():
    config = small_config(use_flow=False, encoder_pretrained=True)
    # Random LoRA B (zero at init, which would leave A without a gradient), as after training.
    model = random_model(config, 5)
    trainable_filter = cf.trainable_filter(config, 1)
    graphdef, trainable, frozen = nnx.split(model, trainable_filter, ...)
    train_paths = [p for p, _ in nnx.to_flat_state(trainable)]
    frozen_paths = [p for p, _ in nnx.to_flat_state(nnx.state(model, nnx.Param))]
    frozen_paths = [p for p in frozen_paths if p not in set(train_paths)]
    assert frozen_paths and all(p[:2] == ("encoder", "backbone") for p in frozen_paths)
    assert not any(str(p[-1]).startswith("lora") for p in frozen_paths)
    assert all(p[:2] != ("encoder", "backbone") or str(p[-1]).startswith("lora")
               for p in train_paths)  # fmt: skip
    assert any(str(p[-1]).startswith("lora") for p in train_paths)
    batch = fake_batch(2, config)

    def loss(train, frozen):
        return stage_one_loss(nnx.merge(graphdef, train, frozen), batch, None, False)[0]

    grads_train, grads_frozen = jax.jit(jax.grad(loss, argnums=(0, 1)))(trainable, frozen)
    # Only the last AR stage's L1 survives (prev_weight 0), and the refiner works in token
    # space, so AR decoder 0 (row 0 of the stacked decoders) is the one trainable part
    # without a gradient.
    zero = []
    for p, g in nnx.to_flat_state(grads_train):
        g = np.abs(np.asarray(g.get_value()))
        rows = g[1:] if p[:2] == ("chain", "ar_decoders") else g[None]
        if p[:2] == ("chain", "ar_decoders") and g[0].sum() != 0:
            zero.append((p, "AR_0 has a gradient"))
        zero += [(p, i) for i, row in enumerate(rows) if row.sum() == 0]
    assert zero == [], zero
    # The frozen backbone would get gradients (the filter, not the graph, stops it) ...
    assert all(float(jnp.abs(g.get_value()).sum()) > 0 for _, g in nnx.to_flat_state(grads_frozen)
               if g.get_value().ndim >= 2)  # fmt: skip
    # ... and only the trainable set is what the stage-I optimizer sees.
    assert cf.trainable_filter(config, 2) is nnx.Param
    not_pretrained = dataclasses.replace(config, encoder_pretrained=False)
    assert cf.trainable_filter(not_pretrained, 1) is nnx.Param


@pytest.mark.parametrize("stage", [1, 2])
def test_a_vlm_reading_scorer_trains_on_the_vlm_states(stage):
    # With serial_vlm_context the scorer cross-attends the VLM states after the scene tokens;
    # both training objectives must hand it the batch's states (they once called it without,
    # which raised), so its VLM projection gets a gradient and the loss depends on the states.
    scorer = dataclasses.replace(small_config().scorer, serial_vlm_context=True, vlm_dim=VLM_DIM)
    config = small_config(use_flow=stage == 2, scorer=scorer)
    model = random_model(config, 11)
    graphdef, params = nnx.split(model)
    batch = fake_batch(2, config)
    objective = stage_one_loss if stage == 1 else stage_two_loss
    key = jax.random.key(0)

    def scorer_loss(params, vlm_hidden):
        terms = objective(nnx.merge(graphdef, params), {**batch, "vlm_hidden": vlm_hidden},
                          key, False)[1]  # fmt: skip
        return terms["scorer"]

    grad_fn = jax.jit(jax.value_and_grad(scorer_loss))
    loss, grads = grad_fn(params, batch["vlm_hidden"])
    projector = nnx.to_flat_state(grads["scorer"]["vlm_projector"])
    assert projector and all(float(jnp.abs(g.get_value()).sum()) > 0 for _, g in projector)
    other, _ = grad_fn(params, batch["vlm_hidden"] + 1.0)
    assert np.isfinite(float(loss)) and float(loss) != float(other)


def test_flow_context_chooses_what_the_flow_reads():
    """ "bev+vlm" sets the Flow's scene_tokens; its plan depends on both the scene tokens and
    the VLM states, where "bev" ignores the VLM states; bad values are named."""
    both = small_config(flow_context="bev+vlm")
    assert both.flow.scene_tokens and not small_config().flow.scene_tokens
    assert not dataclasses.replace(both, flow_context="vlm").flow.scene_tokens
    with pytest.raises(ValueError, match=r"flow_context: got 'vlm\+bev'"):
        small_config(flow_context="vlm+bev")
    model = random_model(both, 5)
    graphdef, state = nnx.split(model)
    batch = fake_batch(2, both, seed=2)
    d, n = both.encoder.d_model, both.encoder.num_output_tokens
    scene = jnp.asarray(np.random.default_rng(0).standard_normal((2, n, d)), jnp.float32)
    noise = cf.eval_noise(batch["scene_id"], both.num_modes, 8)

    @jax.jit
    def candidates(s, scene, vlm):
        out = nnx.merge(graphdef, s).plan_from_tokens(
            scene, batch["ego_status"], noise, 2, vlm, batch["vlm_mask"]
        )
        return out.candidates - out.proposals  # the Flow's part

    base = candidates(state, scene, batch["vlm_hidden"])
    assert not np.allclose(candidates(state, scene, batch["vlm_hidden"] + 1.0), base, atol=1e-4)
    other_scene = candidates(state, scene + 1.0, batch["vlm_hidden"])
    assert not np.allclose(other_scene, base, atol=1e-4)
    # a plan without the VLM states is refused, naming them
    no_vlm = {k: v for k, v in batch.items() if k not in ("vlm_hidden", "vlm_mask")}
    with pytest.raises(ValueError, match="vlm_hidden"):
        cf.check_plan_batch(both, no_vlm)
    bev = cf.ChainFlowConfig.small(BEV_CHANNELS, BEV_SIZE, VLM_DIM, flow_context="bev")
    cf.check_plan_batch(bev, no_vlm)
