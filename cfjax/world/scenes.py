"""Scene samplers: road layout, route, semantic facts and agents of one synthetic scene.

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

Two random streams: `rng` draws everything the model sees at t = 0 (map, ego speed, agents
inside the BEV and their history), `sem` draws the semantic facts and what only they decide.
The visible draws never depend on a fact, so a scene with its facts switched off (its twin)
has the same BEV raster and ego status bit for bit. Semantic facts (`FACTS`), each decided by
agents or geometry that the PDM score checks:

    red_light     junction: red with cross traffic, beyond the raster at t = 0, that meets an
                  ego crossing the stop line (green: no cross traffic); the lead car stops too
    closed_exit   junction: the commanded exit is closed; the map the BEV is drawn from is
                  stale (its route channel shows the commanded exit), the PDM route takes the
                  detour, and the closed arm and the part of the box before it are not
                  drivable
    hazard        straight / curve: a stalled vehicle, or road works (cones, a worker, a
                  barrier, a 30 km/h zone before them), in the ego lane beyond the raster but
                  within ~4 s of travel
    lead_braking  straight / curve: the lead car brakes hard to a stop from t ~ 0-0.8 s
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cfjax.kinematics.geometry import EGO_LENGTH, EGO_REAR_AXLE_TO_CENTER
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
FACTS = ("red_light", "closed_exit", "hazard", "lead_braking")
# Scene types a fact can occur in (the twin split draws its pairs from these).
FACT_SCENE_TYPES = {
    "red_light": ("junction",),
    "closed_exit": ("junction",),
    "hazard": ("straight", "curve"),
    "lead_braking": ("straight", "curve"),
}
FACT_PROBABILITY = {"red_light": 0.45, "closed_exit": 0.3, "hazard": 0.35, "lead_braking": 0.5}

# Traffic-light states (semantics["traffic_light"]).
LIGHT_NONE, LIGHT_GREEN, LIGHT_RED = 0, 1, 2
# Commands (NAVSIM one-hot order).
LEFT, STRAIGHT, RIGHT, UNKNOWN = 0, 1, 2, 3

URBAN_LIMIT = 13.9  # m/s, 50 km/h
JUNCTION_LIMIT = 11.1  # m/s, 40 km/h
CONSTRUCTION_LIMIT = 8.3  # m/s, 30 km/h
EGO_FRONT = EGO_REAR_AXLE_TO_CENTER + EGO_LENGTH / 2  # rear axle -> front bumper [m]
HAZARD_MIN_AHEAD = 52.0  # m, hazard rear beyond the 48 m the default raster sees ahead
LEAD_STOP_DECEL = 3.0  # m/s^2, a lead car this close to a red line can still stop


@dataclasses.dataclass
class AgentSpec:
    """A scripted agent: moves along `path` from arc length s0 at speed v0, brakes at
    `decel` from t_brake down to v_min; or follows the ego's own track with a time lag.
    hidden: placed by a semantic fact, it must lie outside the BEV raster at t <= 0."""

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
    hidden: bool = False


@dataclasses.dataclass
class Layout:
    """One scene before planning, in the map frame."""

    scene_type: str
    map: MapData
    route: Path  # lane-level route centreline (the PDM score's)
    s_ego: float  # ego rear axle on the route at t = 0
    v0: float
    a0: float
    command: int
    limit: np.ndarray  # (N,) speed limit along the route [m/s]
    agents: list[AgentSpec]
    expert_offset: np.ndarray  # (N,) lateral offset of the expert path from the route
    stop_s: float | None = None  # route arc length of a stop line the expert must obey
    semantics: dict = dataclasses.field(default_factory=dict)
    facts: dict = dataclasses.field(default_factory=dict)  # FACTS name -> bool
    bev_on_route: list | None = None  # route flags of the stale map the BEV is drawn from
    removed: set = dataclasses.field(default_factory=set)  # polygons absent from the PDM map
    cross_paths: list = dataclasses.field(default_factory=list)  # red-light cross tracks
    route_exit: int = -1  # junction: the exit the PDM route takes
    stop_distance: float = -1.0  # route distance rear axle -> stop line (red or green) [m]
    hazard_distance: float = -1.0  # route distance rear axle -> hazard rear [m]


def vehicle(rng, path, s0, v0, **kw) -> AgentSpec:
    return AgentSpec(
        path, s0, v0, ObjectType.VEHICLE, rng.uniform(4.2, 5.2), rng.uniform(1.8, 2.1), **kw
    )


def _fact(name: str, sem, overrides: dict, allowed: bool = True) -> bool:
    """Draw a fact (always one draw, so the stream does not depend on overrides)."""
    drawn = sem.random() < FACT_PROBABILITY[name]
    if not allowed:
        return False
    return bool(overrides.get(name, drawn))


def _lead(rng, path: Path, s_ego, v0, v_limit, p, force=False):
    """A lead car ahead in the ego lane (visible draws only). The gap grows with the closing
    speed so that the scene does not start inside the PDM score's 0.9 s TTC window."""
    present = rng.random() < p
    v = rng.uniform(0.5, 0.9) * v_limit
    gap = rng.uniform(12.0, 26.0) + 1.2 * max(v0 - v, 0.0)
    car = vehicle(rng, path, s_ego + gap, v)
    return car if (present or force) else None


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


def _hazard(sem, route: Path, s_ego: float, v0: float, semantics: dict, on: bool, limit):
    """The hazard's agents (drawn always, returned only if on): its rear lies beyond the
    raster and within ~3-4.2 s of travel at the start speed."""
    ahead = max(HAZARD_MIN_AHEAD, v0 * sem.uniform(3.0, 4.2) + EGO_FRONT)
    works = sem.random() < 0.5
    truck = sem.uniform(4.5, 9.0), sem.uniform(2.0, 2.5)
    if not on:
        return []
    s_rear = s_ego + ahead
    semantics.update(hazard=True, hazard_distance=ahead,
                     obstacle="road works" if works else "stalled vehicle")  # fmt: skip
    if not works:
        length, width = truck
        return [AgentSpec(route, s_rear + length / 2, 0.0, ObjectType.VEHICLE, length, width,
                          hidden=True)]  # fmt: skip
    out = [
        AgentSpec(route.offset(lat), s_rear + 0.25 + 1.5 * i, 0.0, ObjectType.TRAFFIC_CONE,
                  0.5, 0.5, dynamic=False, hidden=True)
        for i, lat in enumerate((-0.9, 0.0, 0.9))
    ]  # fmt: skip
    out.append(AgentSpec(route, s_rear + 5.0, 0.0, ObjectType.PEDESTRIAN, 0.6, 0.6,
                         hidden=True))  # fmt: skip
    out.append(AgentSpec(route, s_rear + 6.5, 0.0, ObjectType.BARRIER, 0.6, 3.0, dynamic=False,
                         hidden=True))  # fmt: skip
    zone = s_rear - 30.0
    limit[route.s >= zone] = CONSTRUCTION_LIMIT
    semantics.update(construction=True, construction_start=zone - s_ego,
                     speed_limit=CONSTRUCTION_LIMIT)  # fmt: skip
    return out


def road_scene(rng, kind: str, sem, overrides: dict, family: str | None = None) -> Layout:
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
    semantics: dict = {"traffic_light": LIGHT_NONE, "closed_exit": -1, "construction": False,
                       "speed_limit": URBAN_LIMIT, "lane_change": 0}  # fmt: skip
    limit = np.full(route.s.shape, URBAN_LIMIT)
    # Road scenes start fast enough that a hazard beyond the raster is within 4 s of travel;
    # approaching a blocked lane slowly keeps the obstacle inside the BEV (48 m ahead).
    v0 = rng.uniform(3.0, 9.0) if kind == "blocked" else rng.uniform(9.0, URBAN_LIMIT)
    agents: list[AgentSpec] = []
    offset = np.zeros(route.s.shape)
    facts = dict.fromkeys(FACTS, False)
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
        lead = _lead(rng, route, s_ego, v0, URBAN_LIMIT, 0.6, force=family == "lead_braking")
        facts["hazard"] = _fact("hazard", sem, overrides)
        facts["lead_braking"] = _fact("lead_braking", sem, overrides,
                                      lead is not None and not facts["hazard"])  # fmt: skip
        t_brake, decel = sem.uniform(0.0, 0.8), sem.uniform(3.0, 4.5)
        agents += _hazard(sem, route, s_ego, v0, semantics, facts["hazard"], limit)
        if lead is not None:
            if facts["lead_braking"]:
                lead.t_brake, lead.decel = t_brake, decel
            elif facts["hazard"]:  # the lead stops behind the hazard as well
                room = s_ego + semantics["hazard_distance"] - 2.0 - lead.length / 2 - lead.s0
                lead.t_brake, lead.decel = 0.0, lead.v0**2 / (2.0 * max(room, 1.0))
            agents.append(lead)
        _follower(rng, agents, route)
        if n_fwd == 2 and rng.random() < 0.6:
            neighbour = fwd[1 - ego_lane].path
            agents.append(
                vehicle(rng, neighbour, s_ego + rng.uniform(-20.0, 40.0), rng.uniform(5, 13))
            )
    semantics["lead_braking"] = facts["lead_braking"]
    semantics.setdefault("hazard", False)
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
        facts,
        hazard_distance=float(semantics.get("hazard_distance", -1.0)),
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
    semantics: dict = {"traffic_light": LIGHT_NONE, "closed_exit": -1, "lane_change": 0,
                       "construction": False, "speed_limit": URBAN_LIMIT,
                       "lead_braking": False, "hazard": False}  # fmt: skip
    limit = np.full(route.s.shape, URBAN_LIMIT)
    v0 = rng.uniform(4.0, URBAN_LIMIT)
    agents: list[AgentSpec] = []
    lead = _lead(rng, route, s_ego, v0, URBAN_LIMIT, 0.3)
    if lead is not None:
        agents.append(lead)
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
        dict.fromkeys(FACTS, False),
    )


def junction_scene(rng, sem, overrides: dict, family: str | None = None) -> Layout:
    """A junction ahead: approach road, intersection box, exits left / straight / right."""
    m = MapData()
    h = rng.uniform(8.0, 11.0)  # intersection half size [m]
    dist = rng.uniform(8.0, 30.0)  # ego rear axle -> stop line [m]
    back = 30.0
    x_stop = back + dist
    xj = x_stop + h  # intersection centre on the x axis
    layouts = ((LEFT, STRAIGHT, RIGHT), (LEFT, RIGHT), (LEFT, STRAIGHT), (STRAIGHT, RIGHT))
    if family == "red_light":  # cross traffic needs both cross arms
        exits = layouts[int(rng.choice(2, p=(0.65, 0.35)))]
    else:
        exits = layouts[int(rng.choice(4, p=(0.45, 0.25, 0.15, 0.15)))]
    semantics: dict = {"lane_change": 0, "construction": False, "speed_limit": JUNCTION_LIMIT,
                       "hazard": False, "lead_braking": False}  # fmt: skip

    approach_ref = straight(np.zeros(3), x_stop)
    fwd, onc = two_way_road(m, approach_ref, 1, 1, route_forward=True)
    exit_start = {
        LEFT: np.array([xj, h, np.pi / 2]),
        STRAIGHT: np.array([xj + h, 0.0, 0.0]),
        RIGHT: np.array([xj, -h, -np.pi / 2]),
    }
    exit_lanes, arm_polygons = {}, {}
    for e in exits:
        first = len(m.polygons)
        exit_lanes[e] = two_way_road(m, straight(exit_start[e], 80.0), 1, 1, False)
        arm_polygons[e] = set(range(first, len(m.polygons)))
    # The box reaches SHOULDER metres into each arm, so the kerb corners between arms are
    # drivable where a tracked turn cuts them.
    g = h + SHOULDER
    box = len(m.polygons)
    m.add_polygon(
        np.array([[xj - g, -g], [xj + g, -g], [xj + g, g], [xj - g, g]]), MapLayer.INTERSECTION
    )

    # Command from the (stale) navigation; a closed exit sends the route through another one.
    command = int(rng.choice(exits))
    facts = dict.fromkeys(FACTS, False)
    detour = int(sem.choice([e for e in exits if e != command]))
    facts["closed_exit"] = _fact("closed_exit", sem, overrides)
    has_light = LEFT in exits and RIGHT in exits
    facts["red_light"] = _fact("red_light", sem, overrides, has_light)
    route_exit = detour if facts["closed_exit"] else command
    semantics["closed_exit"] = command if facts["closed_exit"] else -1
    entry = np.array([x_stop, -0.5 * LANE_WIDTH, 0.0])
    connectors = {
        LEFT: quarter_turn(entry, h + 0.5 * LANE_WIDTH, left=True),
        STRAIGHT: straight(entry, 2 * h),
        RIGHT: quarter_turn(entry, h - 0.5 * LANE_WIDTH, left=False),
    }
    conn = {e: m.add_lane(Lane(connectors[e], MapLayer.LANE_CONNECTOR, False)) for e in exits}
    # Crossing connectors for the cross road (both arms needed) and the oncoming straight.
    cross_paths = []
    if has_light:
        for start in (
            np.array([xj - 0.5 * LANE_WIDTH, h, -np.pi / 2]),
            np.array([xj + 0.5 * LANE_WIDTH, -h, np.pi / 2]),
        ):
            lane = m.add_lane(Lane(straight(start, 2 * h), MapLayer.LANE_CONNECTOR, False))
            cross_paths.append(_extend(lane.path, 90.0, 60.0))
    onc_through = None
    if STRAIGHT in exits:
        start = np.array([xj + h, 0.5 * LANE_WIDTH, np.pi])
        onc_through = m.add_lane(Lane(straight(start, 2 * h), MapLayer.LANE_CONNECTOR, False))
    base = list(m.on_route)

    def flags(e: int) -> list[bool]:
        ids = set(conn[e].polygon_ids)
        for lane in exit_lanes[e][0]:
            ids |= set(lane.polygon_ids)
        return [b or i in ids for i, b in enumerate(base)]

    m.on_route = flags(route_exit)
    bev_on_route = flags(command)
    removed: set = set()
    if facts["closed_exit"]:
        # Closed from the junction on: the arm and the part of the box before it are not
        # drivable (the ego's straight path spans y in [-2.85, -0.65], a left turn's front
        # stays below x = xj + 3); the BEV is drawn from the stale map with the whole box.
        removed = arm_polygons[command] | {box}
        lo_x, hi_x, lo_y, hi_y = xj - g, xj + g, -g, g
        if command == LEFT:
            hi_y = 0.5
        elif command == RIGHT:
            lo_y = -3.5
        else:
            hi_x = xj + 4.0
        m.add_polygon(np.array([[lo_x, lo_y], [hi_x, lo_y], [hi_x, hi_y], [lo_x, hi_y]]),
                      MapLayer.INTERSECTION)  # fmt: skip
        bev_on_route.append(False)

    route = concat([fwd[0].path, conn[route_exit].path, exit_lanes[route_exit][0][0].path])
    s_ego = back
    light = LIGHT_NONE
    if has_light:
        light = LIGHT_RED if facts["red_light"] else LIGHT_GREEN
    semantics["traffic_light"] = light
    limit = np.full(route.s.shape, JUNCTION_LIMIT)
    # One start-speed distribution for every light state: the expert can stop before the
    # line (at ~2 m/s^2) whatever the light shows.
    v_max = min(JUNCTION_LIMIT, np.sqrt(2.0 * 2.0 * max(dist - 6.0, 1.0)))
    v0 = rng.uniform(0.6 * v_max, v_max)
    stop_s = float(route.project(np.array([[x_stop - 0.5, -0.5 * LANE_WIDTH]]))[0][0])
    agents: list[AgentSpec] = []
    lead = _lead(rng, route, s_ego, v0, JUNCTION_LIMIT, 0.35)
    if lead is not None:
        room = stop_s - 1.0 - lead.length / 2 - lead.s0
        # Only a lead that could stop at the line (decided on visible quantities alone).
        if room > lead.v0**2 / (2.0 * LEAD_STOP_DECEL):
            if facts["red_light"]:
                lead.t_brake, lead.decel = 0.0, lead.v0**2 / (2.0 * room)
            agents.append(lead)
    _follower(rng, agents, route, p=0.3)
    if onc_through is not None and rng.random() < 0.5:
        # Waiting to turn left, whatever the light.
        track = _extend(onc_through.path, 30.0, 0.0)
        agents.append(vehicle(rng, track, 30.0 - rng.uniform(3.0, 10.0), 0.0))
    if rng.random() < 0.5:
        s_on = onc[0].path.length - s_ego - rng.uniform(-10.0, 25.0)
        agents.append(vehicle(rng, onc[0].path, s_on, rng.uniform(5.0, 10.0)))
    cross_speed = sem.uniform(10.0, 15.0, size=2)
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
        stop_s if facts["red_light"] else None,
        semantics,
        facts,
        bev_on_route=bev_on_route,
        removed=set(removed),
        cross_paths=list(zip(cross_paths, cross_speed)) if facts["red_light"] else [],
        route_exit=route_exit,
        stop_distance=stop_s - s_ego,
    )


def _extend(path: Path, back: float, ahead: float) -> Path:
    """A connector with `back` metres of straight approach before it and `ahead` after it."""
    start = path.sample(np.array([0.0]))[0]
    end = path.sample(np.array([path.length]))[0]
    first = start - np.array([back * np.cos(start[2]), back * np.sin(start[2]), 0.0])
    parts = [straight(first, back), path]
    if ahead > 0:
        parts.append(straight(end, ahead))
    return concat(parts)


def sample_layout(
    rng: np.random.Generator,
    sem: np.random.Generator | None = None,
    overrides: dict | None = None,
    family: str | None = None,
) -> Layout:
    """One layout. rng: visible draws; sem: semantic draws (default: `rng`); overrides:
    FACTS name -> bool forced after drawing; family: draw a scene type the fact occurs in."""
    sem = rng if sem is None else sem
    overrides = overrides or {}
    if family is None:
        kind = SCENE_TYPES[int(rng.choice(len(SCENE_TYPES), p=SCENE_WEIGHTS))]
    else:
        kinds = FACT_SCENE_TYPES[family]
        kind = kinds[int(rng.integers(len(kinds)))]
    if kind == "junction":
        return junction_scene(rng, sem, overrides, family)
    if kind == "merge":
        return merge_scene(rng)
    return road_scene(rng, kind, sem, overrides, family)
