"""viz draws on bare `Figure` objects: it must leave matplotlib's global state alone (a
notebook's backend, pyplot's list of open figures)."""

from __future__ import annotations

import sys

import numpy as np

from cfjax import viz
from tests import procs

_SCRIPT = r"""
import sys
import matplotlib

matplotlib.use("svg")  # stands in for a notebook's inline backend
import matplotlib.pyplot as plt
import numpy as np

from cfjax import viz
from cfjax.world.generator import WorldConfig, generate_scene

cfg = WorldConfig()
rec = generate_scene(0, "test", 0, cfg)
size = cfg.bev.size
bev = np.unpackbits(rec["bev"], axis=-1, count=size * size).reshape(-1, size, size)
viz.save_scene_png(rec, sys.argv[1], bev=bev)
fig, axes = viz.figure(3.0, 3.0, 1, 2)
mappable = viz.draw_trajectory_family(axes[0, 0], np.zeros((3, 8, 3)), np.arange(3.0))
print("backend", matplotlib.get_backend(), "open", len(plt.get_fignums()))
"""


def test_viz_keeps_the_backend_and_opens_no_pyplot_figures(tmp_path):
    png = tmp_path / "scene.png"
    out = procs.run("viz worker", [sys.executable, "-c", _SCRIPT, str(png)], timeout=600)
    assert "backend svg open 0" in out, out
    head = png.read_bytes()[:8]
    assert head == b"\x89PNG\r\n\x1a\n", head
    assert png.stat().st_size > 2000


def test_figure_returns_an_axes_grid():
    fig, axes = viz.figure(4.0, 2.0, 2, 3)
    assert np.shape(axes) == (2, 3)
    assert fig.get_size_inches().tolist() == [4.0, 2.0]
