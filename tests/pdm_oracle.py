"""A slow, readable NAVSIM v1.1 PDM score in numpy + shapely, one candidate at a time.

Written from NAVSIM v1.1's documented behaviour without looking at the JAX code's
structure: explicit Python loops over time steps and agents, shapely predicates for all
geometry (as NAVSIM itself does), scipy's `savgol_filter` called directly for comfort,
`np.linalg.pinv` for the profile fits. Used by the tests as an independent reference on
random scenes and by the benchmark as the CPU baseline. Also holds `fixture_scenes`, the
conversion of the fixture's ragged polygons into padded `PDMScene` arrays.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.signal import savgol_filter
from shapely.geometry import LineString, Point, Polygon

DT = 0.1
WHEELBASE = 3.089
HALF_LENGTH, HALF_WIDTH, AXLE_TO_CENTER = 2.588, 1.1485, 1.461
DRIVABLE = (17, 1, 5, 15)
LANES = (0, 11)
INTERSECTION = 1
AGENT_TYPES = (0, 1, 2)


# --------------------------------------------------------------------------- simulation
def principal(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def interpolate(state0: np.ndarray, rel: np.ndarray) -> np.ndarray:
    """41 proposal states on the ideal grid (0.5 s knots, 0.1 s queries)."""
    x0, y0, h0 = state0[:3]
    c, s = math.cos(h0), math.sin(h0)
    knots = np.zeros((9, 11))
    knots[0] = state0
    for k in range(8):
        rx, ry, rh = rel[k]
        knots[k + 1, 0] = x0 + c * rx - s * ry
        knots[k + 1, 1] = y0 + s * rx + c * ry
        knots[k + 1, 2] = math.atan2(math.sin(h0 + rh), math.cos(h0 + rh))
    t_knot = np.arange(9) * 0.5
    t_query = np.arange(41) * 0.1
    out = np.zeros((41, 11))
    for col in (0, 1, 3, 4, 5, 6, 7):
        out[:, col] = np.interp(t_query, t_knot, knots[:, col])
    out[:, 2] = principal(np.interp(t_query, t_knot, np.unwrap(knots[:, 2])))
    return out


def fit_profiles(proposal: np.ndarray):
    """Velocity (NAVSIM's ridge regulariser) and curvature least-squares profiles."""
    n = 40
    pos, h = proposal[:, :2], proposal[:, 2]
    disp = np.diff(pos, axis=0)
    dh = principal(np.diff(h))
    tri = np.zeros((n, n))
    for i in range(n):
        tri[i, 0] = 1.0
        tri[i, 1 : i + 1] = DT
    A = np.zeros((2 * n, n))
    y = np.zeros(2 * n)
    for i in range(n):
        A[2 * i] = DT * math.cos(h[i]) * tri[i]
        A[2 * i + 1] = DT * math.sin(h[i]) * tri[i]
        y[2 * i], y[2 * i + 1] = disp[i]
    R = np.zeros((n - 2, n))
    for r in range(n - 2):
        R[r, 1 + r] = -1.0
    R[n - 3, n - 1] = 1.0
    x = np.linalg.pinv(A.T @ A + 1e-4 * R.T @ R) @ A.T @ y
    v = tri @ x
    Ak = (v * DT)[:, None] * tri
    Q = 1e-2 * np.eye(n)
    Q[0, 0] = 1e-10
    k = tri @ (np.linalg.pinv(Ak.T @ Ak + Q) @ Ak.T @ dh)
    return v, k


def track(state0: np.ndarray, proposal: np.ndarray) -> np.ndarray:
    """LQR + lagged bicycle, 40 Euler steps."""
    v_prof, k_prof = fit_profiles(proposal)
    states = np.zeros((41, 11))
    states[0] = state0
    Q = np.diag([1.0, 10.0, 0.0])
    for i in range(40):
        s = states[i]
        x, y, h, v, a_log, steer = s[0], s[1], s[2], s[3], s[5], s[7]
        xr, yr, hr = proposal[i, :3]
        e_lat = -(x - xr) * math.sin(hr) + (y - yr) * math.cos(hr)
        e_h = math.atan2(math.sin(h - hr), math.cos(h - hr))
        k_star = min(i + 10, 39)
        v_ref = v_prof[k_star]
        kappa = [k_prof[min(i + j, 39)] for j in range(10)]
        if v_ref <= 0.2 and v <= 0.2:
            accel, rate = -0.5 * (v - v_ref), 0.0
        else:
            accel = -10.0 * (v - v_ref) / 11.0
            Acomp, Bcomp, g = np.eye(3), np.zeros(3), np.zeros(3)
            for j in range(10):
                vj = v + accel * DT * j
                M = np.array([[1, vj * DT, 0], [0, 1, vj * DT / WHEELBASE], [0, 0, 1]])
                Acomp = M @ Acomp
                Bcomp = M @ Bcomp + np.array([0, 0, DT])
                g = M @ g + np.array([0, -vj * kappa[j] * DT, 0])
            eps = Acomp @ np.array([e_lat, e_h, steer]) + g
            eps[1] = math.atan2(math.sin(eps[1]), math.cos(eps[1]))
            eps[2] = math.atan2(math.sin(eps[2]), math.cos(eps[2]))
            rate = -(Bcomp @ Q @ eps) / (Bcomp @ Q @ Bcomp + 1.0)
        a_new = a_log + DT / (DT + 0.2) * (accel - a_log)
        rate_applied = DT / (DT + 0.05) * rate
        nxt = np.zeros(11)
        nxt[0] = x + DT * v * math.cos(h)
        nxt[1] = y + DT * v * math.sin(h)
        nxt[2] = principal(h + DT * v * math.tan(steer) / WHEELBASE)
        nxt[3] = v + DT * a_new
        nxt[5] = a_new
        nxt[7] = np.clip(steer + DT * rate_applied, -np.pi / 3, np.pi / 3)
        nxt[8] = rate_applied
        nxt[9] = nxt[3] * math.tan(nxt[7]) / WHEELBASE
        nxt[10] = (nxt[9] - s[9]) / DT
        states[i + 1] = nxt
    return states


# --------------------------------------------------------------------------- comfort
def comfortable(states: np.ndarray) -> float:
    ax, ay = states[:, 5], states[:, 6]
    r = lambda z: np.round(z, 8)  # noqa: E731
    lon = r(savgol_filter(ax, 41, 2, mode="interp"))
    lat = r(savgol_filter(ay, 41, 2, mode="interp"))

    def jerk(sig):
        smooth = r(savgol_filter(sig, 8, 2, mode="interp"))
        return r(savgol_filter(smooth, 41, 2, deriv=1, delta=DT, mode="interp"))

    h = states[:, 2].copy()
    h[1:] -= 2 * np.pi * np.cumsum(np.round(np.diff(states[:, 2]) / (2 * np.pi)))
    yaw_rate = r(savgol_filter(h, 5, 2, deriv=1, delta=DT, mode="interp"))
    yaw_acc = r(savgol_filter(h, 5, 3, deriv=2, delta=DT, mode="interp"))
    ok = np.all((lon > -4.05) & (lon < 2.40)) and np.all(np.abs(lat) < 4.89)
    ok = ok and np.all(np.abs(jerk(np.hypot(ax, ay))) < 8.37)
    ok = ok and np.all(np.abs(jerk(ax)) < 4.13)
    ok = ok and np.all(np.abs(yaw_acc) < 1.93) and np.all(np.abs(yaw_rate) < 0.95)
    return float(ok)


# --------------------------------------------------------------------------- scorer
def rect(cx, cy, h, half_l, half_w) -> np.ndarray:
    c, s = math.cos(h), math.sin(h)
    local = [(half_l, half_w), (-half_l, half_w), (-half_l, -half_w), (half_l, -half_w)]
    return np.array([(cx + c * f - s * lft, cy + s * f + c * lft) for f, lft in local])


def ego_corners(state) -> np.ndarray:
    x, y, h = state[:3]
    return rect(x + AXLE_TO_CENTER * math.cos(h), y + AXLE_TO_CENTER * math.sin(h), h,
                HALF_LENGTH, HALF_WIDTH)  # fmt: skip


def angle_deg(state, point) -> float:
    d = np.asarray(point) - state[:2]
    u = d / np.linalg.norm(d)
    return math.degrees(math.acos(np.clip(math.cos(state[2]) * u[0] + math.sin(state[2]) * u[1],
                                          -1.0, 1.0)))  # fmt: skip


def score_proposal(scene: dict, states: np.ndarray) -> dict:
    """Per-proposal sub-scores of one scene; `scene` holds numpy arrays of one PDMScene."""
    polys = []
    for verts, mask, layer, on_route in zip(
        scene["polygon_vertices"], scene["polygon_vertex_mask"], scene["polygon_layer"],
        scene["polygon_on_route"],
    ):  # fmt: skip
        if layer >= 0:
            polys.append((Polygon(verts[mask]), int(layer), bool(on_route)))
    agents = []
    for a in range(len(scene["agent_type"])):
        if scene["agent_type"][a] < 0:
            continue
        present = scene["agent_present"][a]
        first = int(np.argmax(present))
        agents.append(
            dict(
                idx=a,
                box=scene["agent_box"][a],
                present=present,
                type=int(scene["agent_type"][a]),
                stopped=(not scene["agent_is_dynamic"][a])
                or np.hypot(*scene["agent_velocity"][a, first]) <= 0.05,
            )
        )

    def agent_poly(ag, t):
        x, y, h, length, width = ag["box"][t]
        return Polygon(rect(x, y, h, length / 2, width / 2))

    n = 41
    multi, offroad, oncoming, in_inter = [], [], [], []
    for t in range(n):
        corners = [Point(*c) for c in ego_corners(states[t])]
        h = states[t, 2]
        centre = Point(states[t, 0] + AXLE_TO_CENTER * math.cos(h),
                       states[t, 1] + AXLE_TO_CENTER * math.sin(h))  # fmt: skip
        rear = Point(states[t, 0], states[t, 1])
        offroad.append(
            any(not any(p.contains(c) for p, lay, _ in polys if lay in DRIVABLE) for c in corners)
        )
        lanes = [p for p, lay, _ in polys if lay in LANES]
        touched = sum(any(p.contains(c) for c in corners) for p in lanes)
        holds_all = any(all(p.contains(c) for c in corners) for p in lanes)
        multi.append(touched > 1 and not holds_all)
        oncoming.append(not any(p.contains(centre) for p, lay, r in polys if lay in LANES and r))
        in_inter.append(any(p.contains(rear) for p, lay, _ in polys if lay == INTERSECTION))

    # NC
    nc, ignored = 1.0, set()
    for t in range(n):
        ego = Polygon(ego_corners(states[t]))
        corners = ego_corners(states[t])
        for ag in agents:
            if not ag["present"][t] or ag["idx"] in ignored:
                continue
            other = agent_poly(ag, t)
            if not ego.intersects(other):
                continue
            if np.hypot(states[t, 3], states[t, 4]) <= 0.05:
                kind = "stopped_ego"
            elif ag["stopped"]:
                kind = "stopped_track"
            elif angle_deg(states[t], ag["box"][t, :2]) > 150:
                kind = "rear"
            elif LineString([corners[0], corners[3]]).intersects(other):
                kind = "front"
            else:
                kind = "lateral"
            if kind in ("stopped_track", "front") or (
                kind == "lateral" and (multi[t] or offroad[t])
            ):
                nc = min(nc, 0.0 if ag["type"] in AGENT_TYPES else 0.5)
            else:
                ignored.add(ag["idx"])

    # TTC
    ttc, ttc_ignored = 1.0, set()
    for t in range(n):
        speed = np.hypot(states[t, 3], states[t, 4])
        for f in (0, 3, 6, 9):
            shift = speed * np.array([math.cos(states[t, 2]), math.sin(states[t, 2])]) * DT * f
            ego = Polygon(ego_corners(states[t]) + shift)
            for ag in agents:
                if not ag["present"][t + f] or ag["idx"] in ttc_ignored or speed < 5e-3:
                    continue
                if not ego.intersects(agent_poly(ag, t + f)):
                    continue
                ang = angle_deg(states[t], ag["box"][t + f, :2])
                risky = multi[t] or offroad[t] or in_inter[t]
                if ang < 30 or (risky and not ang > 150):
                    ttc = 0.0
                else:
                    ttc_ignored.add(ag["idx"])

    # DDC
    h = states[:, 2]
    centres = states[:, :2] + AXLE_TO_CENTER * np.stack([np.cos(h), np.sin(h)], -1)
    step = np.zeros(n)
    for t in range(1, n):
        if oncoming[t]:
            step[t] = np.linalg.norm(centres[t] - centres[t - 1])
    worst = max(step[max(0, t - 10) : t + 1].sum() for t in range(n))
    ddc = 1.0 if worst < 2 else (0.5 if worst < 6 else 0.0)

    line = LineString(scene["centerline"][scene["centerline_mask"], :2])
    progress = max(0.0, line.project(Point(*centres[-1])) - line.project(Point(*centres[0])))
    return dict(
        nc=nc,
        dac=0.0 if any(offroad) else 1.0,
        ddc=ddc,
        ttc=ttc,
        comfort=comfortable(states),
        progress_raw=progress,
    )


def pdm_score_one(scene: dict, candidate: np.ndarray) -> dict:
    """NAVSIM's pair scoring: the reference (index 0) and one candidate (index 1)."""
    init = scene["initial_state"]
    if not np.all(np.isfinite(candidate)):
        zero = dict(nc=0.0, dac=0.0, ddc=0.0, ttc=0.0, comfort=0.0, progress_raw=0.0)
        return dict(zero, ep=0.0, pdms=0.0)
    ref = score_proposal(scene, track(init, interpolate(init, scene["reference_poses"])))
    cand = score_proposal(scene, track(init, interpolate(init, candidate)))
    w = [p["progress_raw"] * p["nc"] * p["dac"] for p in (ref, cand)]
    if max(w) > 5.0:
        ep = w[1] / max(w)
    else:
        ep = 0.0 if cand["nc"] * cand["dac"] == 0 else 1.0
    pdms = cand["nc"] * cand["dac"] * (5 * ep + 5 * cand["ttc"] + 2 * cand["comfort"]) / 12
    return dict(cand, ep=ep, pdms=pdms)


# --------------------------------------------------------------------------- fixtures
def fixture_scenes(d: dict) -> dict:
    """scorer_scenes.npz (ragged polygons, concatenated centerlines) -> padded PDMScene fields.

    Padding vertices repeat vertex 0 and padding centerline points the last point, both
    masked out; reference_poses = proposal 0 (the PDM-Closed stand-in).
    """
    n_scenes = len(d["scene_name"])
    offsets, owner = d["map_poly_offsets"], d["map_poly_scene"]
    n_poly = np.bincount(owner, minlength=n_scenes).max()
    n_vert = np.diff(offsets).max()
    verts = np.zeros((n_scenes, n_poly, n_vert, 2))
    vmask = np.zeros((n_scenes, n_poly, n_vert), bool)
    layer = -np.ones((n_scenes, n_poly), np.int32)
    on_route = np.zeros((n_scenes, n_poly), bool)
    fill = np.zeros(n_scenes, int)
    for k, s in enumerate(owner):
        j = fill[s]
        fill[s] += 1
        v = d["map_poly_vertices"][offsets[k] : offsets[k + 1]]
        verts[s, j], verts[s, j, : len(v)] = v[0], v
        vmask[s, j, : len(v)] = True
        layer[s, j] = d["map_poly_layer"][k]
        on_route[s, j] = d["map_poly_on_route"][k]
    c_off = d["centerline_offsets"]
    n_c = np.diff(c_off).max()
    line = np.zeros((n_scenes, n_c, 3))
    cmask = np.zeros((n_scenes, n_c), bool)
    for s in range(n_scenes):
        c = d["centerline"][c_off[s] : c_off[s + 1]]
        line[s], line[s, : len(c)] = c[-1], c
        cmask[s, : len(c)] = True
    return dict(
        initial_state=d["initial_state"],
        polygon_vertices=verts,
        polygon_vertex_mask=vmask,
        polygon_layer=layer,
        polygon_on_route=on_route,
        centerline=line,
        centerline_mask=cmask,
        agent_box=d["agent_box"],
        agent_velocity=d["agent_velocity"],
        agent_present=d["agent_present"],
        agent_type=d["agent_type"],
        agent_is_dynamic=d["agent_is_dynamic_class"],
        reference_poses=d["relative_poses"][:, 0],
    )


def navsim_times_us(t0_us: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """NAVSIM's knot / query times [us]: through float seconds with int() truncation.

    Knot 0 is the current state's own timestamp; knot k > 0 is int((t0_s + 0.5 k) 1e6) and
    query j is int((t0_s + 0.1 j) 1e6) clipped to the knot range, with t0_s = t0_us 1e-6.
    """
    t0_s = np.asarray(t0_us) * 1e-6
    knots = np.array([[int((t + 0.5 * k) * 1e6) for k in range(9)] for t in t0_s], np.int64)
    knots[:, 0] = t0_us
    queries = np.array([[int((t + 0.1 * j) * 1e6) for j in range(41)] for t in t0_s], np.int64)
    return knots, np.clip(queries, knots[:, :1], knots[:, -1:])


__all__ = ["pdm_score_one", "score_proposal", "track", "interpolate", "fixture_scenes"]


# --------------------------------------------------------------------------- random scenes
LANE_W = 3.5


def _path(kappa: float, s: np.ndarray, d: np.ndarray | float = 0.0) -> np.ndarray:
    """Pose (x, y, heading) at arc length s and lateral offset d of a constant-curvature path
    through the origin with heading 0."""
    if abs(kappa) < 1e-9:
        x, y, h = s, np.zeros_like(s), np.zeros_like(s)
    else:
        x, y, h = np.sin(kappa * s) / kappa, (1 - np.cos(kappa * s)) / kappa, kappa * s
    return np.stack([x - d * np.sin(h), y + d * np.cos(h), h], -1)


def _strip(kappa, s0, s1, d_right, d_left, n=16) -> np.ndarray:
    s = np.linspace(s0, s1, n)
    left = _path(kappa, s, d_left)[:, :2]
    right = _path(kappa, s, d_right)[::-1, :2]
    return np.concatenate([left, right], 0)  # ring: left edge forward, right edge back


def random_scene(rng: np.random.Generator, n_agents: int = 6, global_frame: bool = True):
    """A random road scene as PDMScene fields (numpy, one scene).

    Layout in the design frame (ego rear axle at the origin, heading +x): a straight or
    constant-curvature road with an ego lane and a right lane (on route) and an oncoming lane,
    split into a LANE block and a LANE_CONNECTOR block, optional INTERSECTION and CARPARK_AREA
    polygons; agents of every type moving at constant velocity, some appearing late or
    vanishing. `global_frame` then moves everything by a random rigid transform.
    """
    kappa = 0.0 if rng.random() < 0.4 else rng.uniform(-1 / 50, 1 / 50)
    road_d = rng.uniform(-0.6, 0.6)  # lateral position of the ego-lane centre
    split = rng.uniform(20, 70)

    def strip(s0, s1, d_right, d_left, n=16):
        return _strip(kappa, s0, s1, d_right + road_d, d_left + road_d, n)

    def road_pose(s, d):
        return _path(kappa, s, d + road_d)

    w = LANE_W
    polys = []  # (vertices, layer, on_route)
    for s0, s1, lane_layer in ((-30.0, split, 0), (split, 150.0, 11)):
        polys.append((strip(s0, s1, -1.5 * w, 0.5 * w), 17, False))
        polys.append((strip(s0, s1, 0.5 * w, 1.5 * w), 17, False))
        polys.append((strip(s0, s1, -0.5 * w, 0.5 * w), lane_layer, True))
        polys.append((strip(s0, s1, -1.5 * w, -0.5 * w), lane_layer, True))
        polys.append((strip(s0, s1, 0.5 * w, 1.5 * w), lane_layer, False))
    if rng.random() < 0.3:
        s_i = rng.uniform(-5, 40)
        polys.append((strip(s_i, s_i + 15, -1.5 * w, 1.5 * w, 4), 1, False))
    if rng.random() < 0.3:
        s_c = rng.uniform(-10, 40)
        polys.append((strip(s_c, s_c + 30, -4.5 * w, -1.5 * w, 6), 15, False))
    n_vert = 32
    n_poly = 12
    verts = np.zeros((n_poly, n_vert, 2))
    vmask = np.zeros((n_poly, n_vert), bool)
    layer = -np.ones(n_poly, np.int32)
    on_route = np.zeros(n_poly, bool)
    for p, (v, lay, r) in enumerate(polys):
        verts[p], verts[p, : len(v)] = v[0], v
        vmask[p, : len(v)], layer[p], on_route[p] = True, lay, r
    centerline = road_pose(np.linspace(-30, 150, 181), 0.0)

    v0 = 0.0 if rng.random() < 0.1 else rng.uniform(0.5, 15.0)
    init = np.zeros(11)
    init[3], init[5], init[6] = v0, rng.uniform(-1.0, 1.0), rng.uniform(-0.3, 0.3)

    t_obs = 0.1 * np.arange(51)
    box = np.zeros((n_agents, 51, 5))
    vel = np.zeros((n_agents, 51, 2))
    present = np.zeros((n_agents, 51), bool)
    types = -np.ones(n_agents, np.int32)
    dynamic = np.zeros(n_agents, bool)
    for a in range(int(rng.integers(0, n_agents + 1))):
        kind = rng.choice(7, p=[0.55, 0.12, 0.08, 0.07, 0.07, 0.05, 0.06])
        types[a], dynamic[a] = kind, kind in AGENT_TYPES
        lane = rng.choice([-1.0, 0.0, 1.0])
        s0 = rng.uniform(-20.0, 60.0)
        start = road_pose(np.array([s0]), lane * LANE_W + rng.uniform(-0.8, 0.8))[0]
        if kind == 0:
            speed, size = (0.0 if rng.random() < 0.2 else rng.uniform(0, 15)), (4.6, 1.9)
        elif kind == 1:
            speed, size = rng.uniform(0, 2), (0.6, 0.6)
        elif kind == 2:
            speed, size = rng.uniform(0, 6), (1.8, 0.6)
        else:
            speed, size = 0.0, tuple(rng.uniform(0.4, 1.6, 2))
        heading = start[2] + (np.pi if lane > 0 else 0.0) + rng.uniform(-0.3, 0.3)
        if kind == 1:
            heading = start[2] + rng.choice([-1, 1]) * np.pi / 2
        direction = np.array([np.cos(heading), np.sin(heading)])
        box[a, :, :2] = start[:2] + speed * t_obs[:, None] * direction
        box[a, :, 2], box[a, :, 3], box[a, :, 4] = heading, size[0], size[1]
        vel[a] = speed * direction
        first = int(rng.integers(1, 15)) if rng.random() < 0.25 else 0
        last = int(rng.integers(30, 51)) if rng.random() < 0.2 else 51
        present[a, first:last] = True

    t = 0.5 * np.arange(1, 9)
    v_ref = max(0.0, v0 + rng.uniform(-2, 2))
    reference = road_pose(v_ref * t, np.zeros(8))
    scene = dict(
        initial_state=init,
        polygon_vertices=verts,
        polygon_vertex_mask=vmask,
        polygon_layer=layer,
        polygon_on_route=on_route,
        centerline=centerline,
        centerline_mask=np.ones(len(centerline), bool),
        agent_box=box,
        agent_velocity=vel,
        agent_present=present,
        agent_type=types,
        agent_is_dynamic=dynamic,
        reference_poses=reference,
    )
    scene["_kappa"], scene["_road_d"] = kappa, road_d
    if global_frame:
        scene = _to_global(scene, rng)
    return scene


def _to_global(scene: dict, rng: np.random.Generator) -> dict:
    theta = rng.uniform(-np.pi, np.pi)
    offset = rng.uniform(-2000, 2000, 2)
    c, s = np.cos(theta), np.sin(theta)
    rot = np.array([[c, -s], [s, c]])
    out = dict(scene)
    out["polygon_vertices"] = scene["polygon_vertices"] @ rot.T + offset
    cl = scene["centerline"].copy()
    cl[:, :2] = cl[:, :2] @ rot.T + offset
    cl[:, 2] = principal(cl[:, 2] + theta)
    out["centerline"] = cl
    box = scene["agent_box"].copy()
    box[..., :2] = box[..., :2] @ rot.T + offset
    box[..., 2] = principal(box[..., 2] + theta)
    out["agent_box"] = box
    out["agent_velocity"] = scene["agent_velocity"] @ rot.T
    init = scene["initial_state"].copy()
    init[:2], init[2] = offset, principal(theta)
    out["initial_state"] = init
    return out


def random_candidates(rng: np.random.Generator, scene: dict, k: int) -> np.ndarray:
    """k candidate trajectories (k, 8, 3) in the ego frame: lane keeping at random speeds,
    lane changes, drifts off the road, swerves, standing still and reversing."""
    kappa, road_d = scene["_kappa"], scene["_road_d"]
    v0 = scene["initial_state"][3]
    t = 0.5 * np.arange(1, 9)
    out = np.zeros((k, 8, 3))
    for i in range(k):
        family = rng.choice(6, p=[0.35, 0.2, 0.15, 0.15, 0.1, 0.05])
        accel = rng.uniform(-4.0, 2.5)
        s = np.maximum(v0 * t + 0.5 * accel * t**2, 0.0) if family != 5 else -rng.uniform(0, 2) * t
        shift = 0.0
        if family == 1:
            shift = rng.choice([-1, 1]) * LANE_W * np.clip(t / rng.uniform(2, 4), 0, 1)
        elif family == 2:
            shift = rng.choice([-1, 1]) * rng.uniform(4, 9) * (t / 4.0) ** 2
        elif family == 3:
            shift = rng.uniform(-3, 3) * np.sin(np.pi * t / 4.0)
        pose = _path(kappa, s, shift + road_d)
        dshift = np.gradient(np.broadcast_to(shift, t.shape), t)
        ds = np.maximum(np.gradient(s, t), 0.5)
        pose[:, 2] = principal(pose[:, 2] + np.arctan2(dshift, ds))
        if family == 4:
            pose = np.zeros((8, 3))
        out[i] = pose
    return out


def stack_scenes(scenes: list[dict]) -> dict:
    """Stack one-scene dicts (PDMScene fields only) along a new leading axis."""
    keys = [k for k in scenes[0] if not k.startswith("_")]
    return {k: np.stack([s[k] for s in scenes]) for k in keys}
