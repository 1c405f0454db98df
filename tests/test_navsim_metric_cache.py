"""Reading exported NAVSIM v1.1 metric caches (npz) into a global float64 `PDMScene`."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import FIXTURES, load_fixture

from cfjax.navsim import metric_cache as M

ROOT = FIXTURES / "navsim_bridge"
HOLE = "3d681aeeab99f225"  # shared_038_junction_hole: an island and a shoulder hole
MULTI = "101c8efa367382aa"  # shared_036_merge_multipolygon: the ego lane in two parts


def _cache(token: str) -> dict:
    path = ROOT / "metric_cache" / f"{token}.npz"
    if not path.exists():
        pytest.skip(f"fixture {path} not available")
    return M.load_metric_cache(path, token)


def test_navsim_times_match_navsim_tracker_fixture():
    cases = load_fixture("navsim_pdm/tracker_cases.npz")
    knots, queries = M.navsim_times_us(cases["t0_us"])
    np.testing.assert_array_equal(knots, cases["knot_time_us"])
    np.testing.assert_array_equal(queries, cases["query_time_us"])
    # Truncation through float seconds: not the ideal 500,000 / 100,000 us steps everywhere.
    assert set(np.unique(np.diff(knots, axis=-1))) - {500_000}
    one_k, one_q = M.navsim_times_us(int(cases["t0_us"][0]))
    assert one_k.shape == (9,) and one_q.shape == (41,)
    np.testing.assert_array_equal(one_q, cases["query_time_us"][0])


def test_rings_keep_holes_and_parts_with_their_object():
    for token in (HOLE, MULTI):
        mc = _cache(token)
        scene = M.to_pdm_scene([mc]).validate()
        r = len(mc["drivable_area_map_ring_num_vertices"])
        obj = mc["drivable_area_map_ring_object"]
        np.testing.assert_array_equal(scene.polygon_object[0, :r], obj)
        np.testing.assert_array_equal(scene.polygon_layer[0, :r],
                                      mc["drivable_area_map_map_types"][obj])  # fmt: skip
        np.testing.assert_array_equal(scene.polygon_on_route[0, :r],
                                      mc["drivable_area_map_on_route"][obj])  # fmt: skip
        np.testing.assert_array_equal(scene.polygon_vertex_mask[0, :r].sum(-1),
                                      mc["drivable_area_map_ring_num_vertices"])  # fmt: skip
        assert scene.polygon_vertices.dtype == np.float64
    holes = _cache(HOLE)["drivable_area_map_ring_is_exterior"]
    assert (~holes).sum() == 2
    parts = _cache(MULTI)["drivable_area_map_ring_part"]
    assert parts.max() == 1


def test_batch_pads_to_common_sizes_and_reference_is_local():
    a, b = _cache(HOLE), _cache(MULTI)
    scene = M.to_pdm_scene([a, b])
    assert scene.polygon_vertices.shape[:2] == (2, 25)
    assert (scene.polygon_layer[1, len(b["drivable_area_map_ring_object"]) :] == -1).all()
    assert (scene.polygon_object[1, len(b["drivable_area_map_ring_object"]) :] == -1).all()
    # Agent velocity: the first-seen one at every step.
    np.testing.assert_array_equal(scene.agent_velocity[0, :, 17], a["unique_objects_velocity"])
    # reference_poses back to the global frame = the reference states at 0.5 .. 4 s.
    x0, y0, h0 = a["ego_state"][:3]
    p = scene.reference_poses[0]
    c, s = np.cos(h0), np.sin(h0)
    xy = np.stack([x0 + c * p[:, 0] - s * p[:, 1], y0 + s * p[:, 0] + c * p[:, 1]], -1)
    np.testing.assert_allclose(xy, a["trajectory_states"][5::5, :2], atol=1e-8)
    tr = M.times_and_reference([a, b])
    assert tr["knot_us"].shape == (2, 9) and tr["knot_us"][0, 0] == a["timestamp_us"]


def _write(path, mc: dict, drop: str | None = None, **changes) -> None:
    arrays = {k: v for k, v in mc.items() if k != drop}
    arrays.update(changes)
    np.savez(path, **arrays)


def test_bad_caches_name_file_token_and_array(tmp_path):
    mc = _cache(HOLE)
    cases = {
        "partial": ({"drop": "trajectory_states"}, "trajectory_states"),
        "shape": ({"observation_present": mc["observation_present"][:, :50]},
                  "observation_present"),
        "rings": ({"drivable_area_map_ring_num_vertices":
                   mc["drivable_area_map_ring_num_vertices"] + 1},
                  "drivable_area_map_ring_num_vertices"),
        "object": ({"drivable_area_map_ring_object":
                    mc["drivable_area_map_ring_object"] + 100},
                   "drivable_area_map_ring_object"),
        "nan": ({"ego_state": np.full(11, np.nan)}, "ego_state"),
    }  # fmt: skip
    for name, (change, field) in cases.items():
        path = tmp_path / f"{name}.npz"
        drop = change.pop("drop", None)
        _write(path, mc, drop, **change)
        with pytest.raises(M.MetricCacheError) as e:
            M.load_metric_cache(path, HOLE)
        assert e.value.field == field and str(path) in str(e.value) and HOLE in str(e.value)
    with pytest.raises(M.MetricCacheError, match="holds token"):
        M.load_metric_cache(ROOT / "metric_cache" / f"{HOLE}.npz", MULTI)
    with pytest.raises(M.MetricCacheError, match="no such metric-cache file"):
        M.load_metric_cache(tmp_path / "0123456789abcdef.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(M.MetricCacheError, match="not a readable npz"):
        M.load_metric_cache(tmp_path / "junk.npz")
