"""Training infrastructure: mesh and sharding, optimiser, train state, checkpoints, loop."""
