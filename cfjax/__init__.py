"""cfjax: ChainFlow-VLA in JAX / Flax NNX.

Subpackages: `kinematics` (the Chain's integrator, NAVSIM's bicycle, geometry), `metrics`
(the NAVSIM v1 PDM score), `world` and `data` (the synthetic driving world, its schema and
loading), `models` (encoder, Chain, Flow, scorer, losses, the whole planner), `diffusion`
(schedule and DDIM), `training` (sharding, train state, loop, checkpoints, evaluation),
`viz` (pictures).
"""

__version__ = "0.1.0"
