"""Load PyTorch `state_dict`s of the official modules into cfjax NNX modules.

A state_dict is any mapping name -> array (numpy, or torch tensors converted with
`.numpy()`), with the names PyTorch gives (fixture README, "Naming conventions"). Each
loader builds a `ParamMap` (torch name -> nnx path and whether to transpose) and `load`
assigns it strictly: every mapped torch entry must exist with the right shape, and every
`nnx.Param` of the module must be covered, so a silent partial load cannot happen.

Generic helpers (`linear`, `norm`, `mha`, `gru`, `mlp`, `load`, `model_state_dict`) are
meant to be reused by other modules' loaders.
"""

from __future__ import annotations

from collections.abc import Mapping

import jax.numpy as jnp
import numpy as np
from flax import nnx

Path = tuple[str | int, ...]
# torch name -> (nnx path, transpose?)
ParamMap = dict[str, tuple[Path, bool]]

# Prefixes of a full checkpoint (Lightning module, then agent) in front of the model names.
CHECKPOINT_PREFIXES = ("agent._chainflow_vla_model.", "_chainflow_vla_model.")


def linear(torch_name: str, path: Path) -> ParamMap:
    """`nn.Linear`: weight (out, in) -> kernel (in, out); bias -> bias."""
    return {
        f"{torch_name}.weight": (path + ("kernel",), True),
        f"{torch_name}.bias": (path + ("bias",), False),
    }


def norm(torch_name: str, path: Path) -> ParamMap:
    """Affine `nn.LayerNorm`: weight -> scale, bias -> bias."""
    return {
        f"{torch_name}.weight": (path + ("scale",), False),
        f"{torch_name}.bias": (path + ("bias",), False),
    }


def mha(torch_name: str, path: Path) -> ParamMap:
    """`nn.MultiheadAttention` -> `layers.MultiheadAttention` (packed [q; k; v] kept)."""
    return {
        f"{torch_name}.in_proj_weight": (path + ("in_proj", "kernel"), True),
        f"{torch_name}.in_proj_bias": (path + ("in_proj", "bias"), False),
        **linear(f"{torch_name}.out_proj", path + ("out_proj",)),
    }


def gru(torch_name: str, path: Path) -> ParamMap:
    """`nn.GRUCell` -> `layers.GRUCell` (gate order r, z, n kept)."""
    return {
        f"{torch_name}.weight_ih": (path + ("input_proj", "kernel"), True),
        f"{torch_name}.bias_ih": (path + ("input_proj", "bias"), False),
        f"{torch_name}.weight_hh": (path + ("hidden_proj", "kernel"), True),
        f"{torch_name}.bias_hh": (path + ("hidden_proj", "bias"), False),
    }


def mlp(fc1: str, fc2: str, path: Path) -> ParamMap:
    """Two torch Linears -> `layers.MLP` (fc1, fc2)."""
    return {**linear(fc1, path + ("fc1",)), **linear(fc2, path + ("fc2",))}


def _variable(module: nnx.Module, path: Path) -> nnx.Variable:
    obj = module
    for part in path:
        obj = obj[part] if isinstance(part, int) else getattr(obj, part)
    if not isinstance(obj, nnx.Variable):
        raise TypeError(f"{'.'.join(map(str, path))} is a {type(obj).__name__}, not a Variable")
    return obj


def load(
    module: nnx.Module,
    state_dict: Mapping[str, object],
    param_map: ParamMap,
    prefix: str = "",
    what: str = "module",
) -> nnx.Module:
    """Assign `state_dict[prefix + name]` to the mapped variables of `module`, in place.

    `module` may be abstract (`nnx.eval_shape(lambda: Module(...))`): every parameter is
    replaced. Raises KeyError for a missing torch entry or an unmapped module parameter and
    ValueError for a shape mismatch. Returns the module.
    """
    missing = [prefix + n for n in param_map if prefix + n not in state_dict]
    if missing:
        raise KeyError(f"{what}: state_dict lacks {len(missing)} entries, e.g. {missing[:4]}")
    params = {path for path, _ in nnx.to_flat_state(nnx.state(module, nnx.Param))}
    covered = {path for path, _ in param_map.values()}
    unmapped = sorted(".".join(map(str, p)) for p in params - covered)
    if unmapped:
        raise KeyError(f"{what}: no torch entry maps to {unmapped[:6]}")
    # Convert and check every entry before assigning any, so a failed load changes nothing.
    staged = []
    for name, (path, transpose) in param_map.items():
        value = np.asarray(state_dict[prefix + name], dtype=np.float32)
        if transpose:
            value = value.T
        var = _variable(module, path)
        if tuple(var.shape) != value.shape:
            raise ValueError(
                f"{what}: {prefix + name} has shape {value.shape} after layout conversion, "
                f"but {'.'.join(map(str, path))} is {tuple(var.shape)}"
            )
        staged.append((var, value))
    for var, value in staged:
        # Replace the value (not an in-place write), so that an abstract module from
        # `nnx.eval_shape` can be loaded without running its random init.
        var.set_value(jnp.asarray(value, var.dtype))
    return module


def unmatched_keys(
    state_dict: Mapping[str, object], param_map: ParamMap, prefix: str = ""
) -> list[str]:
    """Entries under `prefix` that `param_map` does not use (to check a loader is complete)."""
    used = {prefix + n for n in param_map}
    return sorted(k for k in state_dict if k.startswith(prefix) and k not in used)


def model_state_dict(state_dict: Mapping[str, object]) -> dict[str, object]:
    """Strip the Lightning / agent prefixes of a full checkpoint, leaving model-level names."""
    out = {}
    for key, value in state_dict.items():
        for p in CHECKPOINT_PREFIXES:
            if key.startswith(p):
                key = key[len(p) :]
                break
        out[key] = value
    return out


def fixture_state_dict(arrays: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The `param/` entries of an official-code fixture, with the prefix removed."""
    return {k[len("param/") :]: v for k, v in arrays.items() if k.startswith("param/")}


# --- maps of the cfjax modules --------------------------------------------------------


def ar_decoder_map(path: Path = ()) -> ParamMap:
    """`AutoregressiveTrajectoryDecoder` -> `chain.ARDecoder`."""
    return {
        **mlp("time_mlp.0", "time_mlp.2", path + ("time_mlp",)),
        **linear("state_embed.mlp.0", path + ("state_embed", "fc1")),
        **norm("state_embed.mlp.1", path + ("state_embed", "norm")),
        **linear("state_embed.mlp.3", path + ("state_embed", "fc2")),
        **mha("cross_attn", path + ("cross_attn",)),
        **norm("cross_norm", path + ("cross_norm",)),
        **mlp("ffn.0", "ffn.3", path + ("ffn",)),
        **norm("ffn_norm", path + ("ffn_norm",)),
        **gru("hidden_update", path + ("hidden_update",)),
        **norm("hidden_norm", path + ("hidden_norm",)),
        **mlp("delta_head.0", "delta_head.2", path + ("delta_head",)),
    }


def transformer_block_map(path: Path = ()) -> ParamMap:
    """`layers/transformer.py::TransformerBlock` -> `layers.TransformerBlock`."""
    return {
        **norm("self_attn_norm", path + ("self_attn_norm",)),
        **mha("self_attn.attn", path + ("self_attn",)),
        **norm("cross_attn_norm_q", path + ("cross_attn_norm_q",)),
        **norm("cross_attn_norm_kv", path + ("cross_attn_norm_kv",)),
        **mha("cross_attn.attn", path + ("cross_attn",)),
        **norm("mlp_norm", path + ("mlp_norm",)),
        **mlp("mlp.fc1", "mlp.fc2", path + ("mlp",)),
    }


def _prefixed(prefix: str, param_map: ParamMap) -> ParamMap:
    return {prefix + k: v for k, v in param_map.items()}


def chain_map(num_refiner_layers: int) -> ParamMap:
    """`TrajectoryDecoder` (without `diffusion_decoder`) -> `chain.Chain`."""
    out: ParamMap = {"init_feature.weight": (("init_feature",), False)}
    for i in range(num_refiner_layers):
        path = ("trajectory_transformer", i)
        out |= _prefixed(f"trajectory_transformer.layers.{i}.", transformer_block_map(path))
    for i in range(num_refiner_layers + 1):
        out |= _prefixed(f"ar_decoders.{i}.", ar_decoder_map(("ar_decoders", i)))
    return out


def scorer_map(
    num_layers: int, mode_attention: bool = False, serial_vlm_context: bool = False
) -> ParamMap:
    """`decoder_score/score.py::ScoreDecoder` -> `scorer.Scorer`."""
    from cfjax.models.scorer import HEAD_NAMES

    out: ParamMap = mlp("pos_embed.0", "pos_embed.2", ("pos_embed",))
    for i in range(num_layers):
        path = ("score_transformer", i)
        out |= _prefixed(f"score_transformer.layers.{i}.", transformer_block_map(path))
    for name in HEAD_NAMES:
        out |= mlp(f"pred_score.{name}.0", f"pred_score.{name}.2", ("heads", name))
    if mode_attention:
        path = ("mode_attention",)
        out |= norm("mode_cross_attn.norm1", path + ("norm1",))
        out |= mha("mode_cross_attn.attn", path + ("attn",))
        out |= norm("mode_cross_attn.norm2", path + ("norm2",))
        out |= mlp("mode_cross_attn.ffn.0", "mode_cross_attn.ffn.3", path + ("ffn",))
    if serial_vlm_context:
        out |= linear("scorer_vlm_projector", ("vlm_projector",))
    return out


def load_ar_decoder(module, state_dict: Mapping[str, object], prefix: str = ""):
    """Load an official AR decoder state_dict (names of fixture README section 1)."""
    return load(module, state_dict, ar_decoder_map(), prefix, "ARDecoder")


def load_chain(module, state_dict: Mapping[str, object], prefix: str = "trajectory_decoder."):
    """Load the Chain part of an official `TrajectoryDecoder` (model-level names)."""
    pmap = chain_map(module.config.num_refiner_layers)
    return load(module, state_dict, pmap, prefix, "Chain")


def load_scorer(module, state_dict: Mapping[str, object], prefix: str = "score_decoder."):
    """Load an official `ScoreDecoder` state_dict."""
    cfg = module.config
    pmap = scorer_map(cfg.num_layers, cfg.mode_attention, cfg.serial_vlm_context)
    return load(module, state_dict, pmap, prefix, "Scorer")


def load_ego_encoder(module, state_dict: Mapping[str, object], prefix: str = "hist_encoding"):
    """Load the model's `hist_encoding` Linear(11 -> D) into `encoder.EgoEncoder`."""
    return load(module, state_dict, linear(prefix, ("proj",)), "", "EgoEncoder")


def dinov2_map(depth: int) -> ParamMap:
    """facebookresearch/dinov2 (and timm) ViT names -> `encoder.ViTBackbone`, except the
    patch embedding and position embedding, which `load_dinov2` converts itself."""
    out: ParamMap = {
        "cls_token": (("cls_token",), False),
        "register_tokens": (("register_tokens",), False),
        **norm("norm", ("norm",)),
    }
    for i in range(depth):
        t, p = f"blocks.{i}.", ("blocks", i)
        out |= norm(t + "norm1", p + ("norm1",))
        out |= linear(t + "attn.qkv", p + ("attn", "qkv"))
        out |= linear(t + "attn.proj", p + ("attn", "proj"))
        out[t + "ls1.gamma"] = (p + ("ls1",), False)
        out |= norm(t + "norm2", p + ("norm2",))
        out |= mlp(t + "mlp.fc1", t + "mlp.fc2", p + ("mlp",))
        out[t + "ls2.gamma"] = (p + ("ls2",), False)
    return out


def load_dinov2(backbone, state_dict: Mapping[str, object], prefix: str = ""):
    """Load a DINOv2-with-registers checkpoint (official / timm names) into a `ViTBackbone`.

    The conv patch embedding `patch_embed.proj.weight` (W, C, p, p) becomes the Linear
    kernel (p p C, W) in `ViTBackbone.patchify` order. The position embedding is resized
    from the checkpoint's patch grid to the backbone's with `jax.image.resize` (bicubic,
    Keys a = -0.5; DINOv2 itself uses torch's bicubic, a = -0.75, so a resized table is
    close to, not equal to, what the release sees). LoRA weights are left untouched
    (`nnx.LoRAParam`); `mask_token` is not used.
    """
    import jax

    cfg = backbone.config
    pmap = dinov2_map(cfg.depth)
    lora = {p for p, _ in nnx.to_flat_state(nnx.state(backbone, nnx.LoRAParam))}
    skip = {("patch_embed", "kernel"), ("patch_embed", "bias"), ("pos_embed",)} | lora
    params = {p for p, _ in nnx.to_flat_state(nnx.state(backbone, nnx.Param))} - skip
    covered = {path for path, _ in pmap.values()}
    if params - covered:
        raise KeyError(f"DINOv2: no torch entry maps to {sorted(params - covered)[:6]}")
    for name, (path, transpose) in pmap.items():
        if prefix + name not in state_dict:
            raise KeyError(f"DINOv2: state_dict lacks {prefix + name}")
        value = np.asarray(state_dict[prefix + name], np.float32)
        value = value.T if transpose else value
        var = _variable(backbone, path)
        if tuple(var.shape) != value.shape:
            raise ValueError(f"DINOv2: {prefix + name} is {value.shape}, wanted {var.shape}")
        var.set_value(jnp.asarray(value, var.dtype))
    weight = np.asarray(state_dict[prefix + "patch_embed.proj.weight"], np.float32)
    width, channels, p, q = weight.shape
    if (p, q, channels, width) != (cfg.patch_size, cfg.patch_size, cfg.in_channels, cfg.width):
        raise ValueError(
            f"DINOv2: patch_embed.proj.weight is {weight.shape}, wanted "
            f"({cfg.width}, {cfg.in_channels}, {cfg.patch_size}, {cfg.patch_size})"
        )
    kernel = weight.transpose(2, 3, 1, 0).reshape(p * q * channels, width)
    backbone.patch_embed.kernel.set_value(jnp.asarray(kernel))
    bias = np.asarray(state_dict[prefix + "patch_embed.proj.bias"], np.float32)
    backbone.patch_embed.bias.set_value(jnp.asarray(bias))
    pos = np.asarray(state_dict[prefix + "pos_embed"], np.float32)[0]
    side = int(round(np.sqrt(pos.shape[0] - 1)))
    if side * side != pos.shape[0] - 1:
        raise ValueError(f"DINOv2: pos_embed has {pos.shape[0] - 1} patch rows, not a square")
    gh, gw = cfg.grid
    grid = pos[1:].reshape(side, side, width)
    if (gh, gw) != (side, side):
        grid = np.asarray(jax.image.resize(grid, (gh, gw, width), method="bicubic"))
    table = np.concatenate([pos[:1], grid.reshape(gh * gw, width)], 0)[None]
    backbone.pos_embed.set_value(jnp.asarray(table))
    return backbone
