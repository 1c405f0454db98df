"""Bird's-eye-view raster of a scene in the ego rear-axle frame (binary channels).

Pixel (i, j) of an (H, W) raster covers the square centred at
    x = (H - i - 0.5) res - behind    (row 0 is the farthest ahead),
    y = (W / 2 - j - 0.5) res          (column 0 is the leftmost),
so `imshow(bev[c])` shows the road with the driving direction up.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from matplotlib.path import Path as MplPath

from cfjax.metrics.scene import AGENT_TYPES, MapLayer

CHANNELS = (
    "drivable",  # roadblocks and intersections
    "lane_lines",  # left / right boundaries of LANE polygons
    "route",  # lanes and connectors of the route
    "vehicles",  # moving-object classes (vehicles, pedestrians, bicycles) at t = 0
    "agents_t-0.5",  # the same 0.5 s earlier
    "agents_t-1.0",
    "agents_t-1.5",
    "static_objects",  # cones, barriers, signs, generic objects at t = 0
)
NUM_CHANNELS = len(CHANNELS)


@dataclasses.dataclass(frozen=True)
class BevConfig:
    """size x size pixels of `resolution` metres; `behind` metres of the raster lie behind the
    rear axle (the rest ahead)."""

    size: int = 64
    resolution: float = 1.0
    behind: float = 16.0

    def pixel_centres(self) -> np.ndarray:
        """(H, W, 2) centres (x, y) [m] of the pixels."""
        i = np.arange(self.size)
        x = (self.size - i - 0.5) * self.resolution - self.behind
        y = (self.size / 2 - i - 0.5) * self.resolution
        return np.stack(np.meshgrid(x, y, indexing="ij"), -1)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) [m] covered by the raster."""
        span = self.size * self.resolution
        return (-self.behind, span - self.behind, -span / 2, span / 2)


def _fill(mask: np.ndarray, cfg: "BevConfig", rings: list[np.ndarray]) -> None:
    """Set the pixels (H, W) whose centres lie inside any ring; each ring only tests the
    pixels of its bounding box. The centres are nudged by a fraction of a millimetre so that a
    centre on an edge shared by two polygons counts as inside one of them."""
    centres = cfg.pixel_centres() + np.array([3.7e-4, 6.1e-4])
    for ring in rings:
        lo, hi = ring.min(0), ring.max(0)
        i0, i1 = _rows(cfg, hi[0]), _rows(cfg, lo[0]) + 1
        j0, j1 = _cols(cfg, hi[1]), _cols(cfg, lo[1]) + 1
        i0, j0 = max(i0, 0), max(j0, 0)
        i1, j1 = min(i1, cfg.size), min(j1, cfg.size)
        if i0 >= i1 or j0 >= j1:
            continue
        block = centres[i0:i1, j0:j1].reshape(-1, 2)
        inside = MplPath(ring).contains_points(block).reshape(i1 - i0, j1 - j0)
        mask[i0:i1, j0:j1] |= inside


def _rows(cfg: "BevConfig", x: float) -> int:
    return int(np.floor(cfg.size - (x + cfg.behind) / cfg.resolution))


def _cols(cfg: "BevConfig", y: float) -> int:
    return int(np.floor(cfg.size / 2 - y / cfg.resolution))


def _outline(mask: np.ndarray, cfg: BevConfig, rings: list[np.ndarray]) -> None:
    """Set the pixels that the side boundaries of lane rings pass through."""
    if not rings:
        return
    a = np.concatenate(rings)
    b = np.concatenate([np.roll(r, -1, axis=0) for r in rings])
    # Lane rings are left boundary forward, right boundary backward: skip the two end caps
    # (edges n-1 -> n and 2n-1 -> 0), which are piece boundaries, not lane lines.
    side = np.concatenate(
        [(np.arange(len(r)) != len(r) // 2 - 1) & (np.arange(len(r)) != len(r) - 1) for r in rings]
    )
    draw_segments(mask, cfg, a[side], b[side])


def draw_segments(mask: np.ndarray, cfg: BevConfig, a: np.ndarray, b: np.ndarray) -> None:
    """Set the pixels of `mask` (H, W) that the segments a[k] -> b[k] ((M, 2) each, ego frame,
    m) pass through, sampled every half pixel; points off the raster are dropped."""
    n = np.maximum(np.ceil(np.linalg.norm(b - a, axis=-1) / (cfg.resolution / 2)).astype(int), 1)
    idx = np.repeat(np.arange(len(a)), n)
    u = (np.arange(idx.size) - np.repeat(np.cumsum(n) - n, n)) / n[idx]
    p = a[idx] + u[:, None] * (b[idx] - a[idx])
    i = np.floor(cfg.size - (p[:, 0] + cfg.behind) / cfg.resolution).astype(int)
    j = np.floor(cfg.size / 2 - p[:, 1] / cfg.resolution).astype(int)
    ok = (i >= 0) & (i < cfg.size) & (j >= 0) & (j < cfg.size)
    mask[i[ok], j[ok]] = True


def _boxes(pts: np.ndarray, boxes: np.ndarray, pad: float) -> np.ndarray:
    """Pixels (M,) inside any box (K, 5) (x, y, heading, length, width), inflated by `pad`."""
    if boxes.shape[0] == 0:
        return np.zeros(pts.shape[0], bool)
    d = pts[:, None, :] - boxes[None, :, :2]
    c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
    lx = d[..., 0] * c + d[..., 1] * s
    ly = -d[..., 0] * s + d[..., 1] * c
    inside = (np.abs(lx) <= boxes[:, 3] / 2 + pad) & (np.abs(ly) <= boxes[:, 4] / 2 + pad)
    return inside.any(-1)


def render_bev(
    cfg: BevConfig,
    polygons: list[np.ndarray],
    layers: np.ndarray,
    on_route: np.ndarray,
    history_box: np.ndarray,
    history_present: np.ndarray,
    agent_type: np.ndarray,
) -> np.ndarray:
    """Binary raster (C, H, W) uint8, channels `CHANNELS`.

    history_box: (A, 4, 5) agent boxes at t = -1.5, -1.0, -0.5, 0 s; history_present (A, 4).
    """
    pts = cfg.pixel_centres().reshape(-1, 2)
    n = pts.shape[0]
    out = np.zeros((NUM_CHANNELS, n), bool)
    grid = out.reshape(NUM_CHANNELS, cfg.size, cfg.size)
    drivable = {int(MapLayer.ROADBLOCK), int(MapLayer.INTERSECTION)}
    lanes = {int(MapLayer.LANE), int(MapLayer.LANE_CONNECTOR)}
    _fill(grid[0], cfg, [p for p, layer in zip(polygons, layers) if layer in drivable])
    lane_rings = [p for p, layer in zip(polygons, layers) if layer == int(MapLayer.LANE)]
    _outline(grid[1], cfg, lane_rings)
    route = [p for p, layer, r in zip(polygons, layers, on_route) if r and layer in lanes]
    _fill(grid[2], cfg, route)
    moving = np.isin(agent_type, [int(t) for t in AGENT_TYPES])
    pad = cfg.resolution / 2
    for c, k in ((3, 3), (4, 2), (5, 1), (6, 0)):
        sel = moving & history_present[:, k]
        out[c] = _boxes(pts, history_box[sel, k], pad)
    sel = ~moving & history_present[:, 3]
    out[7] = _boxes(pts, history_box[sel, 3], pad)
    return out.reshape(NUM_CHANNELS, cfg.size, cfg.size).astype(np.uint8)
