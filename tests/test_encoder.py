"""Scene encoder (ViT + registers + LoRA) and ego encoder: shapes, LoRA, stage-I filter."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from test_chain import build, fast_jit, normal

from cfjax.models.encoder import (
    FROZEN_IN_STAGE_ONE,
    EgoEncoder,
    EncoderConfig,
    SceneEncoder,
    stage_one_trainable,
)
from cfjax.models.layers import count_params, jit_init

SMALL = EncoderConfig(
    image_size=(16, 24), patch_size=8, in_channels=3, width=16, depth=2, num_heads=2,
    num_registers=2, num_views=2, num_scene_tokens=3, d_model=8, lora_rank=2,
)  # fmt: skip


def _images(config, batch=2, seed=0):
    shape = (batch, config.num_views, *config.image_size, config.in_channels)
    return normal(seed, shape)


@pytest.fixture(scope="module")
def small_encoder():
    return build(lambda: SceneEncoder(SMALL, rngs=nnx.Rngs(0)))


def _run(module, *args):
    graphdef, state = nnx.split(module)
    return fast_jit(lambda s, *a: nnx.merge(graphdef, s)(*a))(state, *args)


def test_shapes_paper_preset_eval_shape():
    config = EncoderConfig()  # ViT-S/14, 4 registers, 4 cameras, 16 scene tokens each
    abstract = nnx.eval_shape(lambda: SceneEncoder(config, rngs=nnx.Rngs(0)))
    graphdef, state = nnx.split(abstract)
    images = jax.ShapeDtypeStruct((2, 4, 224, 224, 3), jnp.float32)
    out = jax.eval_shape(lambda s, x: nnx.merge(graphdef, s)(x), state, images)
    assert out.shape == (2, 64, 256)
    # BEV raster, one view, patch 4.
    bev = EncoderConfig(image_size=(64, 64), patch_size=4, in_channels=7, num_views=1)
    abstract = nnx.eval_shape(lambda: SceneEncoder(bev, rngs=nnx.Rngs(0)))
    graphdef, state = nnx.split(abstract)
    out = jax.eval_shape(
        lambda s, x: nnx.merge(graphdef, s)(x),
        state,
        jax.ShapeDtypeStruct((3, 1, 64, 64, 7), jnp.float32),
    )
    assert out.shape == (3, 16, 256)


def test_views_and_samples_are_encoded_independently(small_encoder):
    encoder = small_encoder
    images = _images(SMALL)
    out = _run(encoder, images)
    assert out.shape == (2, SMALL.num_views * SMALL.num_scene_tokens, SMALL.d_model)
    shifted = images.copy()
    shifted[:, 1] += 1.0
    changed = _run(encoder, shifted)
    t = SMALL.num_scene_tokens
    np.testing.assert_allclose(changed[:, :t], out[:, :t], atol=1e-6)
    assert not np.allclose(changed[:, t:], out[:, t:])
    # Batch rows are independent too (vmap over samples equals the batched call).
    graphdef, state = nnx.split(encoder)
    per_sample = fast_jit(jax.vmap(lambda x: nnx.merge(graphdef, state)(x[None])[0]))(images)
    np.testing.assert_allclose(per_sample, out, atol=1e-5)


def test_lora_starts_as_the_base_model_and_counts(small_encoder):
    encoder = nnx.clone(small_encoder)
    no_lora = EncoderConfig(**{**SMALL.__dict__, "lora_rank": 0})
    plain = build(lambda: SceneEncoder(no_lora, rngs=nnx.Rngs(1)))
    lora = nnx.state(encoder, nnx.LoRAParam)
    n_lora = sum(x.size for x in jax.tree.leaves(lora))
    assert n_lora == SMALL.depth * 2 * 2 * SMALL.width * SMALL.lora_rank
    assert count_params(encoder) == count_params(plain) + n_lora
    # Copy the base weights into the LoRA model: B = 0 at init, so the outputs agree.
    nnx.update(encoder, nnx.state(plain, nnx.Param))
    images = _images(SMALL)
    np.testing.assert_allclose(_run(encoder, images), _run(plain, images), atol=1e-5)


def test_stage_one_trains_only_lora_and_new_parameters(small_encoder):
    encoder = nnx.clone(small_encoder)
    graphdef, trainable, frozen = nnx.split(encoder, stage_one_trainable, ...)
    train_paths = {p for p, _ in nnx.to_flat_state(trainable)}
    frozen_paths = {p for p, _ in nnx.to_flat_state(frozen)}
    assert all(p[0] != "backbone" or p[-1] in ("lora_a", "lora_b") for p in train_paths), (
        train_paths
    )
    assert all(p[0] == "backbone" and not str(p[-2]).startswith("lora") for p in frozen_paths)
    assert ("scene_tokens",) in train_paths and ("scene_proj", "kernel") in train_paths
    _, frozen_again, _ = nnx.split(encoder, FROZEN_IN_STAGE_ONE, ...)
    assert {p for p, _ in nnx.to_flat_state(frozen_again)} == frozen_paths
    # Make B non-zero so that gradients reach A as well, then differentiate the trainable set.
    for path, var in nnx.to_flat_state(nnx.state(encoder, nnx.LoRAParam)):
        if path[-1] == "lora_b":
            var[...] = 0.1 * jnp.ones_like(var[...])
    graphdef, trainable, frozen = nnx.split(encoder, stage_one_trainable, ...)
    images = _images(SMALL)

    @fast_jit
    def grads(trainable):
        return jax.grad(lambda t: nnx.merge(graphdef, t, frozen)(images).sum() ** 2)(trainable)

    zero = [p for p, g in nnx.to_flat_state(grads(trainable)) if float(jnp.abs(g[...]).sum()) == 0]
    assert zero == []


def test_bad_inputs_are_reported(small_encoder):
    encoder = small_encoder
    with pytest.raises(ValueError, match="views, height, width, channels"):
        encoder(jnp.zeros((2, 3, 16, 24, 3)))
    with pytest.raises(ValueError, match="divisible"):
        SceneEncoder(EncoderConfig(**{**SMALL.__dict__, "image_size": (15, 24)}), rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match="ego_status"):
        EgoEncoder(8, rngs=nnx.Rngs(0))(jnp.zeros((2, 10)))


def test_ego_encoder_is_a_linear_map():
    ego = EgoEncoder(8, rngs=nnx.Rngs(0))
    # `jit_init` builds the same parameters as the eager constructor.
    compiled = jit_init(lambda: EgoEncoder(8, rngs=nnx.Rngs(0)))
    np.testing.assert_array_equal(compiled.proj.kernel[...], ego.proj.kernel[...])
    x = normal(1, (3, 11))
    out = ego(x)
    assert out.shape == (3, 1, 8)
    want = x @ ego.proj.kernel[...] + ego.proj.bias[...][None]
    np.testing.assert_allclose(out[:, 0], want, rtol=1e-5, atol=1e-6)


def _dinov2_state_dict(config, grid_side):
    """Random weights with the official DINOv2 names and torch layouts."""
    w, c, p, r = config.width, config.in_channels, config.patch_size, config.num_registers
    shapes = {
        "cls_token": (1, 1, w),
        "register_tokens": (1, r, w),
        "mask_token": (1, w),
        "pos_embed": (1, 1 + grid_side**2, w),
        "patch_embed.proj.weight": (w, c, p, p),
        "patch_embed.proj.bias": (w,),
        "norm.weight": (w,),
        "norm.bias": (w,),
    }
    hidden = config.mlp_ratio * w
    for i in range(config.depth):
        b = f"blocks.{i}."
        shapes |= {
            b + "norm1.weight": (w,), b + "norm1.bias": (w,),
            b + "attn.qkv.weight": (3 * w, w), b + "attn.qkv.bias": (3 * w,),
            b + "attn.proj.weight": (w, w), b + "attn.proj.bias": (w,),
            b + "ls1.gamma": (w,), b + "ls2.gamma": (w,),
            b + "norm2.weight": (w,), b + "norm2.bias": (w,),
            b + "mlp.fc1.weight": (hidden, w), b + "mlp.fc1.bias": (hidden,),
            b + "mlp.fc2.weight": (w, hidden), b + "mlp.fc2.bias": (w,),
        }  # fmt: skip
    return {k: normal(i, s) for i, (k, s) in enumerate(shapes.items())}


def test_dinov2_loader_layouts():
    from cfjax.models import torch_convert as tc

    config = EncoderConfig(**{**SMALL.__dict__, "image_size": (16, 16)})  # 2 x 2 patches
    backbone = nnx.eval_shape(lambda: SceneEncoder(config, rngs=nnx.Rngs(0))).backbone
    # LoRA weights are not in a DINOv2 checkpoint: give them values before loading.
    for _, var in nnx.to_flat_state(nnx.state(backbone, nnx.LoRAParam)):
        var.set_value(jnp.zeros(var.shape, var.dtype))
    sd = _dinov2_state_dict(config, grid_side=2)
    tc.load_dinov2(backbone, sd)
    # The patch embedding equals the strided convolution of the torch weights.
    images = normal(99, (1, 16, 16, 3))
    weight, bias = sd["patch_embed.proj.weight"], sd["patch_embed.proj.bias"]
    patches = images.reshape(1, 2, 8, 2, 8, 3)
    conv = np.einsum("nhuwvc,ocuv->nhwo", patches, weight).reshape(1, 4, -1) + bias
    got = backbone.patch_embed(backbone.patchify(images))
    np.testing.assert_allclose(got, conv, rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(backbone.pos_embed[...], sd["pos_embed"])
    # torch's blocks.i are row i of the stacked (depth, ...) block parameters
    np.testing.assert_array_equal(
        backbone.blocks.attn.qkv.kernel[...][1], sd["blocks.1.attn.qkv.weight"].T
    )
    np.testing.assert_array_equal(backbone.blocks.ls2[...][0], sd["blocks.0.ls2.gamma"])
    # A checkpoint trained on a larger grid is resized to this one.
    big = _dinov2_state_dict(config, grid_side=4)
    tc.load_dinov2(backbone, big)
    assert backbone.pos_embed.shape == (1, 5, config.width)
    np.testing.assert_array_equal(backbone.pos_embed[...][0, 0], big["pos_embed"][0, 0])
