"""The synthetic driving world: procedural scenes in the on-disk schema of real data.

- `generate_scene` / `generate_scenes` (cfjax.world.generator): one scene record / many, with
  VLM stand-in hidden states; pure functions of (seed, split, index, WorldConfig).
- `python -m cfjax.world.generate`: write a data set of shards (cfjax.world.generate).
- scenes: road layouts, agents and semantic facts (`FACTS`); semantics: fact labels and the
  twin split's trajectory-defined decisions; planner: IDM expert and PDM-Closed-style
  reference; bev: the raster; text: captions and the frozen text encoder (a stand-in for a
  VLM, see its docstring).
"""

from cfjax.world.bev import CHANNELS, NUM_CHANNELS, BevConfig, render_bev
from cfjax.world.generator import (
    SPLITS,
    GenerationError,
    WorldConfig,
    generate_scene,
    generate_scenes,
    generate_twins,
)
from cfjax.world.scenes import FACTS, SCENE_TYPES
from cfjax.world.text import FrozenTextEncoder, caption

__all__ = [
    "CHANNELS",
    "NUM_CHANNELS",
    "BevConfig",
    "render_bev",
    "SPLITS",
    "GenerationError",
    "WorldConfig",
    "generate_scene",
    "generate_scenes",
    "generate_twins",
    "FACTS",
    "SCENE_TYPES",
    "FrozenTextEncoder",
    "caption",
]
