"""PDM score against navsim v1.1's own `pdm_score` on the navsim_bridge fixture.

43 scenes x 16 candidates, global float64 metric caches with polygon rings (holes and
MultiPolygon parts), NAVSIM's microsecond time grid. Booleans (NC, DAC, DDC, TTC, comfort)
must be equal and EP / PDMS within 1e-7 on every candidate.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import FIXTURES

ROOT = FIXTURES / "navsim_bridge"
EXACT = ("nc", "dac", "ddc", "ttc", "comfort")
_NAVSIM = {
    "nc": "no_at_fault_collisions",
    "dac": "drivable_area_compliance",
    "ddc": "driving_direction_compliance",
    "ttc": "time_to_collision_within_bound",
    "ep": "ego_progress",
    "comfort": "comfort",
    "pdms": "score",
    "progress_raw": "progress_raw",
}


def _cache(token: str) -> dict[str, np.ndarray]:
    with np.load(ROOT / "metric_cache" / f"{token}.npz", allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def navsim_times(t0_us: int) -> tuple[np.ndarray, np.ndarray]:
    """navsim's knot / query times [us]: through float seconds with int() truncation.

    knot k = int((t0_s + 0.5 k) 1e6), k = 0..8; query j = int((t0_s + 0.1 j) 1e6), j = 0..40,
    clipped to the knot range; t0_s = t0_us 1e-6.
    """
    t0_s = int(t0_us) * 1e-6
    knots = np.array([int((t0_s + 0.5 * k) * 1e6) for k in range(9)], np.int64)
    queries = np.array([int((t0_s + 0.1 * j) * 1e6) for j in range(41)], np.int64)
    return knots, np.clip(queries, knots[0], knots[-1])


def _geos_centroid(corners: np.ndarray) -> np.ndarray:
    """(..., 4, 2) quads -> GEOS's polygon centroid (..., 2), with its rounding: triangles
    fanned from the first vertex, sum(2 area x (3 x triangle centroid)) / 3 / sum(2 area)."""
    p0, p1, p2, p3 = (corners[..., k, :] for k in range(4))

    def area2(a, b, c):
        return (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (c[..., 0] - a[..., 0]) * (
            b[..., 1] - a[..., 1]
        )

    a1, a2 = area2(p0, p1, p2), area2(p0, p2, p3)
    cg = a1[..., None] * ((p0 + p1) + p2) + a2[..., None] * ((p0 + p2) + p3)
    return cg / 3 / (a1 + a2)[..., None]


def fixture_arrays(tokens) -> dict[str, np.ndarray]:
    """The metric caches of `tokens` as stacked PDMScene fields (global frame, float64), one
    row per polygon ring (exteriors and holes) with its map object in `polygon_object`, and
    the knot / query times."""
    caches = [_cache(t) for t in tokens]
    n_ring = max(len(c["drivable_area_map_ring_num_vertices"]) for c in caches)
    n_vert = max(int(c["drivable_area_map_ring_num_vertices"].max()) for c in caches)
    n_agent = max(max(len(c["observation_tokens"]) for c in caches), 1)
    n_centre = max(len(c["centerline_states_se2"]) for c in caches)
    b = len(caches)
    out = {
        "initial_state": np.stack([c["ego_state"] for c in caches]),
        "polygon_vertices": np.zeros((b, n_ring, n_vert, 2)),
        "polygon_vertex_mask": np.zeros((b, n_ring, n_vert), bool),
        "polygon_layer": -np.ones((b, n_ring), np.int32),
        "polygon_on_route": np.zeros((b, n_ring), bool),
        "polygon_object": -np.ones((b, n_ring), np.int32),
        "centerline": np.zeros((b, n_centre, 3)),
        "centerline_mask": np.zeros((b, n_centre), bool),
        "agent_box": np.zeros((b, n_agent, 51, 5)),
        "agent_velocity": np.zeros((b, n_agent, 51, 2)),
        "agent_present": np.zeros((b, n_agent, 51), bool),
        "agent_type": -np.ones((b, n_agent), np.int32),
        "agent_is_dynamic": np.zeros((b, n_agent), bool),
        "reference_poses": np.zeros((b, 8, 3)),
        "knots": np.zeros((b, 9), np.int64),
        "queries": np.zeros((b, 41), np.int64),
    }
    for i, c in enumerate(caches):
        counts = c["drivable_area_map_ring_num_vertices"]
        starts = np.concatenate([[0], np.cumsum(counts)])
        for r, n in enumerate(counts):
            out["polygon_vertices"][i, r, :n] = c["drivable_area_map_ring_vertices"][
                starts[r] : starts[r] + n
            ]
            out["polygon_vertex_mask"][i, r, :n] = True
        obj = c["drivable_area_map_ring_object"]
        out["polygon_object"][i, : len(obj)] = obj
        out["polygon_layer"][i, : len(obj)] = c["drivable_area_map_map_types"][obj]
        out["polygon_on_route"][i, : len(obj)] = c["drivable_area_map_on_route"][obj]
        centre = c["centerline_states_se2"]
        out["centerline"][i, : len(centre)] = centre
        out["centerline_mask"][i, : len(centre)] = True
        a = len(c["observation_tokens"])
        out["agent_box"][i, :a] = c["observation_box"]
        # nuPlan's TTC takes the agent's polygon centroid (GEOS) as its position.
        with np.errstate(invalid="ignore", divide="ignore"):  # absent: zero corners
            centroid = _geos_centroid(c["observation_corners"])
        present = c["observation_present"][..., None]
        out["agent_box"][i, :a, :, :2] = np.where(present, centroid, 0.0)
        out["agent_velocity"][i, :a] = c["unique_objects_velocity"][:, None]
        out["agent_present"][i, :a] = c["observation_present"]
        out["agent_type"][i, :a] = c["unique_objects_type"]
        out["agent_is_dynamic"][i, :a] = c["unique_objects_is_agent"]
        out["knots"][i], out["queries"][i] = navsim_times(c["timestamp_us"])
        out["trajectory_states"] = out.get("trajectory_states", np.zeros((b, 41, 11)))
        out["trajectory_states"][i] = c["trajectory_states"]
    return out


def score_fixture(navsim: dict, config=None, tokens=None) -> tuple[dict, float]:
    """Score the fixture's candidates (all scenes, or `tokens`) in float64 as navsim does:
    candidates simulated on the microsecond grid, the PDM-Closed reference tracked from its
    41 states. Returns ({sub-score: (S, K)}, max |reference states - navsim's|)."""
    import jax
    import jax.numpy as jnp

    from cfjax.metrics import (
        PDMConfig,
        PDMScene,
        pdm_score_states,
        simulate_trajectory,
        track_proposal,
    )

    rows = np.arange(len(navsim["token"])) if tokens is None else np.asarray(tokens)
    a = fixture_arrays(navsim["token"][rows])
    with jax.enable_x64(True):
        skip = ("knots", "queries", "trajectory_states")
        scene = PDMScene(**{k: jnp.asarray(v) for k, v in a.items() if k not in skip})
        init = scene.validate().initial_state
        cands = jnp.asarray(navsim["candidate_poses"][rows].astype(np.float64))
        knots, queries = jnp.asarray(a["knots"])[:, None], jnp.asarray(a["queries"])[:, None]
        states = jax.jit(simulate_trajectory)(init[:, None], cands, knots, queries)
        reference, _ = jax.jit(track_proposal)(init, jnp.asarray(a["trajectory_states"]))
        score = jax.jit(pdm_score_states, static_argnames="config")
        result = score(scene, states, reference, config=config or PDMConfig())
        out = {k: np.asarray(getattr(result, k)) for k in _NAVSIM}
    ref_err = np.abs(np.asarray(reference) - navsim["reference_simulated_states"][rows]).max()
    return out, float(ref_err)


@pytest.fixture(scope="module")
def navsim():
    if not (ROOT / "navsim_scores.npz").exists():
        pytest.skip(f"fixture {ROOT} not available")
    with np.load(ROOT / "navsim_scores.npz", allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _mismatches(got: dict, navsim: dict, key: str, tol: float) -> list[str]:
    want = navsim[_NAVSIM[key]]
    bad = ~(np.abs(got[key] - want) <= tol)
    return [f"{navsim['scene_name'][i]}/{navsim['candidate_name'][j]}: {got[key][i, j]} vs "
            f"{want[i, j]}" for i, j in np.argwhere(bad)]  # fmt: skip


def test_every_candidate_matches_navsim(navsim):
    # Holes and MultiPolygon parts as rings of objects (scene shared_038_junction_hole has
    # five candidates whose DAC is wrong without the holes), the relative-angle rounding for
    # agents dead ahead (shared_027_blocked: too_fast keeps TTC = 1 through a NaN angle).
    got, reference_error = score_fixture(navsim)
    assert reference_error < 1e-9
    problems = {k: _mismatches(got, navsim, k, 0.0) for k in EXACT}
    problems.update({k: _mismatches(got, navsim, k, 1e-7) for k in ("ep", "pdms")})
    # Raw progress only counts where NC * DAC > 0 (elsewhere EP is 0 whatever it is).
    scored = navsim["no_at_fault_collisions"] * navsim["drivable_area_compliance"] > 0
    raw = np.abs(got["progress_raw"] - navsim["progress_raw"])[scored]
    assert raw.max() < 1e-5, raw.max()
    assert not any(problems.values()), {k: v for k, v in problems.items() if v}
