"""Kinematic models shared by the Chain, the synthetic world and the PDM score.

- `rollout_unicycle` / `inverse_unicycle`: the Chain's integrator (official release) and its
  inverse; `rollout_bicycle_chain` is the wheelbase / steering variant.
- `bicycle_step` / `rollout_bicycle`: NAVSIM's tracker plant (lagged kinematic bicycle).
- geometry: angle wrapping, SE(2) frames, boxes, NAVSIM's 0.5 s -> 0.1 s resampling.
- datatypes: `Trajectory`, `EgoStatus` pytree dataclasses with `validate()`.
"""

from cfjax.kinematics.bicycle import (
    STATE_DIM,
    BicycleParams,
    StateIndex,
    bicycle_step,
    rollout_bicycle,
)
from cfjax.kinematics.datatypes import EgoStatus, Trajectory
from cfjax.kinematics.geometry import (
    EGO_LENGTH,
    EGO_REAR_AXLE_TO_CENTER,
    EGO_WHEELBASE,
    EGO_WIDTH,
    box_corners,
    ego_box_corners,
    global_to_local,
    local_to_global,
    polyline_arclength,
    principal_value,
    resample_trajectory,
    rotation,
    wrap_angle,
)
from cfjax.kinematics.unicycle import (
    MIN_SPEED0,
    inverse_unicycle,
    rollout_bicycle_chain,
    rollout_unicycle,
    unicycle_residual,
    unicycle_step,
)

__all__ = [
    "STATE_DIM",
    "BicycleParams",
    "StateIndex",
    "bicycle_step",
    "rollout_bicycle",
    "EgoStatus",
    "Trajectory",
    "EGO_LENGTH",
    "EGO_REAR_AXLE_TO_CENTER",
    "EGO_WHEELBASE",
    "EGO_WIDTH",
    "box_corners",
    "ego_box_corners",
    "global_to_local",
    "local_to_global",
    "polyline_arclength",
    "principal_value",
    "resample_trajectory",
    "rotation",
    "wrap_angle",
    "MIN_SPEED0",
    "inverse_unicycle",
    "rollout_bicycle_chain",
    "rollout_unicycle",
    "unicycle_residual",
    "unicycle_step",
]
