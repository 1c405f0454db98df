"""Dense planar polylines for the synthetic world (numpy; the generator runs on CPU workers).

A `Path` is sampled every ~0.5 m: points (N, 2), heading (N,) [rad], arc length s (N,) [m].
Roads, lanes, routes and agent tracks are all paths; frames follow NAVSIM (x forward, y left,
heading counter-clockwise from +x).
"""

from __future__ import annotations

import dataclasses

import numpy as np

DS = 0.5  # m, sampling step of every generated path


def wrap(angle: np.ndarray) -> np.ndarray:
    """Wrap to (-pi, pi] (same convention as `cfjax.kinematics.wrap_angle`)."""
    return np.arctan2(np.sin(angle), np.cos(angle))


@dataclasses.dataclass(frozen=True)
class Path:
    """points (N, 2) [m], heading (N,) [rad], s (N,) cumulative arc length [m]."""

    points: np.ndarray
    heading: np.ndarray
    s: np.ndarray
    unwrapped: np.ndarray = dataclasses.field(init=False, repr=False, compare=False)

    def __post_init__(self):
        object.__setattr__(self, "unwrapped", np.unwrap(self.heading))

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def sample(self, s_query: np.ndarray) -> np.ndarray:
        """Poses (..., 3) at arc lengths `s_query` (clamped to the path; heading unwrapped)."""
        q = np.clip(np.asarray(s_query, np.float64), 0.0, self.length)
        x = np.interp(q, self.s, self.points[:, 0])
        y = np.interp(q, self.s, self.points[:, 1])
        h = wrap(np.interp(q, self.s, self.unwrapped))
        return np.stack([x, y, h], -1)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(s, lateral) of `points` (..., 2) on the nearest segment; lateral > 0 is left."""
        pts = np.asarray(points, np.float64)
        flat = pts.reshape(-1, 2)
        a = self.points[:-1]
        seg = self.points[1:] - a
        seg_len2 = np.maximum(np.sum(seg * seg, -1), 1e-12)
        rel = flat[:, None, :] - a[None]  # (M, N-1, 2)
        u = np.clip(np.sum(rel * seg[None], -1) / seg_len2[None], 0.0, 1.0)
        foot = a[None] + u[..., None] * seg[None]
        d2 = np.sum((flat[:, None, :] - foot) ** 2, -1)
        k = np.argmin(d2, -1)
        rows = np.arange(flat.shape[0])
        s = self.s[k] + u[rows, k] * np.sqrt(seg_len2[k])
        cross = seg[k, 0] * rel[rows, k, 1] - seg[k, 1] * rel[rows, k, 0]
        lateral = np.sign(cross) * np.sqrt(d2[rows, k])
        return s.reshape(pts.shape[:-1]), lateral.reshape(pts.shape[:-1])

    def offset(self, lateral: np.ndarray | float) -> Path:
        """The path shifted by `lateral` metres to the left (scalar or per point (N,))."""
        d = np.broadcast_to(np.asarray(lateral, np.float64), self.s.shape)
        normal = np.stack([-np.sin(self.heading), np.cos(self.heading)], -1)
        return from_points(self.points + d[:, None] * normal)

    def transform(self, origin: np.ndarray) -> Path:
        """Express the path in the frame of `origin` (x0, y0, h0)."""
        pts = to_local(np.concatenate([self.points, self.heading[:, None]], -1), origin)
        return Path(pts[:, :2], pts[:, 2], self.s)

    def reversed(self) -> Path:
        pts = self.points[::-1].copy()
        return Path(pts, wrap(self.heading[::-1] + np.pi), self.s[-1] - self.s[::-1])

    def slice(self, s0: float, s1: float) -> Path:
        """The part between arc lengths s0 < s1, resampled at `DS`."""
        n = max(int(np.ceil((s1 - s0) / DS)), 1) + 1
        poses = self.sample(np.linspace(s0, s1, n))
        return Path(poses[:, :2], poses[:, 2], np.linspace(0.0, s1 - s0, n))


def from_points(points: np.ndarray) -> Path:
    """Path through `points` (N, 2); heading from central differences."""
    pts = np.asarray(points, np.float64)
    d = np.gradient(pts, axis=0)
    heading = np.arctan2(d[:, 1], d[:, 0])
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=-1)
    return Path(pts, heading, np.concatenate([[0.0], np.cumsum(seg)]))


def from_curvature(
    start: np.ndarray, lengths: list[float], curvatures: list[float], ds: float = DS
) -> Path:
    """Integrate piecewise-constant curvature [1/m] from pose `start` (x, y, heading).

    heading(s) = h0 + int kappa ds; position by the midpoint heading of each step (exact for
    arcs up to O(ds^2 kappa^2)).
    """
    kappa = np.concatenate(
        [np.full(max(int(round(length / ds)), 1), k) for length, k in zip(lengths, curvatures)]
    )
    dh = kappa * ds
    heading = start[2] + np.concatenate([[0.0], np.cumsum(dh)])
    mid = heading[:-1] + 0.5 * dh
    steps = ds * np.stack([np.cos(mid), np.sin(mid)], -1)
    pts = start[:2] + np.concatenate([np.zeros((1, 2)), np.cumsum(steps, 0)], 0)
    return Path(pts, wrap(heading), ds * np.arange(len(heading), dtype=np.float64))


def concat(paths: list[Path]) -> Path:
    """Join paths end to start (the joints are assumed continuous); resampled at `DS`."""
    pts = np.concatenate([p.points if i == 0 else p.points[1:] for i, p in enumerate(paths)])
    joined = from_points(pts)
    n = max(int(np.ceil(joined.length / DS)), 1) + 1
    poses = joined.sample(np.linspace(0.0, joined.length, n))
    # Keep the original headings (central differences blur the joints slightly).
    return Path(poses[:, :2], poses[:, 2], np.linspace(0.0, joined.length, n))


def to_local(poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Poses (..., 3) from the global frame to the frame of `origin` (x0, y0, h0)."""
    c, s = np.cos(origin[2]), np.sin(origin[2])
    dx, dy = poses[..., 0] - origin[0], poses[..., 1] - origin[1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, wrap(poses[..., 2] - origin[2])], -1)


def points_to_local(points: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Points (..., 2) from the global frame to the frame of `origin`."""
    c, s = np.cos(origin[2]), np.sin(origin[2])
    dx, dy = points[..., 0] - origin[0], points[..., 1] - origin[1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy], -1)


def smoothstep5(u: np.ndarray) -> np.ndarray:
    """Quintic 0 -> 1 on [0, 1] with zero first and second derivatives at both ends."""
    u = np.clip(u, 0.0, 1.0)
    return u**3 * (10.0 - 15.0 * u + 6.0 * u * u)
