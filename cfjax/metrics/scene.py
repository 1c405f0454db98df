"""`PDMScene`: the geometry the NAVSIM v1 PDM score needs, as padded arrays with masks.

This is the contract between data (the synthetic world, a NAVSIM metric-cache converter) and
the PDM score. Shapes carry any number of leading batch dims (...); sizes P (polygons),
V (vertices per polygon), C (centerline points), A (agents) are padding sizes chosen by the
producer and static under jit. All coordinates share one frame: global for NAVSIM caches,
the ego's rear-axle frame at t = 0 for the synthetic world (which float32 needs).

Enum values are NAVSIM's (fixture README section 2):
    SemanticMapLayer: LANE 0, INTERSECTION 1, DRIVABLE_AREA 5, LANE_CONNECTOR 11,
        CARPARK_AREA 15, ROADBLOCK 17; -1 marks a padding polygon.
    TrackedObjectType: VEHICLE 0, PEDESTRIAN 1, BICYCLE 2, TRAFFIC_CONE 3, BARRIER 4,
        CZONE_SIGN 5, GENERIC_OBJECT 6; -1 marks a padding agent.
"""

from __future__ import annotations

import enum

import numpy as np
from flax import struct
from jaxtyping import Array, Bool, Float, Int

from cfjax.validation import check_dataclass, is_concrete

NUM_OBSERVATION_STEPS = 51  # 0 .. 5 s at 0.1 s: TTC looks ahead up to index 49


class MapLayer(enum.IntEnum):
    LANE = 0
    INTERSECTION = 1
    DRIVABLE_AREA = 5
    LANE_CONNECTOR = 11
    CARPARK_AREA = 15
    ROADBLOCK = 17


DRIVABLE_LAYERS = (
    MapLayer.ROADBLOCK,
    MapLayer.INTERSECTION,
    MapLayer.DRIVABLE_AREA,
    MapLayer.CARPARK_AREA,
)
LANE_LAYERS = (MapLayer.LANE, MapLayer.LANE_CONNECTOR)


class ObjectType(enum.IntEnum):
    VEHICLE = 0
    PEDESTRIAN = 1
    BICYCLE = 2
    TRAFFIC_CONE = 3
    BARRIER = 4
    CZONE_SIGN = 5
    GENERIC_OBJECT = 6


AGENT_TYPES = (ObjectType.VEHICLE, ObjectType.PEDESTRIAN, ObjectType.BICYCLE)
STATIC_TYPES = (
    ObjectType.TRAFFIC_CONE,
    ObjectType.BARRIER,
    ObjectType.CZONE_SIGN,
    ObjectType.GENERIC_OBJECT,
)


@struct.dataclass
class PDMScene:
    """One scene (or a batch of scenes) for the PDM score.

    initial_state: (..., 11) current ego state, NAVSIM `StateIndex` columns.
    polygon_vertices: (..., P, V, 2) exterior ring of each map polygon, not closed [m].
    polygon_vertex_mask: (..., P, V) True for real vertices (a prefix of each row).
    polygon_layer: (..., P) `MapLayer` value, -1 for padding.
    polygon_on_route: (..., P) the polygon is a LANE / LANE_CONNECTOR of the route.
    centerline: (..., C, 3) route centerline (x, y, heading) for progress.
    centerline_mask: (..., C) True for real points (a prefix).
    agent_box: (..., A, 51, 5) (x, y, heading, length, width) of each box centre per
        observation step 0 .. 5 s at 0.1 s.
    agent_velocity: (..., A, 51, 2) global (vx, vy) [m/s].
    agent_present: (..., A, 51) the agent exists at that step.
    agent_type: (..., A) `ObjectType`, -1 for padding.
    agent_is_dynamic: (..., A) a moving-object class (nuPlan `Agent`) rather than static.
    reference_poses: (..., 8, 3) the PDM-Closed reference trajectory in the rear-axle frame
        at t = 0, scored beside each candidate for EP's normalisation.
    """

    initial_state: Float[Array, "... 11"]
    polygon_vertices: Float[Array, "... P V 2"]
    polygon_vertex_mask: Bool[Array, "... P V"]
    polygon_layer: Int[Array, "... P"]
    polygon_on_route: Bool[Array, "... P"]
    centerline: Float[Array, "... C 3"]
    centerline_mask: Bool[Array, "... C"]
    agent_box: Float[Array, "... A 51 5"]
    agent_velocity: Float[Array, "... A 51 2"]
    agent_present: Bool[Array, "... A 51"]
    agent_type: Int[Array, "... A"]
    agent_is_dynamic: Bool[Array, "... A"]
    reference_poses: Float[Array, "... 8 3"]

    @property
    def agent_valid(self) -> Bool[Array, "... A"]:
        return self.agent_type >= 0

    def validate(self) -> PDMScene:
        """Dtypes and shapes fit the annotations (shared sizes and batch dims), floats are
        finite, and masks are prefixes of their rows. Padding entries (mask False, layer or
        type -1) must hold finite values too (the producers write 0): the score computes on
        every entry and masks afterwards. Under jit only dtypes and shapes are checked."""
        check_dataclass(self)
        if not all(
            is_concrete(getattr(self, n)) for n in ("polygon_vertex_mask", "centerline_mask")
        ):
            return self
        for name in ("polygon_vertex_mask", "centerline_mask"):
            mask = np.asarray(getattr(self, name)).astype(np.int8)
            if np.any(np.diff(mask, axis=-1) > 0):
                raise ValueError(f"PDMScene.{name}: True entries must form a prefix of each row")
        n_vertices = np.asarray(self.polygon_vertex_mask).sum(-1)
        real = np.asarray(self.polygon_layer) >= 0
        if np.any(real & (n_vertices < 3)):
            raise ValueError("PDMScene.polygon_vertex_mask: a real polygon has < 3 vertices")
        if np.any(np.asarray(self.centerline_mask).sum(-1) < 2):
            raise ValueError("PDMScene.centerline_mask: the centerline needs >= 2 points")
        return self
