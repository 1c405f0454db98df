"""Scene samplers: road layout, route, semantic context and agents of one synthetic scene.

Every sampler builds the scene in a map frame and returns a `Layout`; `cfjax.world.generator`
moves it into the ego's rear-axle frame at t = 0, plans the expert and the reference, and
checks them. Scene types:

    straight  two-way road, 1-2 lanes per direction
    curve     a straight run into an arc (radius 50-150 m), either side
    junction  a 4-way or 3-way junction with left / straight / right exits, an intersection
              box, lane connectors, optional traffic light and "road closed" sign
    merge     the ego lane ends and merges into the lane on its left
    blocked   the ego lane is blocked by a broken-down car or barriers and cones; with a
              second lane the expert changes lanes, otherwise it stops behind the obstacle

Semantic context that the BEV raster does not show (traffic-light state, road-closed sign,
construction-zone speed limit, brake lights of the lead car) drives the expert and is written
into the caption.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cfjax.metrics.scene import MapLayer, ObjectType
from cfjax.world.maps import (
    LANE_WIDTH,
    SHOULDER,
    Lane,
    MapData,
    quarter_turn,
    straight,
    two_way_road,
)
from cfjax.world.paths import Path, concat, from_curvature, smoothstep5

SCENE_TYPES = ("straight", "curve", "junction", "merge", "blocked")
SCENE_WEIGHTS = (0.15, 0.2, 0.35, 0.15, 0.15)

# Traffic-light states (semantics["traffic_light"]).
LIGHT_NONE, LIGHT_GREEN, LIGHT_RED = 0, 1, 2
# Commands (NAVSIM one-hot order).
LEFT, STRAIGHT, RIGHT, UNKNOWN = 0, 1, 2, 3

URBAN_LIMIT = 13.9  # m/s, 50 km/h
JUNCTION_LIMIT = 11.1  # m/s, 40 km/h
CONSTRUCTION_LIMIT = 8.3  # m/s, 30 km/h


@dataclasses.dataclass
class AgentSpec:
    """A scripted agent: moves along `path` from arc length s0 at speed v0, brakes at
    `decel` from t_brake down to v_min; or follows the ego's own track with a time lag."""

    path: Path
    s0: float
    v0: float
    kind: ObjectType
    length: float
    width: float
    dynamic: bool = True
    t_brake: float = np.inf
    decel: float = 0.0
    v_min: float = 0.0
    follow_lag: float | None = None  # s; the agent replays the ego's route track
    follow_gap: float = 0.0  # m behind that track


@dataclasses.dataclass
class Layout:
    """One scene before planning, in the map frame."""

    scene_type: str
    map: MapData
    route: Path  # lane-level route centreline
    s_ego: float  # ego rear axle on the route at t = 0
    v0: float
    a0: float
    command: int
    limit: np.ndarray  # (N,) speed limit along the route [m/s]
    agents: list[AgentSpec]
    expert_offset: np.ndarray  # (N,) lateral offset of the expert path from the route
    stop_s: float | None = None  # route arc length of a stop line the expert must obey
    semantics: dict = dataclasses.field(default_factory=dict)


def vehicle(rng, path, s0, v0, **kw) -> AgentSpec:
    return AgentSpec(
        path, s0, v0, ObjectType.VEHICLE, rng.uniform(4.2, 5.2), rng.uniform(1.8, 2.1), **kw
    )


def _limit_profile(rng, route: Path, s_ego: float, base: float, semantics: dict, p: float):
    """Base limit, with a construction zone (lower limit) ahead with probability p."""
    limit = np.full(route.s.shape, base)
    semantics.update(construction=False, construction_start=-1.0, speed_limit=base)
    if rng.random() < p:
        start = s_ego + rng.uniform(10.0, 40.0)
        limit[(route.s >= start) & (route.s <= start + 80.0)] = CONSTRUCTION_LIMIT
        semantics.update(
            construction=True, construction_start=start - s_ego, speed_limit=CONSTRUCTION_LIMIT
        )
    return limit


def _lead_agents(rng, agents, path: Path, s_ego, v0, v_limit, semantics, p=0.6):
    """A lead car ahead in the ego lane, sometimes braking (its brake lights are semantic).

    The gap grows with the closing speed so that the scene does not start inside the PDM
    score's 0.9 s time-to-collision window.
    """
    semantics.setdefault("lead_braking", False)
    if rng.random() >= p:
        return
    v = rng.uniform(0.4, 1.0) * v_limit
    gap = rng.uniform(14.0, 40.0) + 1.5 * max(v0 - v, 0.0)
    kw = {}
    if rng.random() < 0.45:
        kw = dict(t_brake=rng.uniform(0.0, 1.5), decel=rng.uniform(1.0, 2.5), v_min=0.0)
        semantics["lead_braking"] = True
    agents.append(vehicle(rng, path, s_ego + gap, v, **kw))


def _follower(rng, agents, route: Path, p=0.35):
    if rng.random() < p:
        agents.append(
            vehicle(
                rng,
                route,
                0.0,
                0.0,
                follow_lag=rng.uniform(1.0, 2.0),
                follow_gap=rng.uniform(7.0, 10.0),
            )
        )


def _parked(rng, agents, lane: Path, s_ego: float, p=0.4):
    """Parked cars just beyond the shoulder of the outermost forward lane (static vehicles)."""
    if rng.random() >= p:
        return
    shoulder = lane.offset(-(LANE_WIDTH / 2 + SHOULDER + 1.2))
    for s in s_ego + np.sort(rng.uniform(-10.0, 70.0, rng.integers(1, 4))):
        agents.append(vehicle(rng, shoulder, s, 0.0))


def road_scene(rng, kind: str) -> Layout:
    """straight / curve / blocked: a two-way road with an optional curve."""
    m = MapData()
    if kind == "curve":
        radius = rng.uniform(50.0, 150.0) * rng.choice([-1.0, 1.0])
        lead_in = rng.uniform(10.0, 60.0)
        ref = from_curvature(np.zeros(3), [lead_in, 150.0 - lead_in], [0.0, 1.0 / radius])
    else:
        radius = rng.uniform(300.0, 2000.0) * rng.choice([-1.0, 1.0])
        ref = from_curvature(np.zeros(3), [150.0], [1.0 / radius if kind == "straight" else 0.0])
    n_fwd = int(rng.integers(1, 3))
    n_onc = 1 if (n_fwd == 1 or rng.random() < 0.6) else 0
    fwd, onc = two_way_road(m, ref, n_fwd, n_onc, route_forward=True)
    ego_lane = int(rng.integers(0, n_fwd))
    route = fwd[ego_lane].path
    s_ego = 30.0
    semantics: dict = {"traffic_light": LIGHT_NONE, "closed_exit": -1}
    limit = _limit_profile(rng, route, s_ego, URBAN_LIMIT, semantics, p=0.3)
    # Approaching a blocked lane slowly keeps the obstacle inside the BEV (48 m ahead).
    v0 = rng.uniform(3.0, 9.0 if kind == "blocked" else URBAN_LIMIT)
    agents: list[AgentSpec] = []
    offset = np.zeros(route.s.shape)
    semantics["lane_change"] = 0
    if kind == "blocked":
        other = ego_lane - 1 if ego_lane == 1 else (1 if n_fwd == 2 else None)
        change_len = max(25.0, 3.5 * v0)
        lc_start = s_ego + rng.uniform(0.0, 3.0)
        s_first = lc_start + change_len + rng.uniform(6.0, 10.0)  # nearest obstacle part
        if rng.random() < 0.5:
            car = vehicle(rng, route, 0.0, 0.0)
            car.s0 = s_first + car.length / 2
            agents.append(car)
            s_obs = car.s0
            semantics["obstacle"] = "car"
        else:
            # Three cones in a taper, then a barrier across the lane.
            s_obs = s_first + 4.5
            agents.append(AgentSpec(route, s_obs, 0.0, ObjectType.BARRIER, 0.6, 3.0, dynamic=False))
            for i, lat in enumerate((-0.9, 0.0, 0.9)):
                agents.append(
                    AgentSpec(
                        route.offset(lat),
                        s_first + 1.5 * i,
                        0.0,
                        ObjectType.TRAFFIC_CONE,
                        0.5,
                        0.5,
                        dynamic=False,
                    )
                )
            semantics["obstacle"] = "barrier"
        if other is not None:
            shift = (ego_lane - other) * LANE_WIDTH  # lane 0 is left of lane 1
            offset = shift * smoothstep5((route.s - lc_start) / change_len)
            semantics["lane_change"] = 1 if shift > 0 else -1
        else:
            if n_onc:
                onc_path = onc[0].path
                s_on = onc_path.length - s_obs - rng.uniform(-20.0, 30.0)
                agents.append(vehicle(rng, onc_path, s_on, rng.uniform(7.0, 12.0)))
            _follower(rng, agents, route)
    else:
        _lead_agents(rng, agents, route, s_ego, v0, URBAN_LIMIT, semantics)
        _follower(rng, agents, route)
        if n_fwd == 2 and rng.random() < 0.6:
            neighbour = fwd[1 - ego_lane].path
            agents.append(
                vehicle(rng, neighbour, s_ego + rng.uniform(-20.0, 40.0), rng.uniform(5, 13))
            )
    if n_onc and rng.random() < 0.7:
        onc_path = onc[0].path
        for _ in range(int(rng.integers(1, 3))):
            s_on = onc_path.length - s_ego - rng.uniform(15.0, 90.0)
            agents.append(vehicle(rng, onc_path, s_on, rng.uniform(6.0, 13.0)))
    if kind != "blocked":
        _parked(rng, agents, fwd[-1].path, s_ego)
    return Layout(
        kind,
        m,
        route,
        s_ego,
        v0,
        rng.uniform(-0.3, 0.3),
        STRAIGHT if rng.random() > 0.05 else UNKNOWN,
        limit,
        agents,
        offset,
        None,
        semantics,
    )


def merge_scene(rng) -> Layout:
    """The ego lane (right) tapers into the lane on its left over 40 m."""
    m = MapData()
    radius = rng.uniform(200.0, 2000.0) * rng.choice([-1.0, 1.0])
    ref = from_curvature(np.zeros(3), [150.0], [1.0 / radius])
    main = m.add_lane(Lane(ref.offset(-0.5 * LANE_WIDTH), MapLayer.LANE, True))
    n_onc = int(rng.random() < 0.7)
    onc = []
    if n_onc:
        onc = [m.add_lane(Lane(ref.offset(0.5 * LANE_WIDTH).reversed(), MapLayer.LANE, False))]
        m.add_roadblock(ref, LANE_WIDTH + SHOULDER, 0.0)
    s_ego = 30.0
    s_merge = s_ego + rng.uniform(5.0, 30.0)
    taper = 40.0
    merge_end = s_merge + taper
    part = ref.slice(0.0, merge_end)
    lat = -1.5 * LANE_WIDTH + LANE_WIDTH * smoothstep5((part.s - s_merge) / taper)
    merging = m.add_lane(Lane(part.offset(lat), MapLayer.LANE, True))
    right_edge = np.interp(ref.s, part.s, lat - 0.5 * LANE_WIDTH, right=-LANE_WIDTH) - SHOULDER
    m.add_roadblock(ref, 0.0 if n_onc else SHOULDER, right_edge)
    route = concat([merging.path, main.path.slice(merge_end, main.path.length)])
    semantics: dict = {"traffic_light": LIGHT_NONE, "closed_exit": -1, "lane_change": 0}
    limit = _limit_profile(rng, route, s_ego, URBAN_LIMIT, semantics, p=0.2)
    v0 = rng.uniform(4.0, URBAN_LIMIT)
    agents: list[AgentSpec] = []
    _lead_agents(rng, agents, route, s_ego, v0, URBAN_LIMIT, semantics, p=0.3)
    if rng.random() < 0.7:
        ahead = s_ego + rng.uniform(12.0, 40.0)
        agents.append(vehicle(rng, main.path, ahead, rng.uniform(0.5, 0.9) * v0 + 2.0))
    if onc and rng.random() < 0.6:
        s_on = onc[0].path.length - s_ego - rng.uniform(20.0, 90.0)
        agents.append(vehicle(rng, onc[0].path, s_on, rng.uniform(6.0, 13.0)))
    return Layout(
        "merge",
        m,
        route,
        s_ego,
        v0,
        rng.uniform(-0.3, 0.3),
        STRAIGHT,
        limit,
        agents,
        np.zeros(route.s.shape),
        None,
        semantics,
    )


def junction_scene(rng) -> Layout:
    """A junction ahead: approach road, intersection box, exits left / straight / right."""
    m = MapData()
    h = rng.uniform(8.0, 11.0)  # intersection half size [m]
    dist = rng.uniform(12.0, 45.0)  # ego rear axle -> stop line [m]
    back = 30.0
    x_stop = back + dist
    xj = x_stop + h  # intersection centre on the x axis
    layouts = ((LEFT, STRAIGHT, RIGHT), (LEFT, RIGHT), (LEFT, STRAIGHT), (STRAIGHT, RIGHT))
    exits = layouts[int(rng.choice(4, p=(0.45, 0.25, 0.15, 0.15)))]
    semantics: dict = {"lane_change": 0}

    approach_ref = straight(np.zeros(3), x_stop)
    fwd, onc = two_way_road(m, approach_ref, 1, 1, route_forward=True)
    exit_start = {
        LEFT: np.array([xj, h, np.pi / 2]),
        STRAIGHT: np.array([xj + h, 0.0, 0.0]),
        RIGHT: np.array([xj, -h, -np.pi / 2]),
    }
    exit_lanes = {}
    for e in exits:
        exit_lanes[e] = two_way_road(m, straight(exit_start[e], 80.0), 1, 1, False)
    # The box reaches SHOULDER metres into each arm, so the kerb corners between arms are
    # drivable where a tracked turn cuts them.
    g = h + SHOULDER
    m.add_polygon(
        np.array([[xj - g, -g], [xj + g, -g], [xj + g, g], [xj - g, g]]), MapLayer.INTERSECTION
    )

    # Command from the navigation; a closed exit sends the route through another one.
    command = int(rng.choice(exits))
    route_exit = command
    closed = -1
    if len(exits) >= 2 and rng.random() < 0.3:
        closed = command
        route_exit = int(rng.choice([e for e in exits if e != command]))
    semantics["closed_exit"] = closed
    entry = np.array([x_stop, -0.5 * LANE_WIDTH, 0.0])
    connectors = {
        LEFT: quarter_turn(entry, h + 0.5 * LANE_WIDTH, left=True),
        STRAIGHT: straight(entry, 2 * h),
        RIGHT: quarter_turn(entry, h - 0.5 * LANE_WIDTH, left=False),
    }
    route_conn = None
    for e in exits:
        lane = m.add_lane(Lane(connectors[e], MapLayer.LANE_CONNECTOR, e == route_exit))
        if e == route_exit:
            route_conn = lane
    # Crossing connectors for the cross road (both arms needed) and the oncoming straight.
    cross_paths = []
    if LEFT in exits and RIGHT in exits:
        for start in (
            np.array([xj - 0.5 * LANE_WIDTH, h, -np.pi / 2]),
            np.array([xj + 0.5 * LANE_WIDTH, -h, np.pi / 2]),
        ):
            cross_paths.append(
                m.add_lane(Lane(straight(start, 2 * h), MapLayer.LANE_CONNECTOR, False))
            )
    onc_through = None
    if STRAIGHT in exits:
        start = np.array([xj + h, 0.5 * LANE_WIDTH, np.pi])
        onc_through = m.add_lane(Lane(straight(start, 2 * h), MapLayer.LANE_CONNECTOR, False))
    for lane in exit_lanes[route_exit][0]:
        m.set_on_route(lane)

    route = concat([fwd[0].path, route_conn.path, exit_lanes[route_exit][0][0].path])
    s_ego = back
    light = LIGHT_NONE
    if rng.random() < 0.8:
        light = LIGHT_RED if rng.random() < 0.45 else LIGHT_GREEN
    semantics["traffic_light"] = light
    limit = _limit_profile(rng, route, s_ego, JUNCTION_LIMIT, semantics, p=0.1)
    v_max = JUNCTION_LIMIT
    if light == LIGHT_RED:  # the expert must be able to stop comfortably before the line
        v_max = min(v_max, np.sqrt(2.0 * 1.5 * max(dist - 6.0, 1.0)))
    v0 = rng.uniform(min(2.0, v_max), v_max)
    agents: list[AgentSpec] = []
    if light != LIGHT_RED:
        _lead_agents(rng, agents, route, s_ego, v0, JUNCTION_LIMIT, semantics, p=0.35)
    else:
        semantics["lead_braking"] = False
    _follower(rng, agents, route, p=0.3)
    for path in cross_paths:
        if light == LIGHT_RED and rng.random() < 0.7:
            # Cross traffic has green: it passes through the junction.
            agents.append(vehicle(rng, _extend_back(path.path), rng.uniform(0, 30), 9.0))
        elif light == LIGHT_GREEN and rng.random() < 0.5:
            waiting = _extend_back(path.path)
            agents.append(vehicle(rng, waiting, 30.0 - rng.uniform(3.0, 12.0), 0.0))
    if onc_through is not None and rng.random() < 0.5:
        track = _extend_back(onc_through.path)
        if light == LIGHT_RED:
            agents.append(vehicle(rng, track, 30.0 - rng.uniform(3.0, 10.0), 0.0))
        elif route_exit != LEFT:
            agents.append(vehicle(rng, track, rng.uniform(0.0, 40.0), rng.uniform(6.0, 10.0)))
    if rng.random() < 0.5:
        s_on = onc[0].path.length - s_ego - rng.uniform(-10.0, 25.0)
        agents.append(vehicle(rng, onc[0].path, s_on, rng.uniform(5.0, 10.0)))
    stop_s = route.project(np.array([[x_stop - 0.5, -0.5 * LANE_WIDTH]]))[0][0]
    return Layout(
        "junction",
        m,
        route,
        s_ego,
        v0,
        rng.uniform(-0.3, 0.3),
        command,
        limit,
        agents,
        np.zeros(route.s.shape),
        float(stop_s) if light == LIGHT_RED else None,
        semantics,
    )


def _extend_back(path: Path, length: float = 30.0) -> Path:
    """A connector with 30 m of straight approach in front of it (agent tracks)."""
    start = path.sample(np.array([0.0]))[0]
    back = start - np.array([length * np.cos(start[2]), length * np.sin(start[2]), 0.0])
    return concat([straight(back, length), path])


def sample_layout(rng: np.random.Generator) -> Layout:
    kind = SCENE_TYPES[int(rng.choice(len(SCENE_TYPES), p=SCENE_WEIGHTS))]
    if kind == "junction":
        return junction_scene(rng)
    if kind == "merge":
        return merge_scene(rng)
    return road_scene(rng, kind)
