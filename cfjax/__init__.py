"""cfjax: ChainFlow-VLA in JAX / Flax NNX.

Subpackages: `kinematics` (the Chain's integrator, NAVSIM's bicycle, geometry), `metrics`
(the NAVSIM v1 PDM score), `world` and `data` (the synthetic driving world, its schema and
loading), `models` (encoder, Chain, Flow, scorer, losses, the whole planner), `diffusion`
(schedule and DDIM), `training` (sharding, train state, loop, checkpoints, the training
pipeline, evaluation), `experiments` (the named configs and the `cfjax-train` launcher),
`viz` (pictures).

    graphdef, state, config = cfjax.load_planner("runs/quickstart")
    cfjax.enable_compilation_cache()   # compiled programs reused by later processes

Both are imported on first use, so `import cfjax` itself does not start JAX.
"""

__version__ = "0.1.0"
__all__ = ["enable_compilation_cache", "load_planner"]


def __getattr__(name: str):
    if name == "load_planner":
        from cfjax.training.pipeline import load_planner

        return load_planner
    if name == "enable_compilation_cache":
        from cfjax.experiments.launch import enable_compilation_cache

        return enable_compilation_cache
    raise AttributeError(f"module 'cfjax' has no attribute {name!r}")
