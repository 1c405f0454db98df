"""`PDMScene`: the geometry the NAVSIM v1 PDM score needs, as padded arrays with masks.

This is the contract between data (the synthetic world, a NAVSIM metric-cache converter) and
the PDM score. Shapes carry any number of leading batch dims (...); sizes P (polygons),
V (vertices per polygon), C (centerline points), A (agents) are padding sizes chosen by the
producer and static under jit. All coordinates share one frame: global for NAVSIM caches,
the ego's rear-axle frame at t = 0 for the synthetic world (which float32 needs).

Enum values are NAVSIM's:
    SemanticMapLayer: LANE 0, INTERSECTION 1, DRIVABLE_AREA 5, LANE_CONNECTOR 11,
        CARPARK_AREA 15, ROADBLOCK 17; -1 marks a padding polygon.
    TrackedObjectType: VEHICLE 0, PEDESTRIAN 1, BICYCLE 2, TRAFFIC_CONE 3, BARRIER 4,
        CZONE_SIGN 5, GENERIC_OBJECT 6; -1 marks a padding agent.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from cfjax.validation import check_arrays, check_dataclass, is_concrete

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


class AgentSpec(NamedTuple):
    """One agent for `PDMScene.with_agents`: an `ObjectType`, the box centre (x, y) [m] at
    t = 0, heading [rad], length, width [m], a constant velocity (vx, vy) [m/s], and whether
    it is a moving-object class (default: vehicles, pedestrians and bicycles are)."""

    type: int
    x: float
    y: float
    heading: float = 0.0
    length: float = 4.6
    width: float = 1.9
    vx: float = 0.0
    vy: float = 0.0
    dynamic: bool | None = None


def stack_scenes(scenes: Sequence[PDMScene]) -> PDMScene:
    """Scenes of equal padding sizes (e.g. from `PDMScene.from_polygons` with the same
    num_*) stacked along a new leading batch axis."""
    return jax.tree.map(lambda *x: jnp.stack(x), *scenes)


@struct.dataclass
class PDMScene:
    """One scene (or a batch of scenes) for the PDM score.

    initial_state: (..., 11) current ego state, NAVSIM `StateIndex` columns.
    polygon_vertices: (..., P, V, 2) one ring per row, not closed [m]. Without
        `polygon_object` each row is the exterior of one map polygon.
    polygon_vertex_mask: (..., P, V) True for real vertices (a prefix of each row).
    polygon_layer: (..., P) `MapLayer` value, -1 for padding.
    polygon_on_route: (..., P) the polygon is a LANE / LANE_CONNECTOR of the route.
    polygon_object: optional (..., P) int, the map object each ring belongs to (any ids;
        rings of one object share its layer and on-route flag, which every ring repeats).
        A point is inside an object iff its ray crosses the object's rings an odd number of
        times in all and it lies on none of them: exteriors, holes and MultiPolygon parts
        alike (shapely `contains`). None: every row is its own object.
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
    polygon_object: Int[Array, "... P"] | None = None

    @property
    def agent_valid(self) -> Bool[Array, "... A"]:
        return self.agent_type >= 0

    @classmethod
    def from_polygons(
        cls,
        rings: Sequence[ArrayLike],
        layers: Sequence[int],
        centerline: ArrayLike,
        *,
        on_route: Sequence[bool] | None = None,
        objects: Sequence[int] | None = None,
        initial_state: ArrayLike | None = None,
        reference_poses: ArrayLike | None = None,
        num_polygons: int | None = None,
        num_vertices: int | None = None,
        num_centerline: int | None = None,
        num_agents: int = 1,
        dtype=np.float32,
    ) -> PDMScene:
        """One scene (no batch dims) from map rings and a route centreline, with no agents.

        rings: R arrays (V_r, 2), each ring's vertices, not closed [m]; layers: R `MapLayer`
        values; on_route: R flags (default False); objects: R object ids for rings that form
        holes or MultiPolygon parts (default None: each ring is a polygon of its own).
        centerline: (C, 2) points or (C, 3) with headings (default: the direction to the
        next point). initial_state: (11,) (default zeros: at the origin, at rest);
        reference_poses: (8, 3) the PDM-Closed reference (default zeros: standing still).
        num_*: padding sizes (default: the sizes given) so that several scenes stack;
        num_agents padding agents (type -1) fill the (A, 51, .) agent arrays; add agents with
        `with_agents`.
        """
        rings = [np.asarray(r, np.float64).reshape(-1, 2) for r in rings]
        n_ring = len(rings)
        if len(layers) != n_ring:
            raise ValueError(f"PDMScene.from_polygons: {n_ring} rings but {len(layers)} layers")
        p = n_ring if num_polygons is None else num_polygons
        v = max([3] + [len(r) for r in rings]) if num_vertices is None else num_vertices
        if p < n_ring or any(len(r) > v for r in rings):
            raise ValueError(
                f"PDMScene.from_polygons: num_polygons={p} / num_vertices={v} are smaller "
                f"than the {n_ring} rings of up to {max(len(r) for r in rings)} vertices"
            )
        vertices = np.zeros((p, v, 2))
        mask = np.zeros((p, v), bool)
        for i, r in enumerate(rings):
            vertices[i, : len(r)], mask[i, : len(r)] = r, True
        layer = -np.ones(p, np.int32)
        layer[:n_ring] = layers
        route = np.zeros(p, bool)
        route[:n_ring] = False if on_route is None else np.asarray(on_route, bool)
        obj = None
        if objects is not None:
            obj = np.full(p, -1, np.int32)
            obj[:n_ring] = objects
        line = np.asarray(centerline, np.float64)
        if line.shape[-1] == 2:
            step = np.diff(line, axis=0)
            heading = np.arctan2(step[:, 1], step[:, 0])
            line = np.concatenate([line, np.append(heading, heading[-1:])[:, None]], -1)
        c = len(line) if num_centerline is None else num_centerline
        if c < len(line):
            raise ValueError(f"PDMScene.from_polygons: num_centerline={c} < {len(line)} points")
        centre = np.zeros((c, 3))
        centre[: len(line)] = line
        a = num_agents
        state = np.zeros(11) if initial_state is None else np.asarray(initial_state, np.float64)
        reference = np.zeros((8, 3)) if reference_poses is None else reference_poses
        return cls(
            initial_state=jnp.asarray(state, dtype),
            polygon_vertices=jnp.asarray(vertices, dtype),
            polygon_vertex_mask=jnp.asarray(mask),
            polygon_layer=jnp.asarray(layer),
            polygon_on_route=jnp.asarray(route),
            centerline=jnp.asarray(centre, dtype),
            centerline_mask=jnp.asarray(np.arange(c) < len(line)),
            agent_box=jnp.zeros((a, NUM_OBSERVATION_STEPS, 5), dtype),
            agent_velocity=jnp.zeros((a, NUM_OBSERVATION_STEPS, 2), dtype),
            agent_present=jnp.zeros((a, NUM_OBSERVATION_STEPS), bool),
            agent_type=-jnp.ones((a,), jnp.int32),
            agent_is_dynamic=jnp.zeros((a,), bool),
            reference_poses=jnp.asarray(reference, dtype),
            polygon_object=None if obj is None else jnp.asarray(obj),
        ).validate()

    def with_agents(self, agents: Sequence[AgentSpec]) -> PDMScene:
        """This one-scene `PDMScene` with `agents` in its first agent slots (the rest stay
        padding), each a box moving at constant velocity over the 51 observation steps:
        centre (x + vx t, y + vy t), t = 0 .. 5 s at 0.1 s. Raises if there are more agents
        than slots (build the scene with a larger `num_agents`)."""
        slots = self.agent_type.shape[-1]
        if self.agent_type.ndim != 1 or len(agents) > slots:
            raise ValueError(
                f"PDMScene.with_agents: {len(agents)} agents for {slots} slots of a scene "
                f"with agent_type shape {self.agent_type.shape}; build one scene with "
                "from_polygons(..., num_agents=N)"
            )
        box = np.array(self.agent_box, np.float64)
        velocity = np.array(self.agent_velocity, np.float64)
        present = np.array(self.agent_present)
        kind = np.array(self.agent_type)
        dynamic = np.array(self.agent_is_dynamic)
        t = 0.1 * np.arange(NUM_OBSERVATION_STEPS)
        for i, ag in enumerate(agents):
            ag = AgentSpec(*ag)
            box[i] = np.stack(
                [ag.x + ag.vx * t, ag.y + ag.vy * t]
                + [np.full_like(t, v) for v in (ag.heading, ag.length, ag.width)],
                -1,
            )
            velocity[i] = (ag.vx, ag.vy)
            present[i] = True
            kind[i] = int(ag.type)
            dynamic[i] = int(ag.type) in AGENT_TYPES if ag.dynamic is None else ag.dynamic
        dtype = self.agent_box.dtype
        return self.replace(
            agent_box=jnp.asarray(box, dtype),
            agent_velocity=jnp.asarray(velocity, dtype),
            agent_present=jnp.asarray(present),
            agent_type=jnp.asarray(kind, jnp.int32),
            agent_is_dynamic=jnp.asarray(dynamic),
        ).validate()

    def validate(self) -> PDMScene:
        """Dtypes and shapes fit the annotations (shared sizes and batch dims), floats are
        finite, and masks are prefixes of their rows. Padding entries (mask False, layer or
        type -1) must hold finite values too (the producers write 0): the score computes on
        every entry and masks afterwards. Under jit only dtypes and shapes are checked."""
        check_dataclass(self)
        if self.polygon_object is not None:
            check_arrays(
                "PDMScene",
                {
                    "polygon_layer": (self.polygon_layer, Int[Array, "... P"]),
                    "polygon_object": (self.polygon_object, Int[Array, "... P"]),
                },
            )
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
        if self.polygon_object is not None and is_concrete(self.polygon_object):
            _check_objects(self)
        return self


def _check_objects(scene: PDMScene) -> None:
    """The real rings of one object share its layer and on-route flag."""
    obj = np.asarray(scene.polygon_object)
    layer, route = np.asarray(scene.polygon_layer), np.asarray(scene.polygon_on_route)
    obj, layer, route = (np.broadcast_to(x, obj.shape).reshape(-1, obj.shape[-1])
                         for x in (obj, layer, route))  # fmt: skip
    for row, (o, ly, r) in enumerate(zip(obj, layer, route)):
        real = ly >= 0
        for name, value in (("polygon_layer", ly), ("polygon_on_route", r)):
            for ob in np.unique(o[real]):
                vals = np.unique(value[real & (o == ob)])
                if len(vals) > 1:
                    raise ValueError(
                        f"PDMScene.{name}: the rings of object {int(ob)} (scene row {row}) "
                        f"disagree ({vals.tolist()}); give every ring its object's value"
                    )
