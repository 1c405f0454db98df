"""Ego motion in the synthetic world: IDM speed profiles along lateral-offset paths.

Both the expert and the PDM-Closed-style reference are rows of one vectorised IDM rollout
(0.1 s steps, 5 s) along the route centreline, each row with its own lateral offset profile
d(s) and target speed. Per row and step, the leader is the nearest agent ahead whose track
lies inside the row's corridor, or a stop line (red light):

    s* = s0 + v T + v (v - v_lead) / (2 sqrt(a_max b)),
    a  = a_max (1 - (v / v_des(s))^4 - (s* / gap)^2),

clipped to [-A_BRAKE, a_max] and rate-limited by JERK_MAX; above v_des the free-road term
is at most -OVER_GAIN (v - v_des), so the car keeps to a lower limit it enters. v_des(s) is
the row's target capped by a braking envelope of the speed limit and the path curvature
(v <= sqrt(A_LAT / kappa), v <= YAW_RATE / kappa), so the car slows before a curve or a
construction zone rather than in it.

The expert is made exactly reachable by the Chain's integrator: its 0.5 s controls are
a = dv / dt and omega = dheading / dt of the path samples, integrated by the same trapezoidal
step as `cfjax.kinematics.rollout_unicycle`.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from matplotlib.path import Path as MplPath

from cfjax.kinematics.geometry import EGO_LENGTH, EGO_REAR_AXLE_TO_CENTER, EGO_WIDTH
from cfjax.world.paths import Path, smoothstep5, wrap

DT = 0.1  # s, planning step
N_STEPS = 50  # 5 s
EGO_FRONT = EGO_REAR_AXLE_TO_CENTER + EGO_LENGTH / 2  # rear axle -> front bumper [m]

# IDM and comfort constants.
A_MAX = 1.5  # m/s^2
B_COMF = 2.0  # m/s^2
A_BRAKE = 4.0  # m/s^2, hardest braking (NAVSIM comfort bound -4.05)
JERK_MAX = 3.0  # m/s^3 (NAVSIM longitudinal-jerk bound 4.13)
HEADWAY = 1.2  # s
MIN_GAP = 2.5  # m
A_LAT = 2.5  # m/s^2, lateral acceleration for the curvature speed cap
YAW_RATE = 0.7  # rad/s, yaw-rate cap (NAVSIM comfort bound 0.95)
OVER_GAIN = 2.0  # 1/s, speed-error gain above the desired speed
B_ENVELOPE = 1.5  # m/s^2, braking the speed envelope plans with (below B_COMF: slack for IDM)
CORRIDOR_MARGIN = 0.4  # m

# Feasibility limits that every expert trajectory obeys (checked by the generator and tests).
ACCEL_LIMITS = (-4.05, 2.4)  # m/s^2
YAW_RATE_LIMIT = 0.95  # rad/s


@dataclasses.dataclass
class Tracks:
    """Agents projected on the route: s, lateral (A, T) [m], speed along the route (A, T)."""

    s: np.ndarray
    lateral: np.ndarray
    v_along: np.ndarray
    half_length: np.ndarray
    half_width: np.ndarray
    present: np.ndarray


def project_tracks(route: Path, box: np.ndarray, vel: np.ndarray, present: np.ndarray) -> Tracks:
    """Project agent boxes (A, T, 5) and velocities (A, T, 2) on the route (on a 2 m copy of
    it, which is accurate to a few cm for the radii in this world)."""
    s, lat = coarse(route).project(box[..., :2])
    heading = np.interp(s, route.s, np.unwrap(route.heading))
    v_along = vel[..., 0] * np.cos(heading) + vel[..., 1] * np.sin(heading)
    return Tracks(s, lat, v_along, box[:, 0, 3] / 2, box[:, 0, 4] / 2, present)


def coarse(route: Path, step: int = 4) -> Path:
    """Every `step`-th point of a path (keeps the last), for fast projections."""
    idx = np.unique(np.concatenate([np.arange(0, len(route.s), step), [len(route.s) - 1]]))
    return Path(route.points[idx], route.heading[idx], route.s[idx])


def speed_envelope(
    route: Path, offset: np.ndarray, limit: np.ndarray, b: float = B_ENVELOPE
) -> np.ndarray:
    """Highest speed (N,) at each route point from which every later cap can be met by braking
    at `b`: v_env(s)^2 = min_{s' >= s} (v_cap(s')^2 + 2 b (s' - s))."""
    path = route.offset(offset)
    dh = np.gradient(np.unwrap(path.heading))
    kappa = np.abs(dh) / np.maximum(np.gradient(path.s), 1e-6)
    kappa = np.convolve(kappa, np.ones(5) / 5, mode="same")
    cap = np.minimum(limit, np.sqrt(A_LAT / np.maximum(kappa, 1e-6)))
    cap = np.minimum(cap, YAW_RATE / np.maximum(kappa, 1e-6))
    key = cap**2 + 2 * b * route.s
    env2 = np.minimum.accumulate(key[::-1])[::-1] - 2 * b * route.s
    return np.sqrt(np.maximum(env2, 0.0))


def idm_rollout(
    route: Path,
    offsets: np.ndarray,
    targets: np.ndarray,
    envelopes: np.ndarray,
    tracks: Tracks,
    v0: float,
    a0: float,
    s_ego: float,
    stop_s: float | None,
) -> tuple[np.ndarray, np.ndarray]:
    """IDM along R rows. offsets, envelopes (R, N) on the route grid, targets (R,) [m/s].

    Returns route arc length s (R, 51) and speed v (R, 51) at t = 0 .. 5 s.
    """
    n_rows = offsets.shape[0]
    n_agents, n_t = tracks.s.shape
    # Each row's lateral offset at every agent position: (R, A, T).
    d_at_agents = np.stack([np.interp(tracks.s, route.s, offsets[r]) for r in range(n_rows)])
    in_corridor = (
        np.abs(tracks.lateral[None] - d_at_agents)
        < tracks.half_width[None, :, None] + EGO_WIDTH / 2 + CORRIDOR_MARGIN
    ) & tracks.present[None]
    # Obstacles as columns: agents, then the stop line (if any), then free road (keeps argmin
    # defined); `front` is where the obstacle's rear meets the ego's front bumper.
    pos = [tracks.s]
    front = [tracks.s - tracks.half_length[:, None] - EGO_FRONT]
    speed = [np.maximum(tracks.v_along, 0.0)]
    corr = [in_corridor]
    extra = [np.inf] if stop_s is None else [stop_s, np.inf]
    for value in extra:
        pos.append(np.full((1, n_t), value - 1.0))
        front.append(np.full((1, n_t), value - EGO_FRONT))
        speed.append(np.zeros((1, n_t)))
        corr.append(np.ones((n_rows, 1, n_t), bool))
    pos, front, speed = (np.concatenate(x, 0) for x in (pos, front, speed))
    corr = np.concatenate(corr, 1)
    rows = np.arange(n_rows)
    ds = route.s[1] - route.s[0]  # uniform grid (see `Path.slice`)
    n_grid = len(route.s)

    s = np.full(n_rows, s_ego)
    v = np.full(n_rows, max(v0, 0.0))
    a = np.full(n_rows, a0)
    out_s, out_v = np.empty((n_rows, N_STEPS + 1)), np.empty((n_rows, N_STEPS + 1))
    out_s[:, 0], out_v[:, 0] = s, v
    sqrt_ab = 2.0 * np.sqrt(A_MAX * B_COMF)
    for k in range(N_STEPS):
        ahead = corr[:, :, k] & (pos[None, :, k] > s[:, None] - 0.5)
        gap = np.where(ahead, front[None, :, k] - s[:, None], np.inf)
        lead = np.argmin(gap, -1)
        lead_gap = gap[rows, lead]
        lead_v = speed[lead, k]
        u = np.minimum(np.maximum(s / ds, 0.0), n_grid - 1.001)
        i = u.astype(int)
        w = u - i
        v_des = np.minimum(targets, envelopes[rows, i] * (1 - w) + envelopes[rows, i + 1] * w)
        s_star = np.maximum(MIN_GAP + v * HEADWAY + v * (v - lead_v) / sqrt_ab, 0.0)
        interact = (s_star / np.maximum(lead_gap, 0.1)) ** 2
        free = 1.0 - (v / np.maximum(v_des, 0.1)) ** 4
        free = np.where(v > v_des, np.minimum(free, -OVER_GAIN * (v - v_des) / A_MAX), free)
        a_idm = np.minimum(np.maximum(A_MAX * (free - interact), -A_BRAKE), A_MAX)
        a = a + np.minimum(np.maximum(a_idm - a, -JERK_MAX * DT), JERK_MAX * DT)
        v_next = np.maximum(v + a * DT, 0.0)
        a = np.where(v_next <= 0.0, np.maximum(a, 0.0), a)
        s = s + 0.5 * (v + v_next) * DT
        v = v_next
        out_s[:, k + 1], out_v[:, k + 1] = s, v
    return out_s, out_v


def row_poses(
    route: Path, offset: np.ndarray, s: np.ndarray, v: np.ndarray, cache: dict | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Poses (T, 3) and speeds (T,) of one row sampled at route arc lengths `s` (T,).

    The row's path is the route shifted by `offset` (N,); its own arc length s' maps from the
    route's, and speeds scale by ds'/ds.
    """
    key = float(offset[0]) if cache is not None and np.all(offset == offset[0]) else None
    if key is not None and key in cache:
        path, ratio = cache[key]
    else:
        path = route.offset(offset)
        ratio = np.gradient(path.s) / np.maximum(np.gradient(route.s), 1e-9)
        if key is not None:
            cache[key] = (path, ratio)
    s_own = np.interp(s, route.s, path.s)
    stretch = np.interp(s, route.s, ratio)
    return path.sample(s_own), v * stretch


def unicycle_from_samples(poses: np.ndarray, speeds: np.ndarray, v0: float, dt: float = 0.5):
    """Exactly reachable version of pose samples (T, 3) with speeds (T,).

    Controls a_t = (v_t - v_{t-1}) / dt, omega_t = wrap(h_t - h_{t-1}) / dt, integrated with
    the Chain's trapezoidal step from (0, 0, 0) at speed v0. Returns (poses (T, 3), controls
    (T, 2)).
    """
    v_prev = np.concatenate([[v0], speeds[:-1]])
    h_prev = np.concatenate([[0.0], poses[:-1, 2]])
    controls = np.stack([(speeds - v_prev) / dt, wrap(poses[:, 2] - h_prev) / dt], -1)
    out = np.zeros_like(poses)
    x = y = h = 0.0
    vel = max(v0, 1e-4)
    for t in range(poses.shape[0]):
        v_next = max(vel + controls[t, 0] * dt, 0.0)
        h_next = float(wrap(h + controls[t, 1] * dt))
        x += 0.5 * (vel * np.cos(h) + v_next * np.cos(h_next)) * dt
        y += 0.5 * (vel * np.sin(h) + v_next * np.sin(h_next)) * dt
        h, vel = h_next, v_next
        out[t] = (x, y, h)
    return out, controls


def resample_poses(poses: np.ndarray, n_out: int) -> np.ndarray:
    """Linear resampling of (..., T, 3) poses at 0.5 s (knot 0 = origin) to n_out steps of
    0.1 s (heading unwrapped), as `cfjax.kinematics.resample_trajectory` (numpy)."""
    knots = np.concatenate([np.zeros(poses.shape[:-2] + (1, 3)), poses], -2)
    knots[..., 2] = np.unwrap(knots[..., 2], axis=-1)
    t_knot = 0.5 * np.arange(knots.shape[-2])
    t = DT * np.arange(n_out)
    lo = np.minimum((t // 0.5).astype(int), knots.shape[-2] - 2)
    w = ((t - t_knot[lo]) / 0.5)[:, None]
    out = knots[..., lo, :] * (1 - w) + knots[..., lo + 1, :] * w
    out[..., 2] = wrap(out[..., 2])
    return out


def long_target(poses10: np.ndarray) -> np.ndarray:
    """The release's 'long' target: a cubic spline (not-a-knot, scipy's default) through the
    10 poses at 0.5 .. 5 s (pose index i = 0 .. 9, heading as stored, not unwrapped),
    sampled at index x_k = k + (k + 1)(k + 2) / 36, k = 0 .. 7, i.e. t = 0.5 (x_k + 1) =
    0.528, 1.083, 1.667, 2.278, 2.917, 3.583, 4.278, 5.000 s."""
    from scipy.interpolate import CubicSpline

    k = np.arange(8)
    x = k + (k + 1) * (k + 2) / 36.0
    return CubicSpline(np.arange(10), poses10, axis=0)(x)


def box_corners(box: np.ndarray) -> np.ndarray:
    """(..., 5) (x, y, heading, length, width) box centres -> corners (..., 4, 2), order
    front-left, rear-left, rear-right, front-right."""
    c, s = np.cos(box[..., 2]), np.sin(box[..., 2])
    hl, hw = box[..., 3] / 2, box[..., 4] / 2
    fwd = np.stack([hl, -hl, -hl, hl], -1)
    left = np.stack([hw, hw, -hw, -hw], -1)
    x = box[..., 0, None] + c[..., None] * fwd - s[..., None] * left
    y = box[..., 1, None] + s[..., None] * fwd + c[..., None] * left
    return np.stack([x, y], -1)


def ego_boxes(poses: np.ndarray) -> np.ndarray:
    """Rear-axle poses (..., 3) -> ego box rows (..., 5)."""
    cx = poses[..., 0] + EGO_REAR_AXLE_TO_CENTER * np.cos(poses[..., 2])
    cy = poses[..., 1] + EGO_REAR_AXLE_TO_CENTER * np.sin(poses[..., 2])
    shape = poses.shape[:-1]
    return np.stack(
        [cx, cy, poses[..., 2], np.full(shape, EGO_LENGTH), np.full(shape, EGO_WIDTH)], -1
    )


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test for rectangles with corners a, b (..., 4, 2) (broadcast)."""
    a, b = np.broadcast_arrays(a, b)
    axes = np.stack([a[..., 0, :] - a[..., 1, :], a[..., 0, :] - a[..., 3, :]], -2)
    axes = np.concatenate(
        [axes, np.stack([b[..., 0, :] - b[..., 1, :], b[..., 0, :] - b[..., 3, :]], -2)], -2
    )
    pa = np.einsum("...kc,...jc->...kj", axes, a)  # (..., 4 axes, 4 corners)
    pb = np.einsum("...kc,...jc->...kj", axes, b)
    separated = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
    return ~np.any(separated, -1)


def at_fault_collisions(
    ego_poses: np.ndarray, ego_speed: np.ndarray, agent_box: np.ndarray, present: np.ndarray
) -> np.ndarray:
    """Rows (R,) whose ego boxes (R, T, 3 rear-axle poses) hit an agent box (A, T, 5) while
    moving (> 0.05 m/s) and not from behind (agent > 150 deg off the ego heading is ignored)."""
    eb = ego_boxes(ego_poses)
    rel = agent_box[None, :, :, :2] - ego_poses[:, None, :, :2]  # (R, A, T, 2)
    centre_gap = np.linalg.norm(agent_box[None, :, :, :2] - eb[:, None, :, :2], axis=-1)
    reach = 0.5 * (np.hypot(EGO_LENGTH, EGO_WIDTH) + np.hypot(agent_box[..., 3], agent_box[..., 4]))
    bearing = wrap(np.arctan2(rel[..., 1], rel[..., 0]) - ego_poses[:, None, :, 2])
    candidate = (
        (centre_gap <= reach[None])
        & present[None]
        & (np.abs(bearing) <= np.deg2rad(150))
        & (ego_speed[:, None, :] > 0.05)
    )
    r, a, t = np.nonzero(candidate)
    out = np.zeros(ego_poses.shape[0], bool)
    if r.size:
        hit = boxes_overlap(box_corners(eb[r, t]), box_corners(agent_box[a, t]))
        np.logical_or.at(out, r[hit], True)
    return out


def off_drivable(ego_poses: np.ndarray, drivable: list[np.ndarray]) -> np.ndarray:
    """Rows (R,) with any ego-box corner outside every drivable polygon."""
    corners = box_corners(ego_boxes(ego_poses))  # (R, T, 4, 2)
    pts = corners.reshape(-1, 2)
    inside = np.zeros(pts.shape[0], bool)
    lo, hi = pts.min(0), pts.max(0)
    for ring in drivable:
        rlo, rhi = ring.min(0), ring.max(0)
        if np.any(rhi < lo) or np.any(rlo > hi):
            continue
        inside |= MplPath(ring).contains_points(pts)
    return ~inside.reshape(corners.shape[:-1]).all(axis=(1, 2))


def progress(route: Path, poses: np.ndarray) -> np.ndarray:
    """Arc length gained along the route by the last pose of each row (R, T, 3)."""
    c = coarse(route)
    s_end, _ = c.project(poses[:, -1, :2])
    s_start, _ = c.project(np.zeros((1, 2)))
    return np.maximum(s_end - s_start[0], 0.0)


def lane_change_offset(route: Path, s_start: float, length: float, shift: float) -> np.ndarray:
    """Lateral offset profile (N,) moving `shift` metres over [s_start, s_start + length]."""
    return shift * smoothstep5((route.s - s_start) / length)


__all__ = [
    "Tracks",
    "project_tracks",
    "speed_envelope",
    "idm_rollout",
    "row_poses",
    "unicycle_from_samples",
    "resample_poses",
    "long_target",
    "box_corners",
    "ego_boxes",
    "boxes_overlap",
    "at_fault_collisions",
    "off_drivable",
    "progress",
    "lane_change_offset",
]
