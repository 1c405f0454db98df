"""Sizes, seeds and settings of the official-code fixtures, read from each file's own
`meta/config_json`, so that a fixture built with another configuration (other sizes, modes,
heads, seeds) runs through the same parity tests unchanged."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
from conftest import FIXTURES

from cfjax.models import convert
from cfjax.models.chainflow import ChainFlowConfig
from cfjax.models.encoder import EncoderConfig


def meta_config(z: dict[str, np.ndarray]) -> dict[str, Any]:
    """The config namespace the fixture's module was built from."""
    return json.loads(str(z["meta/config_json"]))


def meta_config_at(relpath: str) -> dict[str, Any] | None:
    """`meta_config` of a fixture file read at collection time (for parametrize); None when
    the file is absent (the test itself then skips through `load_fixture`)."""
    path = FIXTURES / relpath
    if not path.exists():
        return None
    with np.load(path, allow_pickle=False) as z:
        return json.loads(str(z["meta/config_json"]))


def chainflow_config(z: dict[str, np.ndarray], encoder: EncoderConfig | None = None):
    """The cfjax `ChainFlowConfig` of a fixture (Chain, scorer and Flow sized from it)."""
    return convert.config_from_official(meta_config(z), encoder=encoder)


def tiny_encoder(z: dict[str, np.ndarray]) -> EncoderConfig:
    """A tiny image backbone whose output width is the fixture's model width: the release's
    config does not size the backbone, and the fixtures bypass it with given scene tokens."""
    return EncoderConfig(
        image_size=(28, 28), patch_size=14, width=32, depth=1, num_heads=2, num_registers=1,
        num_views=1, d_model=int(meta_config(z)["tf_d_model"]), lora_rank=2,
    )  # fmt: skip


__all__ = ["ChainFlowConfig", "chainflow_config", "meta_config", "meta_config_at", "tiny_encoder"]
