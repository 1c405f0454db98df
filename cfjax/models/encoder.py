"""Scene encoder (ViT with register tokens + LoRA) and ego-status encoder.

The release uses a DINOv2 ViT-S/14 with 4 registers, LoRA rank 32
on q and v, and 16 learnable scene tokens per camera that are prepended to the ViT input
and read back from its output, then projected 384 -> 256. Here the same structure is built
at any size, over camera images or BEV rasters (any channel count, patch size
configurable). No pretrained weights are available offline: the backbone starts from a
random init.

Per view v (B batch, V views, T = num_scene_tokens, n patches):

    x = [scene_tokens_v (T) ; cls (1) ; registers (R) ; Linear(patches) + pos (n)]
    x <- x + ls1 Attn(LN1(x));  x <- x + ls2 MLP(LN2(x))        (depth blocks, pre-norm)
    scene_v = Linear(width -> d_model)(LN(x)[:T])

with LoRA on the query and value projections: q = x W_q + b_q + x A_q B_q (B_q zero-init),
v likewise. The output is (B, V T, d_model). Learned position embeddings cover the cls
token and the patches (DINOv2); register and scene tokens carry none.

Training stages: the ViT weights (module attribute `backbone`) are the pretrained part;
`stage_one_trainable` selects the LoRA weights plus every parameter outside `backbone`
(scene tokens, projection, and the rest of the model's heads).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import nnx
from jaxtyping import Array, Float

from cfjax.kinematics.datatypes import EGO_STATUS_DIM
from cfjax.models.layers import (
    MLP,
    TORCH_KERNEL_INIT,
    attention,
    cast,
    check_compute_dtype,
    compute_dtype,
    layer_norm,
    linear,
    scan_layers,
    stack_layers,
)

# The ViT weights that a pretrained checkpoint provides, frozen in stage I except LoRA.
FROZEN_IN_STAGE_ONE = nnx.All(nnx.Param, nnx.Not(nnx.LoRAParam), nnx.PathContains("backbone"))
# Everything trained in stage I: LoRA weights and all parameters outside the backbone.
stage_one_trainable = nnx.All(nnx.Param, nnx.Not(FROZEN_IN_STAGE_ONE))


@dataclasses.dataclass(frozen=True)
class EncoderConfig:
    """ViT scene encoder sizes (defaults: DINOv2 ViT-S/14 with registers, 4 cameras).

    image_size: (H, W) in pixels, divisible by patch_size.
    in_channels: 3 for images; the raster's channel count for BEV input.
    lora_rank: rank of the q / v adapters; 0 builds no LoRA.
    layerscale_init: initial LayerScale value (DINOv2 checkpoints store learned values).
    dtype: compute dtype of activations and matmuls, "float32" or "bfloat16" (parameters
      stay float32; `layers.compute_dtype`).
    """

    image_size: tuple[int, int] = (224, 224)
    patch_size: int = 14
    in_channels: int = 3
    width: int = 384
    depth: int = 12
    num_heads: int = 6
    mlp_ratio: int = 4
    num_registers: int = 4
    num_views: int = 4
    num_scene_tokens: int = 16
    d_model: int = 256
    lora_rank: int = 32
    layerscale_init: float = 1.0
    ln_eps: float = 1e-6
    dtype: str = "float32"

    def __post_init__(self):
        check_compute_dtype(self.dtype, "EncoderConfig")

    @property
    def grid(self) -> tuple[int, int]:
        h, w = self.image_size
        if h % self.patch_size or w % self.patch_size:
            raise ValueError(
                f"EncoderConfig: image_size {self.image_size} not divisible by patch_size "
                f"{self.patch_size}"
            )
        return h // self.patch_size, w // self.patch_size

    @property
    def num_output_tokens(self) -> int:
        return self.num_views * self.num_scene_tokens


class ViTAttention(nnx.Module):
    """Self-attention with packed qkv (DINOv2 layout) and LoRA adapters on q and v."""

    def __init__(
        self,
        width: int,
        num_heads: int,
        lora_rank: int,
        *,
        dtype: jnp.dtype | None = None,
        rngs: nnx.Rngs,
    ):
        if width % num_heads:
            raise ValueError(f"ViTAttention: width {width} not divisible by {num_heads} heads")
        self.width, self.num_heads = width, num_heads
        self.qkv = linear(width, 3 * width, dtype=dtype, rngs=rngs)
        self.proj = linear(width, width, dtype=dtype, rngs=rngs)
        if lora_rank > 0:
            # A ~ torch-style uniform, B = 0: the adapted model starts as the base model.
            kw = dict(a_initializer=TORCH_KERNEL_INIT, dtype=dtype, rngs=rngs)
            self.lora_q = nnx.LoRA(width, lora_rank, width, **kw)
            self.lora_v = nnx.LoRA(width, lora_rank, width, **kw)
        else:
            self.lora_q = self.lora_v = None

    def __call__(self, x: Float[Array, "N L W"]) -> Float[Array, "N L W"]:
        q, k, v = jnp.split(self.qkv(x), 3, axis=-1)
        if self.lora_q is not None:
            q = q + self.lora_q(x)
            v = v + self.lora_v(x)
        head = self.width // self.num_heads
        q, k, v = (t.reshape(t.shape[:-1] + (self.num_heads, head)) for t in (q, k, v))
        return self.proj(attention(q, k, v).reshape(x.shape))


class ViTBlock(nnx.Module):
    """Pre-norm ViT block with LayerScale: x + ls1 Attn(LN1 x), then x + ls2 MLP(LN2 x)."""

    def __init__(self, config: EncoderConfig, *, rngs: nnx.Rngs):
        w = config.width
        dtype = self.dtype = compute_dtype(config.dtype)
        self.norm1 = layer_norm(w, eps=config.ln_eps, dtype=dtype, rngs=rngs)
        self.attn = ViTAttention(w, config.num_heads, config.lora_rank, dtype=dtype, rngs=rngs)
        self.ls1 = nnx.Param(jnp.full((w,), config.layerscale_init))
        self.norm2 = layer_norm(w, eps=config.ln_eps, dtype=dtype, rngs=rngs)
        self.mlp = MLP(w, config.mlp_ratio * w, w, dtype=dtype, rngs=rngs)
        self.ls2 = nnx.Param(jnp.full((w,), config.layerscale_init))

    def __call__(self, x: Float[Array, "N L W"]) -> Float[Array, "N L W"]:
        # LayerScale (W,) as (1, 1, W): no implicit rank promotion
        ls1, ls2 = (cast(ls[...], self.dtype)[None, None] for ls in (self.ls1, self.ls2))
        x = x + ls1 * self.attn(self.norm1(x))
        return x + ls2 * self.mlp(self.norm2(x))


class ViTBackbone(nnx.Module):
    """DINOv2-with-registers ViT trunk; `__call__` takes extra tokens to prepend."""

    def __init__(self, config: EncoderConfig, *, rngs: nnx.Rngs):
        gh, gw = config.grid
        p, w = config.patch_size, config.width
        self.config = config
        dtype = self.dtype = compute_dtype(config.dtype)
        self.patch_embed = linear(p * p * config.in_channels, w, dtype=dtype, rngs=rngs)
        init = jax.nn.initializers.normal(0.02)
        self.cls_token = nnx.Param(init(rngs.params(), (1, 1, w)))
        self.register_tokens = nnx.Param(init(rngs.params(), (1, config.num_registers, w)))
        self.pos_embed = nnx.Param(init(rngs.params(), (1, 1 + gh * gw, w)))
        # stacked (depth, ...) parameters: one block is traced, scanned `depth` times
        self.blocks = stack_layers(lambda r: ViTBlock(config, rngs=r), config.depth, rngs)
        self.norm = layer_norm(w, eps=config.ln_eps, dtype=dtype, rngs=rngs)

    def patchify(self, images: Float[Array, "N H W C"]) -> Float[Array, "N n PPC"]:
        """Non-overlapping p x p patches, flattened in (row, column, channel) order."""
        n, h, w, c = images.shape
        p = self.config.patch_size
        x = images.reshape(n, h // p, p, w // p, p, c).transpose(0, 1, 3, 2, 4, 5)
        return x.reshape(n, (h // p) * (w // p), p * p * c)

    def __call__(
        self, images: Float[Array, "N H W C"], prefix: Float[Array, "N T W"]
    ) -> Float[Array, "N L W"]:
        """Normalised output tokens [prefix (T) ; cls ; registers (R) ; patches (n)]."""
        n = images.shape[0]
        w = self.config.width
        dtype = self.dtype
        patches = self.patch_embed(self.patchify(images))
        cls = jnp.broadcast_to(cast(self.cls_token[...], dtype), (n, 1, w))
        pos = cast(self.pos_embed[...], dtype)
        cls, patches = cls + pos[:, :1], patches + pos[:, 1:]
        registers = cast(self.register_tokens[...], dtype)
        registers = jnp.broadcast_to(registers, (n, self.config.num_registers, w))
        x = jnp.concatenate([cast(prefix, dtype), cls, registers, patches], axis=1)
        x, _ = scan_layers(self.blocks, lambda block, x, _: (block(x), None), x)
        return self.norm(x)


class SceneEncoder(nnx.Module):
    """Images or BEV rasters (B, V, H, W, C) -> scene tokens (B, V * T, d_model)."""

    def __init__(self, config: EncoderConfig, *, rngs: nnx.Rngs):
        self.config = config
        self.backbone = ViTBackbone(config, rngs=rngs)
        init = jax.nn.initializers.normal(0.02)
        self.scene_tokens = nnx.Param(
            init(rngs.params(), (config.num_views, config.num_scene_tokens, config.width))
        )
        dtype = compute_dtype(config.dtype)
        self.scene_proj = linear(config.width, config.d_model, dtype=dtype, rngs=rngs)

    def __call__(self, images: Float[Array, "B V H W C"]) -> Float[Array, "B VT D"]:
        """Scene tokens in the compute dtype (`EncoderConfig.dtype`)."""
        cfg = self.config
        want = (cfg.num_views, *cfg.image_size, cfg.in_channels)
        if images.ndim != 5 or tuple(images.shape[1:]) != want:
            raise ValueError(
                f"SceneEncoder: images have shape {images.shape}, wanted "
                f"(B, {', '.join(map(str, want))}) = (batch, views, height, width, channels)"
            )
        b, v = images.shape[:2]
        t = cfg.num_scene_tokens
        prefix = jnp.broadcast_to(self.scene_tokens[...][None], (b, v, t, cfg.width))
        out = self.backbone(
            images.reshape((b * v,) + images.shape[2:]), prefix.reshape(b * v, t, cfg.width)
        )
        return self.scene_proj(out[:, :t]).reshape(b, v * t, cfg.d_model)


class EgoEncoder(nnx.Module):
    """Ego token = Linear(11 -> D)(ego status) (release `hist_encoding`), shape (B, 1, D),
    in the compute dtype `dtype` (None: the parameters')."""

    def __init__(self, d_model: int, *, dtype: jnp.dtype | None = None, rngs: nnx.Rngs):
        self.proj = linear(EGO_STATUS_DIM, d_model, dtype=dtype, rngs=rngs)

    def __call__(self, ego_status: Float[Array, "B 11"]) -> Float[Array, "B 1 D"]:
        if ego_status.shape[-1] != EGO_STATUS_DIM:
            raise ValueError(
                f"EgoEncoder: ego_status has shape {ego_status.shape}, wanted (B, 11) = "
                "[x, y, heading, vx, vy, ax, ay, command one-hot (4)]"
            )
        return self.proj(ego_status)[:, None]
