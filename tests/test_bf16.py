"""bfloat16 compute with float32 parameters (`ChainFlowConfig.dtype`, `--model.compute-dtype`).

A tiny model, every parameter random (zero-initialised ones too, so the Flow's adaLN-Zero
and output layers contribute), compared with itself in float32: same parameters, same batch.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx
from procs import O0_COMPILER_OPTIONS

from cfjax.models import chainflow as cf
from cfjax.models import layers
from cfjax.models.chain import ChainConfig
from cfjax.models.encoder import EncoderConfig
from cfjax.models.flow import FlowConfig
from cfjax.models.scorer import ScorerConfig
from cfjax.training import config as tcfg
from cfjax.training import objectives as obj
from cfjax.training import sharding as shd
from cfjax.training import state as st

BATCH, VLM_LEN, VLM_DIM, BEV_CHANNELS, BEV_SIZE = 2, 5, 16, 3, 16
# The train steps compile with LLVM at -O0 (a third of their compile time): bfloat16 and
# float32 are compared under the same options, at tolerances far above the last-bit changes
# -O0 makes (see conftest.FAST_COMPILE_FLAGS).
CHEAP_COMPILE = O0_COMPILER_OPTIONS


def tiny_config(dtype: str = "float32", use_flow: bool = True) -> cf.ChainFlowConfig:
    d = 32
    return cf.ChainFlowConfig(
        encoder=EncoderConfig(
            image_size=(BEV_SIZE, BEV_SIZE), patch_size=8, in_channels=BEV_CHANNELS, width=32,
            depth=1, num_heads=2, num_registers=1, num_views=1, num_scene_tokens=4, d_model=d,
            lora_rank=2,
        ),
        chain=ChainConfig(
            d_model=d, d_ffn=64, num_heads=2, num_modes=4, num_refiner_layers=1, dropout_rate=0.0
        ),
        flow=FlowConfig(d_model=d, num_heads=2, d_ffn=64, num_blocks=2, vlm_dim=VLM_DIM),
        scorer=ScorerConfig(d_model=d, d_ffn=64, num_heads=1, num_layers=1),
        use_flow=use_flow,
        encoder_pretrained=False,
        dtype=dtype,
    )  # fmt: skip


def fake_batch(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    expert = np.cumsum(rng.uniform(0, 2, (BATCH, 8, 3)) * [1, 0.1, 0.01], 1)
    f32 = jnp.float32
    return {
        "bev": jnp.asarray(rng.standard_normal((BATCH, BEV_CHANNELS, BEV_SIZE, BEV_SIZE)), f32),
        "ego_status": jnp.asarray(rng.standard_normal((BATCH, 11)), f32),
        "scene_id": jnp.arange(BATCH, dtype=jnp.int32),
        "vlm_hidden": jnp.asarray(rng.standard_normal((BATCH, VLM_LEN, VLM_DIM)), f32),
        "vlm_mask": jnp.asarray(np.arange(VLM_LEN)[None] < [[3], [5]]),
        "expert": jnp.asarray(expert, f32),
        "expert_long": jnp.asarray(expert * 1.2, f32),
    }


def randomize(params: nnx.State, seed: int) -> nnx.State:
    """Every parameter random, as after some training (host NumPy: no initialiser compiles):
    kernels N(0, 1 / fan_in), vectors (biases, embeddings, LoRA B, the zero-initialised
    adaLN-Zero and output layers) 0.1 N(0, 1), LayerNorm / RMSNorm scales 1 + 0.1 N(0, 1)."""
    rng = np.random.default_rng(seed)
    out = []
    for path, var in nnx.to_flat_state(params):
        std = 1.0 / np.sqrt(var.shape[0]) if len(var.shape) == 2 else 0.1
        value = std * rng.standard_normal(var.shape) + (path[-1] == "scale")
        out.append((path, var.replace(jnp.asarray(value, var.dtype))))
    return nnx.from_flat_state(out)


@pytest.fixture(scope="module")
def models():
    """(graphdef float32, graphdef bfloat16, shared float32 random state)."""
    g32, abstract = nnx.split(nnx.eval_shape(lambda: cf.ChainFlow(tiny_config(), rngs=nnx.Rngs(0))))
    state = randomize(abstract, 3)
    g16, _ = nnx.split(
        nnx.eval_shape(lambda: cf.ChainFlow(tiny_config("bfloat16"), rngs=nnx.Rngs(0)))
    )
    return g32, g16, state


def rel_l2(got, want) -> float:
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    return float(np.linalg.norm(got - want) / max(np.linalg.norm(want), 1e-12))


# ----------------------------------------------------------------------------- configs


def test_dtype_is_validated_and_propagated():
    with pytest.raises(ValueError, match="ChainFlowConfig.dtype.*'float16'"):
        tiny_config("float16")
    with pytest.raises(ValueError, match="FlowConfig.dtype"):
        FlowConfig(dtype="bf16")
    cfg = dataclasses.replace(tiny_config(), dtype="bfloat16")
    parts = (cfg.encoder, cfg.chain, cfg.flow, cfg.scorer)
    assert [p.dtype for p in parts] == ["bfloat16"] * 4
    back = dataclasses.replace(cfg, dtype="float32")
    assert [p.dtype for p in (back.encoder, back.chain, back.flow, back.scorer)] == ["float32"] * 4
    assert back == tiny_config()
    # The launcher's model dtype survives filling the model from a data set's manifest.
    manifest = {"world": {"bev": {"size": 64}, "vlm_dim": 64}, "bev_channels": ["c"] * 5}
    for name in layers.COMPUTE_DTYPES:
        model = dataclasses.replace(cf.ChainFlowConfig.small(bev_channels=8), dtype=name)
        m = tcfg.for_dataset(model, manifest)
        assert m.dtype == m.encoder.dtype == m.flow.dtype == name


def test_cli_flag():
    from cfjax.experiments import train as launcher

    config = launcher.parse(["quickstart", "--model.dtype", "bfloat16"])
    assert config.model.dtype == config.model.flow.dtype == "bfloat16"
    assert launcher.parse(["quickstart"]).model.dtype == "float32"
    with pytest.raises(SystemExit):
        launcher.parse(["quickstart", "--model.dtype", "float16"])


# ----------------------------------------------------------------------------- dtypes


def test_params_float32_activations_bfloat16(models):
    g32, g16, state = models
    model = nnx.merge(g16, state)
    assert {x.dtype for x in jax.tree.leaves(nnx.state(model, nnx.Param))} == {
        jnp.dtype(jnp.float32)
    }
    batch = fake_batch()

    def pieces(model, batch):
        scene, ego = model.encode(batch)
        ar = layers.layer_at(model.chain.ar_decoders, 0)(model.chain(ego, scene).mode_tokens, scene)
        context = model.context(batch, scene)
        noise = jnp.zeros(ar.poses.shape, jnp.float32)
        t = jnp.full((BATCH,), 500, jnp.int32)
        eps = model.flow.denoise(noise, t, batch["ego_status"], context, ar.poses)
        block = layers.layer_at(model.flow.blocks, 0)
        mod = block.modulation(jnp.zeros((32,), jnp.float32))
        keys, values = block.cross_attn.project_kv(jnp.zeros((VLM_LEN, 32), jnp.float32))
        x = block(jnp.zeros((8, 32), jnp.bfloat16), mod, keys, values, None, 8)
        plan = cf.plan_module(model, batch, 2)
        return scene, ego, ar, context.keys[0], eps, x, plan

    bf16, f32 = jnp.bfloat16, jnp.float32
    scene, ego, ar, ctx_keys, eps, x, plan = jax.eval_shape(pieces, model, batch)
    # Activations: encoder tokens, the Chain's latents, the Flow's context and a DiT block.
    activations = {"scene": scene, "ego": ego, "queries": ar.queries, "hiddens": ar.hiddens,
                   "flow keys": ctx_keys, "DiT block": x}  # fmt: skip
    for name, a in activations.items():
        assert a.dtype == bf16, name
    # What leaves the model for kinematics, diffusion, losses and the PDM score: float32.
    for name in ("poses", "controls", "controls_raw", "speed_before", "speed_after"):
        assert getattr(ar, name).dtype == f32, name
    assert eps.dtype == f32
    for name in ("trajectory", "candidates", "proposals", "score", "logits"):
        assert getattr(plan, name).dtype == f32, name
    # The float32 model has no bfloat16 anywhere.
    out32 = jax.eval_shape(pieces, nnx.merge(g32, state), batch)
    allowed = {jnp.dtype(f32), jnp.dtype(jnp.int32), jnp.dtype(bool)}  # bool: PlanOutput.valid
    assert {a.dtype for a in jax.tree.leaves(out32)} <= allowed


# ----------------------------------------------------------------------------- outputs


def test_bf16_plan_close_to_float32(models):
    g32, g16, state = models
    batch = fake_batch(1)
    out32, out16 = jax.jit(lambda s, b: (cf.plan(g32, s, b, 4), cf.plan(g16, s, b, 4)))(
        state, batch
    )
    # bfloat16 keeps 8 significant bits (unit roundoff 2^-9 = 2e-3); through the encoder, two
    # AR rollouts of 8 steps, 4 DDIM steps of 2 DiT blocks and the scorer the measured
    # relative L2 errors were 0.007 (trajectory, candidates) to 0.02 (proposals, score), with
    # the same selected modes. Bound: 0.08, four times the worst.
    np.testing.assert_array_equal(out16.selected, out32.selected)
    for name in ("trajectory", "candidates", "proposals", "score", "logits"):
        a16 = np.asarray(getattr(out16, name))
        assert np.all(np.isfinite(a16)), name
        err = rel_l2(a16, getattr(out32, name))
        assert err < 0.08, f"{name}: relative L2 {err:.3g} between bfloat16 and float32"
        assert err > 0, f"{name}: bfloat16 gave float32's exact result: no bfloat16 compute?"


# ----------------------------------------------------------------------------- training


def _graphdef(config: cf.ChainFlowConfig, trainable) -> nnx.GraphDef:
    return nnx.split(nnx.eval_shape(lambda: cf.ChainFlow(config, rngs=nnx.Rngs(0))), trainable, ...)


def _train_step(graphdef, params, frozen, stage: int, batch: dict):
    """One step of the real jitted `make_train_step` from the given float32 parameters.

    The optimiser is SGD with momentum: after one step its trace equals the gradient, so the
    gradient comes back exactly (and its dtype is the optimiser state's dtype). The state is
    built directly (no jitted initialiser to compile) and placed in the FSDP shardings; the
    step is compiled with `CHEAP_COMPILE`.
    """
    loss = obj.stage_one_loss if stage == 1 else obj.stage_two_loss
    tx = optax.sgd(1e-3, momentum=0.9)
    mesh = shd.make_mesh()
    # Fresh device buffers for every call: the step donates its input state.
    params, frozen = jax.tree.map(np.array, (params, frozen))
    state = st.TrainState(jnp.zeros((), jnp.int32), params, frozen, tx.init(params))
    shardings = shd.fsdp_shardings(state, mesh)
    state = jax.device_put(state, shardings)
    step = st.make_train_step(
        graphdef, tx, lambda m, b, k: loss(m, b, k, online_targets=False), mesh, shardings
    )
    args = (state, shd.shard_batch(batch, mesh), jax.random.key(5))
    return step.lower(*args).compile(compiler_options=CHEAP_COMPILE)(*args)


@pytest.mark.slow  # four train-step compilations of a tiny model (most of this file's time)
@pytest.mark.parametrize("stage", [1, 2])
def test_bf16_train_step(stage):
    batch = fake_batch(2)
    config = tiny_config(use_flow=stage == 2)
    trainable = cf.trainable_filter(config, stage)
    g32, params, frozen = _graphdef(config, trainable)
    params, frozen = randomize(params, 11), randomize(frozen, 12)
    g16 = _graphdef(dataclasses.replace(config, dtype="bfloat16"), trainable)[0]
    state32, m32 = _train_step(g32, params, frozen, stage, batch)
    state16, m16 = _train_step(g16, params, frozen, stage, batch)
    for name, value in m16.items():
        assert np.all(np.isfinite(np.asarray(value))), name
    for tree in (state16.params, state16.opt_state):
        assert {x.dtype for x in jax.tree.leaves(tree)} == {jnp.dtype(jnp.float32)}
    grad32 = np.concatenate([np.ravel(g) for g in jax.tree.leaves(state32.opt_state[0].trace)])
    grad16 = np.concatenate([np.ravel(g) for g in jax.tree.leaves(state16.opt_state[0].trace)])
    assert np.all(np.isfinite(grad16))
    cosine = grad32 @ grad16 / (np.linalg.norm(grad32) * np.linalg.norm(grad16))
    # Measured (this tiny model, these seeds): cosine 0.99961 (stage I) and 0.99969 (stage II),
    # relative L2 of the gradient 0.028 / 0.025, loss within 3e-4 / 5e-3 relative. Bounds:
    # 1 - cosine < 5e-3 (over ten times the measured 4e-4) and the loss within 3e-2.
    assert cosine > 0.995, f"stage {stage}: gradient cosine {cosine:.5f} bfloat16 vs float32"
    loss_err = abs(float(m16["loss"]) - float(m32["loss"])) / abs(float(m32["loss"]))
    assert loss_err < 3e-2, f"stage {stage}: loss {float(m16['loss'])} vs {float(m32['loss'])}"
