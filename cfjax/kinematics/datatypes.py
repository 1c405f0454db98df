"""Pytree dataclasses for trajectories and ego status (NAVSIM v1 conventions).

`validate()` runs outside jit, at the API boundary; it raises a ValueError naming the field,
the shape it got and the shape it wanted, and flags non-finite values.
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct
from jaxtyping import Array, Float

from cfjax.validation import check_dataclass

NUM_POSES = 8  # 4 s at 0.5 s
EGO_STATUS_DIM = 11
COMMANDS = ("left", "straight", "right", "unknown")


@struct.dataclass
class Trajectory:
    """Poses in the rear-axle frame at t = 0.

    poses: (..., T, 3) (x [m], y [m], heading [rad] in (-pi, pi]); T = 8 at 0.5 s in NAVSIM.
    """

    poses: Float[Array, "... T 3"]

    @property
    def xy(self) -> Float[Array, "... T 2"]:
        return self.poses[..., :2]

    @property
    def heading(self) -> Float[Array, "... T"]:
        return self.poses[..., 2]

    def validate(self, num_poses: int | None = NUM_POSES) -> Trajectory:
        """Float dtype, shape (..., T, 3) with T = num_poses, finite (when concrete)."""
        check_dataclass(self)
        if num_poses is not None and self.poses.shape[-2] != num_poses:
            raise ValueError(
                f"Trajectory.poses: got shape {tuple(self.poses.shape)}, wanted "
                f"(..., {num_poses}, 3): {num_poses} poses at 0.5 s"
            )
        return self


@struct.dataclass
class EgoStatus:
    """The 11-d ego status the official model reads, current frame only.

    pose: (..., 3) rear-axle pose (x, y, heading), (0, 0, 0) in the ego frame;
    velocity: (..., 2) (vx, vy) [m/s], body frame; acceleration: (..., 2) [m/s^2];
    command: (..., 4) NAVSIM driving command one-hot (left, straight, right, unknown).
    """

    pose: Float[Array, "... 3"]
    velocity: Float[Array, "... 2"]
    acceleration: Float[Array, "... 2"]
    command: Float[Array, "... 4"]

    @property
    def speed(self) -> Float[Array, "..."]:
        """|(vx, vy)|, the Chain's initial speed before its 1e-4 floor."""
        return jnp.linalg.norm(self.velocity, axis=-1)

    def to_vector(self) -> Float[Array, "... 11"]:
        return jnp.concatenate([self.pose, self.velocity, self.acceleration, self.command], -1)

    @classmethod
    def from_vector(cls, vec: Float[Array, "... 11"]) -> EgoStatus:
        if vec.shape[-1] != EGO_STATUS_DIM:
            raise ValueError(
                f"EgoStatus.from_vector: got shape {tuple(vec.shape)}, wanted (..., 11)"
            )
        return cls(vec[..., 0:3], vec[..., 3:5], vec[..., 5:7], vec[..., 7:11])

    def validate(self) -> EgoStatus:
        """Float dtypes, shapes with one batch (up to broadcasting), finite (when concrete)."""
        check_dataclass(self)
        return self
