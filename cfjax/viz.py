"""Drawing scenes and trajectories (matplotlib), for docs, evaluation and notebooks.

`draw_scene(ax, scene, ...)` takes one scene as stored (ragged arrays, `cfjax.data.schema`) or
one padded element of a batch (arrays with masks, `cfjax.data.loader`), in the ego rear-axle
frame: drivable area, lanes, route, agents (box at t = 0 and a dotted track to 4 s), the ego,
the expert trajectory in green, the reference, and optionally proposals (e.g. the Chain's K
modes), scored candidates and the chosen trajectory.
"""

from __future__ import annotations

import textwrap

import numpy as np

from cfjax.kinematics.geometry import EGO_LENGTH, EGO_REAR_AXLE_TO_CENTER, EGO_WIDTH
from cfjax.metrics.scene import AGENT_TYPES, MapLayer

_DRIVABLE = (int(MapLayer.ROADBLOCK), int(MapLayer.INTERSECTION), int(MapLayer.DRIVABLE_AREA))
_LANES = (int(MapLayer.LANE), int(MapLayer.LANE_CONNECTOR))


def scene_polygons(scene: dict) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """(rings, layers, on_route) from a stored (ragged) or padded scene."""
    layers = np.asarray(scene["polygon_layer"])
    on_route = np.asarray(scene["polygon_on_route"])
    verts = np.asarray(scene["polygon_vertices"], np.float64)
    if "polygon_num_vertices" in scene:
        ends = np.cumsum(scene["polygon_num_vertices"])
        rings = np.split(verts, ends[:-1])
    else:
        mask = np.asarray(scene["polygon_vertex_mask"])
        keep = layers >= 0
        rings = [verts[i][mask[i]] for i in np.flatnonzero(keep)]
        layers, on_route = layers[keep], on_route[keep]
    return rings, layers, on_route


def _rect(box: np.ndarray) -> np.ndarray:
    x, y, h, length, width = box
    c, s = np.cos(h), np.sin(h)
    fwd = np.array([1, -1, -1, 1]) * length / 2
    left = np.array([1, 1, -1, -1]) * width / 2
    return np.stack([x + c * fwd - s * left, y + s * fwd + c * left], -1)


def _trajectory(ax, poses, color, lw, label=None, ls="-", marker="o", ms=3.0, alpha=1.0, z=5):
    poses = np.asarray(poses, np.float64).reshape(-1, 3)
    xy = np.concatenate([np.zeros((1, 2)), poses[:, :2]])
    # Plot with x forward pointing up: horizontal axis is -y (left on the left).
    ax.plot(-xy[:, 1], xy[:, 0], ls, color=color, lw=lw, marker=marker, ms=ms, label=label,
            alpha=alpha, zorder=z)  # fmt: skip


def draw_scene(
    ax,
    scene: dict,
    proposals: np.ndarray | None = None,
    candidates: np.ndarray | None = None,
    chosen: np.ndarray | None = None,
    show_reference: bool = True,
    show_expert: bool = True,
    extent: tuple[float, float, float, float] | None = (-20.0, 70.0, -35.0, 35.0),
    title: bool = True,
) -> None:
    """Draw one scene on `ax` with x (forward) up and y (left) to the left.

    proposals: (K, 8, 3) drawn thin grey; candidates: (M, 8, 3) thin blue; chosen: (8, 3)
    thick red. extent: (x_min, x_max, y_min, y_max) [m] in the ego frame, or None to fit.
    """
    from matplotlib.patches import Polygon as PolyPatch

    rings, layers, on_route = scene_polygons(scene)

    def patch(ring, **kw):
        ax.add_patch(PolyPatch(np.stack([-ring[:, 1], ring[:, 0]], -1), closed=True, **kw))

    for ring, layer in zip(rings, layers):
        if layer in _DRIVABLE:
            patch(ring, fc="#d9d9d9", ec="none", zorder=0)
    for ring, layer, r in zip(rings, layers, on_route):
        if layer in _LANES:
            fc = "#cfe3ff" if r else "none"
            ls = "-" if layer == int(MapLayer.LANE) else ":"
            patch(ring, fc=fc, ec="#8c8c8c", lw=0.5, ls=ls, zorder=1)
    cl = np.asarray(scene["centerline"], np.float64)
    if "centerline_mask" in scene:
        cl = cl[np.asarray(scene["centerline_mask"])]
    ax.plot(-cl[:, 1], cl[:, 0], "--", color="#4a7bd0", lw=0.8, zorder=2, label="route")

    types = np.asarray(scene["agent_type"])
    boxes = np.asarray(scene["agent_box"], np.float64)
    present = np.asarray(scene["agent_present"])
    for i, kind in enumerate(types):
        if kind < 0:
            continue
        moving = int(kind) in [int(t) for t in AGENT_TYPES]
        color = "#f28e2b" if moving else "#d62728"
        if present[i, 0]:
            patch(_rect(boxes[i, 0]), fc=color, ec="k", lw=0.5, alpha=0.9, zorder=3)
        track = boxes[i, :41:10][present[i, :41:10]]
        if moving and len(track) > 1:
            ax.plot(-track[:, 1], track[:, 0], ":", color=color, lw=0.8, marker=".", zorder=3)

    ego = np.array([EGO_REAR_AXLE_TO_CENTER, 0.0, 0.0, EGO_LENGTH, EGO_WIDTH])
    patch(_rect(ego), fc="#1f77b4", ec="k", lw=0.6, zorder=4)

    if proposals is not None:
        for k, p in enumerate(np.asarray(proposals)):
            _trajectory(ax, p, "#7f7f7f", 0.6, "proposals" if k == 0 else None, ms=1.0,
                        alpha=0.6)  # fmt: skip
    if candidates is not None:
        for k, p in enumerate(np.asarray(candidates)):
            _trajectory(ax, p, "#17becf", 0.8, "candidates" if k == 0 else None, ms=1.5)
    if show_reference and "reference" in scene:
        _trajectory(ax, scene["reference"], "#9467bd", 1.0, "reference", ls="--", ms=2.0, z=7)
    if show_expert and "expert" in scene:
        _trajectory(ax, scene["expert"], "#2ca02c", 2.0, "expert", z=6)
    if chosen is not None:
        _trajectory(ax, chosen, "#e31a1c", 2.0, "chosen", z=8)

    if extent is not None:
        x0, x1, y0, y1 = extent
        ax.set_xlim(-y1, -y0)
        ax.set_ylim(x0, x1)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    if title and "caption" in scene:
        text = np.asarray(scene["caption"], np.uint8).tobytes().decode("utf-8").rstrip("\0")
        ax.set_title("\n".join(textwrap.wrap(text, 48)), fontsize=7)


def bev_image(bev: np.ndarray) -> np.ndarray:
    """RGB (H, W, 3) composite of a BEV raster (C, H, W) with `cfjax.world.bev.CHANNELS`."""
    bev = np.asarray(bev, np.float32)
    img = np.ones(bev.shape[1:] + (3,), np.float32)
    layers = [
        (0, (0.85, 0.85, 0.85)),
        (2, (0.75, 0.85, 1.0)),
        (1, (0.45, 0.45, 0.45)),
        (6, (1.0, 0.85, 0.7)),
        (5, (1.0, 0.75, 0.5)),
        (4, (1.0, 0.65, 0.35)),
        (3, (0.95, 0.5, 0.1)),
        (7, (0.85, 0.1, 0.1)),
    ]
    for c, color in layers:
        on = bev[c] > 0.5
        img[on] = color
    return img


def figure(width: float, height: float, rows: int = 1, cols: int = 1):
    """A `matplotlib.figure.Figure` and its (rows, cols) axes array, made without pyplot.

    pyplot keeps global state (the current figure, the backend): choosing a backend here
    would switch a notebook's inline backend off, and figures made through pyplot stay
    alive until closed. A bare `Figure` renders with `savefig` on any machine and is
    collected like any object; a notebook shows it by evaluating it as a cell's last line.
    """
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height))
    return fig, fig.subplots(rows, cols, squeeze=False)


def save_scene_png(scene: dict, path: str, bev: np.ndarray | None = None, **kw) -> None:
    """Write a PNG of `draw_scene` (and the BEV raster beside it when given)."""
    cols = 2 if bev is not None else 1
    fig, axes = figure(4.2 * cols, 4.8, 1, cols)
    draw_scene(axes[0, 0], scene, **kw)
    axes[0, 0].legend(loc="lower right", fontsize=6)
    if bev is not None:
        axes[0, 1].imshow(bev_image(bev), interpolation="nearest")
        axes[0, 1].set_title("BEV raster (C, H, W)", fontsize=7)
        axes[0, 1].set_xticks([])
        axes[0, 1].set_yticks([])
    fig.tight_layout()
    fig.savefig(path, dpi=110)


EXAMPLES = {
    "junction_red_light": lambda r: r["scene_type"] == 2 and r["traffic_light"] == 2,
    "junction_road_closed": lambda r: r["scene_type"] == 2 and r["closed_exit"] >= 0,
    "junction_left_turn": lambda r: (
        r["scene_type"] == 2
        and r["command"] == 0
        and r["traffic_light"] != 2
        and r["closed_exit"] < 0
    ),
    "blocked_lane_change": lambda r: r["scene_type"] == 4 and r["lane_change"] != 0,
    "blocked_stop": lambda r: r["scene_type"] == 4 and r["lane_change"] == 0,
    "merge": lambda r: r["scene_type"] == 3,
    "curve_construction": lambda r: r["scene_type"] == 1 and r["construction"],
    "straight_lead_braking": lambda r: r["scene_type"] == 0 and r["lead_braking"],
}


def write_examples(out_dir: str = "docs", seed: int = 0, max_scenes: int = 400) -> list[str]:
    """One PNG per `EXAMPLES` entry: the first matching scene of split 'test'."""
    import os

    from cfjax.world.generator import WorldConfig, generate_scene

    cfg = WorldConfig()
    todo = dict(EXAMPLES)
    written = []
    for i in range(max_scenes):
        if not todo:
            break
        rec = generate_scene(seed, "test", i, cfg)
        for name, match in list(todo.items()):
            if match(rec):
                size = cfg.bev.size
                bev = np.unpackbits(rec["bev"], axis=-1, count=size * size)
                path = os.path.join(out_dir, f"world_{name}.png")
                save_scene_png(rec, path, bev=bev.reshape(-1, size, size))
                written.append(path)
                del todo[name]
                break
    return written


if __name__ == "__main__":
    print("\n".join(write_examples()))


# --- Helpers for the notebooks: trajectory families, sub-score grids, denoising steps ------

SUBSCORE_LABELS = {
    "nc": "NC",
    "dac": "DAC",
    "ttc": "TTC",
    "ep": "EP",
    "comfort": "C",
    "ddc": "DDC",
    "pdms": "PDMS",
}


def draw_trajectory_family(
    ax, trajectories: np.ndarray, values: np.ndarray, cmap: str = "viridis", lw: float = 1.2
):
    """Draw trajectories (N, 8, 3) coloured by `values` (N,); returns the ScalarMappable for
    a colorbar (`fig.colorbar(mappable, ax=ax)`)."""
    import matplotlib
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    values = np.asarray(values, np.float64)
    norm = Normalize(
        values.min(), values.max() if values.max() > values.min() else values.min() + 1
    )
    colours = matplotlib.colormaps[cmap](norm(values))
    for traj, colour in zip(np.asarray(trajectories), colours):
        _trajectory(ax, traj, colour, lw, ms=2.0, z=9)
    return ScalarMappable(norm=norm, cmap=cmap)


def draw_subscore_grid(
    ax,
    sizes: np.ndarray,
    scores: dict,
    names: tuple[str, ...] = ("nc", "dac", "ttc", "ep", "comfort", "pdms"),
    xlabel: str = "perturbation size",
    fmt: str = "{:g}",
) -> None:
    """A heat map of sub-scores (rows) against perturbation sizes (columns), values written
    in the cells; `scores[name]` is (N,) in [0, 1] for the N sizes."""
    grid = np.stack([np.asarray(scores[n], np.float64).reshape(-1) for n in names])
    ax.imshow(grid, cmap="RdYlGn", vmin=0.0, vmax=1.0, aspect="auto", interpolation="nearest")
    for (r, c), v in np.ndenumerate(grid):
        ax.text(c, r, f"{v:.2f}".rstrip("0").rstrip(".") if v not in (0, 1) else f"{v:.0f}",
                ha="center", va="center", fontsize=8)  # fmt: skip
    ax.set_yticks(range(len(names)), [SUBSCORE_LABELS.get(n, n) for n in names])
    ax.set_xticks(range(len(sizes)), [fmt.format(s) for s in np.asarray(sizes)], fontsize=7)
    ax.set_xlabel(xlabel)
    ax.axhline(len(names) - 1.5, color="k", lw=1.0)


def draw_denoising_steps(
    axes,
    scene: dict,
    proposals: np.ndarray,
    steps: np.ndarray,
    labels: list[str],
    start: np.ndarray | None = None,
    extent: tuple[float, float, float, float] | None = (-10.0, 50.0, -20.0, 20.0),
) -> None:
    """One panel per denoising step: the Chain's proposals (K, 8, 3) in grey and the
    trajectories decoded from that step's sample (steps (N, K, 8, 3)) in cyan, titled by
    `labels` (N,). `axes` holds N + 1 panels; the first shows `start` (K, 8, 3), e.g. the
    decoded start noise, or the proposals alone when it is None."""
    axes = list(np.asarray(axes).reshape(-1))
    steps = np.asarray(steps)
    if len(axes) != len(steps) + 1 or len(labels) != len(steps):
        raise ValueError(
            f"draw_denoising_steps: {len(axes)} axes and {len(labels)} labels for "
            f"{len(steps)} steps (wanted N + 1 axes and N labels)"
        )
    panels = [(start, "start" if start is not None else "AR proposals")]
    panels += list(zip(steps, labels))
    for ax, (decoded, label) in zip(axes, panels):
        draw_scene(ax, scene, proposals=proposals, candidates=decoded, extent=extent,
                   title=False, show_reference=False)  # fmt: skip
        ax.set_title(label, fontsize=8)
