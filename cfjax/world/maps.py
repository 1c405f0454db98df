"""Map building blocks: lanes, lane connectors, roadblocks and intersections as polygons.

Polygons follow NAVSIM's layers (`cfjax.metrics.scene.MapLayer`): every lane and lane connector
is cut into pieces of at most `SEGMENT_LENGTH` metres (as nuPlan lanes are), each piece an
exterior ring of at most `MAX_VERTICES` vertices; roadblocks (one per driving direction and
road piece) and intersection boxes form the drivable area.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cfjax.metrics.scene import MapLayer
from cfjax.world.paths import Path, from_curvature

LANE_WIDTH = 3.5  # m
SHOULDER = 1.0  # m of drivable area beyond the outermost lane (the tracker needs slack)
SEGMENT_LENGTH = 20.0  # m, longest lane / roadblock piece
VERTEX_SPACING = 2.5  # m, along-track spacing of polygon vertices
MAX_VERTICES = 2 * (int(SEGMENT_LENGTH / VERTEX_SPACING) + 1)  # 18


@dataclasses.dataclass
class Lane:
    """A lane centreline in its driving direction."""

    path: Path
    layer: MapLayer
    on_route: bool
    width: float = LANE_WIDTH
    polygon_ids: list[int] = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class MapData:
    """Map of one scene, in one frame: polygons with layers, lanes, route flags."""

    polygons: list[np.ndarray] = dataclasses.field(default_factory=list)
    layers: list[int] = dataclasses.field(default_factory=list)
    on_route: list[bool] = dataclasses.field(default_factory=list)
    lanes: list[Lane] = dataclasses.field(default_factory=list)

    def add_polygon(self, vertices: np.ndarray, layer: MapLayer, on_route: bool = False):
        self.polygons.append(np.asarray(vertices, np.float64))
        self.layers.append(int(layer))
        self.on_route.append(bool(on_route))

    def add_lane(self, lane: Lane) -> Lane:
        self.lanes.append(lane)
        for ring in strip_polygons(lane.path, lane.width / 2, -lane.width / 2):
            lane.polygon_ids.append(len(self.polygons))
            self.add_polygon(ring, lane.layer, lane.on_route)
        return lane

    def set_on_route(self, lane: Lane) -> None:
        lane.on_route = True
        for i in lane.polygon_ids:
            self.on_route[i] = True

    def add_roadblock(self, ref: Path, left, right) -> None:
        for ring in strip_polygons(ref, left, right):
            self.add_polygon(ring, MapLayer.ROADBLOCK)

    def drivable_polygons(self) -> list[np.ndarray]:
        drivable = (int(MapLayer.ROADBLOCK), int(MapLayer.INTERSECTION))
        return [p for p, layer in zip(self.polygons, self.layers) if layer in drivable]


def _offsets(ref: Path, value) -> np.ndarray:
    return np.broadcast_to(np.asarray(value, np.float64), ref.s.shape)


def strip_polygons(ref: Path, left, right) -> list[np.ndarray]:
    """Rings covering the strip between lateral offsets `left` > `right` of `ref`.

    `left` / `right` are scalars or per-point arrays (N,) (lanes that taper in a merge). Each
    ring is the left boundary forward then the right boundary backward, not closed.
    """
    left_o, right_o = _offsets(ref, left), _offsets(ref, right)
    n_pieces = max(int(np.ceil(ref.length / SEGMENT_LENGTH - 1e-6)), 1)
    piece = ref.length / n_pieces
    per_side = max(int(np.ceil(piece / VERTEX_SPACING - 1e-6)), 1) + 1
    # All pieces sampled at once: (n_pieces, per_side) arc lengths.
    s = (np.arange(n_pieces)[:, None] + np.linspace(0.0, 1.0, per_side)[None]) * piece
    pose = ref.sample(s)
    normal = np.stack([-np.sin(pose[..., 2]), np.cos(pose[..., 2])], -1)
    lo = np.interp(s, ref.s, left_o)[..., None]
    ro = np.interp(s, ref.s, right_o)[..., None]
    left_pts = pose[..., :2] + lo * normal
    right_pts = (pose[..., :2] + ro * normal)[:, ::-1]
    rings = np.concatenate([left_pts, right_pts], 1)
    return list(rings)


def straight(start: np.ndarray, length: float) -> Path:
    return from_curvature(np.asarray(start, np.float64), [length], [0.0])


def quarter_turn(start: np.ndarray, radius: float, left: bool) -> Path:
    """A 90-degree arc of `radius` from pose `start`, to the left or the right."""
    kappa = (1.0 if left else -1.0) / radius
    return from_curvature(np.asarray(start, np.float64), [0.5 * np.pi * radius], [kappa])


def two_way_road(
    m: MapData, ref: Path, n_forward: int, n_oncoming: int, route_forward: bool
) -> tuple[list[Lane], list[Lane]]:
    """Lanes along `ref`: forward lanes on the right (offsets -w/2, -3w/2, ...), oncoming on
    the left (driving along the reversed path); one roadblock per direction, with a shoulder
    of `SHOULDER` metres on the outer side."""
    fwd = [
        m.add_lane(Lane(ref.offset(-(i + 0.5) * LANE_WIDTH), MapLayer.LANE, route_forward))
        for i in range(n_forward)
    ]
    onc = [
        m.add_lane(Lane(ref.offset((j + 0.5) * LANE_WIDTH).reversed(), MapLayer.LANE, False))
        for j in range(n_oncoming)
    ]
    if n_forward:
        left = 0.0 if n_oncoming else SHOULDER
        m.add_roadblock(ref, left, -n_forward * LANE_WIDTH - SHOULDER)
    if n_oncoming:
        right = 0.0 if n_forward else -SHOULDER
        m.add_roadblock(ref, n_oncoming * LANE_WIDTH + SHOULDER, right)
    return fwd, onc
