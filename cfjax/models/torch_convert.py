"""Load PyTorch `state_dict`s of the official modules into cfjax NNX modules.

A state_dict is any mapping name -> array (numpy, or torch tensors converted with
`.numpy()`), with the names PyTorch gives (`blocks.3.attn.qkv.weight`; Linear weights
(out, in)). Each loader builds a `ParamMap` (torch name -> nnx path and whether to transpose)
and `load` assigns it strictly: every mapped torch entry must exist with the right shape, and
every `nnx.Param` of the module must be covered, so a silent partial load cannot happen.

Identical layers are stacked in cfjax (`layers.stack_layers`: one variable per parameter
with a leading layer axis). A path names layer i of such a stack with the integer i where
torch has it (`("blocks", 3, "attn", "qkv", "kernel")`): the torch entry becomes row i of the
stacked variable `blocks.attn.qkv.kernel`, and every row must be given.

Generic helpers (`linear`, `norm`, `mha`, `gru`, `mlp`, `load`, `model_state_dict`) are
meant to be reused by other modules' loaders.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax.numpy as jnp
import numpy as np
from flax import nnx

Path = tuple[str | int, ...]
# torch name -> (nnx path, transpose?)
ParamMap = dict[str, tuple[Path, bool]]

# Prefixes of a full checkpoint (Lightning module, then agent) in front of the model names.
CHECKPOINT_PREFIXES = ("agent._chainflow_vla_model.", "_chainflow_vla_model.")


def linear(torch_name: str, path: Path, bias: bool = True) -> ParamMap:
    """`nn.Linear`: weight (out, in) -> kernel (in, out); bias -> bias (if it has one)."""
    out = {f"{torch_name}.weight": (path + ("kernel",), True)}
    if bias:
        out[f"{torch_name}.bias"] = (path + ("bias",), False)
    return out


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


def _split_path(path: Path) -> tuple[tuple[str, ...], int | None]:
    """(attribute path of the variable, row of a stacked variable or None)."""
    rows = [p for p in path if isinstance(p, int)]
    if len(rows) > 1:
        raise ValueError(f"{path}: at most one layer index per path, got {rows}")
    return tuple(p for p in path if not isinstance(p, int)), (rows[0] if rows else None)


def _variable(module: nnx.Module, path: Path) -> nnx.Variable:
    obj = module
    for part in path:
        obj = getattr(obj, part)
    if not isinstance(obj, nnx.Variable):
        raise TypeError(f"{'.'.join(map(str, path))} is a {type(obj).__name__}, not a Variable")
    return obj


def _name(path: tuple[str, ...]) -> str:
    return ".".join(path)


def load(
    module: nnx.Module,
    state_dict: Mapping[str, object],
    param_map: ParamMap,
    prefix: str = "",
    what: str = "module",
    ignore: frozenset[tuple[str, ...]] | set[tuple[str, ...]] = frozenset(),
) -> nnx.Module:
    """Assign `state_dict[prefix + name]` to the mapped variables of `module`, in place.

    `module` may be abstract (`nnx.eval_shape(lambda: Module(...))`): every parameter is
    replaced. Raises KeyError for a missing torch entry or an unmapped module parameter (but
    those in `ignore`, paths the caller sets itself) and ValueError for a shape mismatch.
    Returns the module.
    """
    missing = [prefix + n for n in param_map if prefix + n not in state_dict]
    if missing:
        raise KeyError(f"{what}: state_dict lacks {len(missing)} entries, e.g. {missing[:4]}")
    params = {path for path, _ in nnx.to_flat_state(nnx.state(module, nnx.Param))}
    covered = {_split_path(path)[0] for path, _ in param_map.values()}
    unmapped = sorted(_name(p) for p in params - covered - set(ignore))
    if unmapped:
        raise KeyError(f"{what}: no torch entry maps to {unmapped[:6]}")
    # Convert and check every entry before assigning any, so a failed load changes nothing.
    staged: dict[tuple[str, ...], tuple[nnx.Variable, np.ndarray, set[int] | None]] = {}
    for name, (path, transpose) in param_map.items():
        value = np.asarray(state_dict[prefix + name], dtype=np.float32)
        if transpose:
            value = value.T
        var_path, row = _split_path(path)
        var = _variable(module, var_path)
        shape = tuple(var.shape) if row is None else tuple(var.shape[1:])
        if shape != value.shape or (row is not None and not 0 <= row < var.shape[0]):
            where = _name(var_path) + ("" if row is None else f"[{row}]")
            raise ValueError(
                f"{what}: {prefix + name} has shape {value.shape} after layout conversion, "
                f"but {where} is {shape}" + ("" if row is None else f" of {tuple(var.shape)}")
            )
        if row is None:
            staged[var_path] = (var, value, None)
            continue
        if var_path not in staged:
            staged[var_path] = (var, np.zeros(var.shape, np.float32), set())
        staged[var_path][1][row] = value
        staged[var_path][2].add(row)
    for var_path, (var, _, rows) in staged.items():
        if rows is not None and rows != set(range(var.shape[0])):
            lacking = sorted(set(range(var.shape[0])) - rows)
            raise KeyError(f"{what}: no torch entry maps to layers {lacking} of {_name(var_path)}")
    for var, value, _ in staged.values():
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
    """Load an official `AutoregressiveTrajectoryDecoder` state_dict (its own names, no
    prefix)."""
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
    own = {("patch_embed", "kernel"), ("patch_embed", "bias"), ("pos_embed",)}
    load(backbone, state_dict, pmap, prefix, "DINOv2", ignore=own | lora)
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


# --- the Flow (release `DiffusionTrajectoryDecoder`) -------------------------------------

# The DiT's RoPE frequencies, a torch buffer (not a parameter) that `load_flow` checks.
ROPE_BUFFER = "rotary_embedder.inv_freq"


def flow_map(config) -> ParamMap:
    """`DiffusionTrajectoryDecoder` -> `flow.Flow` for a `FlowConfig`."""
    out: ParamMap = {}
    for torch_name, path in (
        ("action_encoder.action_proj", "action_proj"),
        ("action_encoder.fc1", "action_fc1"),
        ("action_encoder.fc2", "action_fc2"),
        ("traj_output_proj", "output"),
        ("vlm_feature_encoder", "vlm_proj"),
        ("init_fusion_projector", "fusion"),
        ("time_embed.1", "time_fc1"),
        ("time_embed.3", "time_fc2"),
        ("ego_status_encoder.fc1", "ego_fc1"),
        ("ego_status_encoder.fc2", "ego_fc2"),
        ("final_adaLN.1", "final_adaln"),
    ):
        out |= linear(torch_name, (path,))
    out |= norm("ego_status_encoder.norm", ("ego_norm",))
    out["position_embedding.weight"] = (("position_embedding",), False)
    for i in range(config.num_blocks):
        t, p = f"blocks.{i}.", ("blocks", i)
        out |= linear(t + "adaLN_modulation.1", p + ("adaln",))
        for attn in ("self_attn", "cross_attn"):
            for proj in ("to_q", "to_k", "to_v"):
                out |= linear(f"{t}{attn}.{proj}", p + (attn, proj), bias=False)
            for qk in ("q_norm", "k_norm"):
                out[f"{t}{attn}.{qk}.weight"] = (p + (attn, qk, "scale"), False)
            out |= linear(f"{t}{attn}.to_out.0", p + (attn, "to_out"))
        out |= linear(t + "ffn.0", p + ("ffn_in",))
        out |= linear(t + "ffn.2", p + ("ffn_out",))
    if config.use_proposal_tokens:
        enc = ("proposal_encoder",)
        out["ar_proposal_token_type_embed"] = (("token_type_embed",), False)
        out["ar_proposal_encoder.waypoint_embed"] = (enc + ("waypoint_embed",), False)
        out |= linear("ar_proposal_encoder.proposal_proj", enc + ("proj",))
        out |= norm("ar_proposal_encoder.mlp.0", enc + ("mlp_norm",))
        out |= linear("ar_proposal_encoder.mlp.1", enc + ("mlp_in",))
        out |= linear("ar_proposal_encoder.mlp.3", enc + ("mlp_out",))
        out |= norm("ar_proposal_encoder.out_norm", enc + ("out_norm",))
    return out


def load_flow(
    state_dict: Mapping[str, Any],
    config,
    *,
    prefix: str = "",
    strict: bool = True,
):
    """A `flow.Flow` holding the official `DiffusionTrajectoryDecoder` weights.

    Args:
      state_dict: torch names -> arrays, e.g. a fixture's `param/` entries or a checkpoint's
        `trajectory_decoder.diffusion_decoder.` entries.
      config: the `FlowConfig` of the checkpoint (`FlowConfig.from_official` builds it from
        the release's config). Shapes are checked name by name.
      prefix: stripped from every name; names without it are ignored.
      strict: raise on names the Flow does not use (besides the RoPE buffer).

    Raises ValueError naming the entries that are missing, unexpected or of the wrong shape,
    and if the RoPE buffer differs from 10000^(-2i / head_dim).
    """
    from cfjax.models.flow import Flow, rope_inv_freq

    entries = {k[len(prefix) :]: v for k, v in state_dict.items() if k.startswith(prefix)}
    pmap = flow_map(config)
    missing = sorted(set(pmap) - set(entries))
    unexpected = sorted(set(entries) - set(pmap) - {ROPE_BUFFER})
    if missing or (strict and unexpected):
        raise ValueError(
            f"load_flow: missing {missing[:8]}{'...' if len(missing) > 8 else ''}, "
            f"unexpected {unexpected[:8]}{'...' if len(unexpected) > 8 else ''}"
        )
    if ROPE_BUFFER in entries:
        got = np.asarray(entries[ROPE_BUFFER], np.float32)
        want = np.asarray(rope_inv_freq(config.head_dim))
        if got.shape != want.shape or not np.allclose(got, want, rtol=1e-6):
            raise ValueError(
                f"load_flow: {prefix}{ROPE_BUFFER} differs from 10000^(-2i / head_dim) with "
                f"head_dim {config.head_dim}: the checkpoint's RoPE is not the Flow's"
            )
    name = "ar_proposal_encoder.waypoint_embed"
    if name in entries:  # stored (1, P, D), held (P, D)
        entries[name] = np.reshape(entries[name], np.shape(entries[name])[-2:])
    flow = nnx.eval_shape(lambda: Flow(config, rngs=nnx.Rngs(0)))  # every parameter replaced
    return load(flow, entries, pmap, "", "Flow")


def official_param_count(state_dict: Mapping[str, Any], prefix: str = "") -> int:
    """Parameter count of an official state_dict under `prefix` (the DiT's RoPE buffer is not
    a parameter)."""
    return sum(
        int(np.prod(np.shape(v)))
        for k, v in state_dict.items()
        if k.startswith(prefix) and k[len(prefix) :] != ROPE_BUFFER
    )
