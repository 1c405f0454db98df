"""ChainFlow-VLA modules (Flax NNX): encoder, Chain, scorer, losses, torch converters.

The Flow (DiT) lives in `cfjax.models.flow` and the diffusion schedule / sampler in
`cfjax.diffusion`.
"""

from cfjax.models.chain import (
    ARDecoder,
    ARDecoderOutput,
    Chain,
    ChainConfig,
    ChainOutput,
    StateEmbed,
    initial_speed,
)
from cfjax.models.encoder import (
    FROZEN_IN_STAGE_ONE,
    EgoEncoder,
    EncoderConfig,
    SceneEncoder,
    ViTBackbone,
    stage_one_trainable,
)
from cfjax.models.layers import (
    MLP,
    GRUCell,
    MultiheadAttention,
    TransformerBlock,
    attention,
    count_params,
    gelu,
    jit_init,
    layer_at,
    layer_norm,
    linear,
    scan_layers,
    sincos_embedding,
    stack_layers,
)
from cfjax.models.scorer import (
    HEAD_NAMES,
    Scorer,
    ScorerConfig,
    ScorerOutput,
    SelectionWeights,
    select,
    selection_score,
)

__all__ = [
    "ARDecoder",
    "ARDecoderOutput",
    "Chain",
    "ChainConfig",
    "ChainOutput",
    "StateEmbed",
    "initial_speed",
    "FROZEN_IN_STAGE_ONE",
    "EgoEncoder",
    "EncoderConfig",
    "SceneEncoder",
    "ViTBackbone",
    "stage_one_trainable",
    "MLP",
    "GRUCell",
    "MultiheadAttention",
    "TransformerBlock",
    "attention",
    "count_params",
    "gelu",
    "jit_init",
    "layer_at",
    "layer_norm",
    "linear",
    "scan_layers",
    "sincos_embedding",
    "stack_layers",
    "HEAD_NAMES",
    "Scorer",
    "ScorerConfig",
    "ScorerOutput",
    "SelectionWeights",
    "select",
    "selection_score",
]
