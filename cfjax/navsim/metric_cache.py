"""NAVSIM v1.1 metric caches exported as npz -> a float64 global-frame `PDMScene`.

An exported cache (`<token>.npz`, loaded with allow_pickle=False) holds navsim's `MetricCache`
members as arrays, in the global UTM frame, float64 [m, rad, m/s, m/s^2, us]:

    token (), timestamp_us () int64, ego_state (11,)       the scene and the current state
    trajectory_states (41, 11)                             PDM-Closed sampled at 0 .. 4 s, 0.1 s
    drivable_area_map_map_types (P,), _on_route (P,)       per map object (SemanticMapLayer)
    drivable_area_map_ring_vertices (V, 2)                 every ring, not closed, concatenated
    drivable_area_map_ring_num_vertices (R,), _ring_object (R,)   ring -> map object
    centerline_states_se2 (C, 3)                           route centreline, heading unwrapped
    observation_box (A, 51, 5), observation_present (A, 51)      boxes at 0 .. 5 s, 0.1 s
    unique_objects_type (A,), _is_agent (A,), _velocity (A, 2)   first sight of each track

Each ring becomes one row of `PDMScene.polygon_vertices` and `polygon_object` maps it to its
map object, so holes and MultiPolygon parts score as shapely does (inside iff inside an odd
number of the object's rings). Agent velocities are the first-seen ones repeated over the 51
steps (the score reads only their magnitude at first sight).

Times: navsim builds its knot and query times through float seconds with int() truncation,
so at t0 ~ 1.6e15 us the steps are 499,999-500,000 us and 99,999-100,001 us:

    knot_0 = t0_us;  knot_k = int((t0_s + 0.5 k) 1e6), k = 1..8
    query_j = clip(int((t0_s + 0.1 j) 1e6), knot_0, knot_8), j = 0..40,   t0_s = t0_us 1e-6
"""

from __future__ import annotations

import os

import numpy as np

from cfjax.data.schema import DataError
from cfjax.metrics.scene import NUM_OBSERVATION_STEPS, PDMScene

# Every array the reader needs, with its dtype kind and shape ("P", "R", ... are per-scene
# sizes that must agree across arrays).
REQUIRED: dict[str, tuple[str, tuple]] = {
    "token": ("U", ()),
    "timestamp_us": ("i", ()),
    "ego_state": ("f", (11,)),
    "trajectory_states": ("f", (41, 11)),
    "drivable_area_map_map_types": ("i", ("P",)),
    "drivable_area_map_on_route": ("b", ("P",)),
    "drivable_area_map_ring_vertices": ("f", ("V", 2)),
    "drivable_area_map_ring_num_vertices": ("i", ("R",)),
    "drivable_area_map_ring_object": ("i", ("R",)),
    "centerline_states_se2": ("f", ("C", 3)),
    "observation_box": ("f", ("A", NUM_OBSERVATION_STEPS, 5)),
    "observation_present": ("b", ("A", NUM_OBSERVATION_STEPS)),
    "unique_objects_type": ("i", ("A",)),
    "unique_objects_is_agent": ("b", ("A",)),
    "unique_objects_velocity": ("f", ("A", 2)),
}


class MetricCacheError(DataError):
    """A metric-cache npz is missing, incomplete or inconsistent; names file, token, array."""


def load_metric_cache(path: str | os.PathLike, token: str | None = None) -> dict[str, np.ndarray]:
    """The arrays of one exported metric cache, checked against `REQUIRED`.

    token: the token the caller expects (e.g. from the file name or a score table); a cache
    holding another token raises. Extra arrays are kept.
    """
    path = str(path)
    want = token if token is not None else os.path.basename(path).removesuffix(".npz")
    if not os.path.exists(path):
        raise MetricCacheError(path, want, "-", "no such metric-cache file; export it first")
    try:
        with np.load(path, allow_pickle=False) as z:
            mc = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise MetricCacheError(path, want, "-", f"not a readable npz ({e})") from e
    return check_metric_cache(mc, path, want, expect_token=token is not None)


def check_arrays(
    arrays: dict, spec: dict, error: type[DataError], path: str, token: str, absent: str,
    empty_any_dtype: bool = False,
) -> dict[str, int]:  # fmt: skip
    """Check `arrays` against `spec` {name: (dtype kind, shape)} (shape entries are ints or
    per-scene size symbols that must agree across arrays; kind "i" accepts unsigned too) and
    that float arrays are finite; returns the symbols' sizes. Raises `error(path, token, name,
    why)`; `absent` says why a missing array may be missing. empty_any_dtype: an empty array
    of the right rank passes whatever its dtype (numpy writes empty string lists as float)."""
    sizes: dict[str, int] = {}
    for name, (kind, shape) in spec.items():
        if name not in arrays:
            raise error(path, token, name, f"absent ({absent})")
        arr = arrays[name]
        ok = arr.dtype.kind == kind or (kind == "i" and arr.dtype.kind == "u")
        ok = ok or (empty_any_dtype and arr.size == 0 and arr.ndim == len(shape))
        if not ok or arr.ndim != len(shape):
            raise error(path, token, name, f"dtype {arr.dtype} shape {arr.shape}, wanted "
                        f"kind {kind!r} shape {shape}")  # fmt: skip
        for n, s in zip(arr.shape, shape):
            if (n != s) if isinstance(s, int) else (sizes.setdefault(s, n) != n):
                raise error(path, token, name, f"shape {arr.shape}, wanted {shape} with {sizes}")
        if kind == "f" and not np.all(np.isfinite(arr)):
            raise error(path, token, name, "non-finite values")
    return sizes


def check_metric_cache(
    mc: dict, path: str = "<memory>", want: str = "?", expect_token: bool = True
) -> dict[str, np.ndarray]:
    """Check a metric cache's arrays (e.g. one scene of an exporter staging shard) against
    `REQUIRED` and their consistency; returns them. want: the expected token."""
    sizes = check_arrays(mc, REQUIRED, MetricCacheError, path, want,
                         "a partial or non-v1.1 cache export; re-export the scene")  # fmt: skip
    got = str(mc["token"])
    if expect_token and got != want:
        raise MetricCacheError(path, want, "token", f"the file holds token {got!r}")
    counts = mc["drivable_area_map_ring_num_vertices"]
    if counts.size and (counts.min() < 3 or counts.sum() != sizes["V"]):
        raise MetricCacheError(path, got, "drivable_area_map_ring_num_vertices", "each ring "
                               f"needs >= 3 vertices and they must sum to the {sizes['V']} rows"
                               " of drivable_area_map_ring_vertices")  # fmt: skip
    obj = mc["drivable_area_map_ring_object"]
    if obj.size and (obj.min() < 0 or obj.max() >= sizes["P"]):
        raise MetricCacheError(path, got, "drivable_area_map_ring_object", f"indices outside "
                               f"0 .. {sizes['P'] - 1}")  # fmt: skip
    if sizes["C"] < 2:
        raise MetricCacheError(path, got, "centerline_states_se2", "fewer than 2 points")
    return mc


def navsim_times_us(t0_us) -> tuple[np.ndarray, np.ndarray]:
    """NAVSIM's knot (..., 9) and query (..., 41) times [us] int64, for t0_us (...) int."""
    t0 = np.asarray(t0_us, np.int64)
    flat = t0.reshape(-1)
    t0_s = flat * 1e-6
    knots = np.array([[int((t + 0.5 * k) * 1e6) for k in range(9)] for t in t0_s], np.int64)
    knots = knots.reshape(-1, 9)
    knots[:, 0] = flat
    queries = np.array([[int((t + 0.1 * j) * 1e6) for j in range(41)] for t in t0_s], np.int64)
    queries = np.clip(queries.reshape(-1, 41), knots[:, :1], knots[:, -1:])
    return knots.reshape(t0.shape + (9,)), queries.reshape(t0.shape + (41,))


def reference_poses_local(ego_state: np.ndarray, states: np.ndarray) -> np.ndarray:
    """(8, 3) PDM-Closed poses at 0.5 .. 4 s in the rear-axle frame at t = 0 (float64)."""
    x0, y0, h0 = ego_state[:3]
    d = states[5::5, :2] - np.array([x0, y0])
    c, s = np.cos(h0), np.sin(h0)
    local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)
    heading = np.angle(np.exp(1j * (states[5::5, 2] - h0)))
    return np.concatenate([local, heading[:, None]], -1)


def scene_sizes(mc: dict) -> dict[str, int]:
    """Rings, vertices of the longest ring, centreline points and agents of one cache."""
    n = mc["drivable_area_map_ring_num_vertices"]
    return {
        "rings": int(n.size),
        "vertices": int(n.max()) if n.size else 0,
        "centerline": int(mc["centerline_states_se2"].shape[0]),
        "agents": int(mc["observation_box"].shape[0]),
    }


def to_pdm_arrays(mc: dict, sizes: dict[str, int] | None = None) -> dict[str, np.ndarray]:
    """`PDMScene` fields of one cache as float64 / int / bool numpy arrays, padded to `sizes`
    (default: this scene's own `scene_sizes`, agents at least 1). Padding rows have layer /
    type -1 and hold zeros; padded rings get object -1."""
    own = scene_sizes(mc)
    sizes = dict(own if sizes is None else sizes)
    sizes["agents"] = max(sizes["agents"], 1)
    for k, v in own.items():
        if v > sizes[k]:
            raise ValueError(f"to_pdm_arrays: scene {mc['token']} has {v} {k}, padding {sizes}")
    r, v, c, a = sizes["rings"], sizes["vertices"], sizes["centerline"], sizes["agents"]
    counts = mc["drivable_area_map_ring_num_vertices"].astype(np.int64)
    ring_obj = mc["drivable_area_map_ring_object"].astype(np.int64)
    verts = np.zeros((r, v, 2))
    mask = np.zeros((r, v), bool)
    starts = np.concatenate([[0], np.cumsum(counts)])
    for i, n in enumerate(counts):
        verts[i, :n] = mc["drivable_area_map_ring_vertices"][starts[i] : starts[i] + n]
        mask[i, :n] = True
    n_r = counts.size
    layer = np.full(r, -1, np.int32)
    layer[:n_r] = mc["drivable_area_map_map_types"][ring_obj]
    on_route = np.zeros(r, bool)
    on_route[:n_r] = mc["drivable_area_map_on_route"][ring_obj]
    obj = np.full(r, -1, np.int32)
    obj[:n_r] = ring_obj
    cl = mc["centerline_states_se2"]
    centerline = np.zeros((c, 3))
    centerline[: len(cl)] = cl
    cl_mask = np.arange(c) < len(cl)
    n_a = own["agents"]
    box = np.zeros((a, NUM_OBSERVATION_STEPS, 5))
    box[:n_a] = mc["observation_box"]
    vel = np.zeros((a, NUM_OBSERVATION_STEPS, 2))
    vel[:n_a] = mc["unique_objects_velocity"][:, None, :]
    present = np.zeros((a, NUM_OBSERVATION_STEPS), bool)
    present[:n_a] = mc["observation_present"]
    a_type = np.full(a, -1, np.int32)
    a_type[:n_a] = mc["unique_objects_type"]
    dynamic = np.zeros(a, bool)
    dynamic[:n_a] = mc["unique_objects_is_agent"]
    return {
        "initial_state": mc["ego_state"].astype(np.float64),
        "polygon_vertices": verts,
        "polygon_vertex_mask": mask,
        "polygon_layer": layer,
        "polygon_on_route": on_route,
        "polygon_object": obj,
        "centerline": centerline,
        "centerline_mask": cl_mask,
        "agent_box": box,
        "agent_velocity": vel,
        "agent_present": present,
        "agent_type": a_type,
        "agent_is_dynamic": dynamic,
        "reference_poses": reference_poses_local(mc["ego_state"], mc["trajectory_states"]),
    }


def to_pdm_scene(caches: list[dict], sizes: dict[str, int] | None = None) -> PDMScene:
    """A (B,)-batched global float64 `PDMScene` from B caches, padded to common sizes (the
    batch's maxima by default). Needs `jax_enable_x64` to stay float64 on device."""
    if not caches:
        raise ValueError("to_pdm_scene: no metric caches given")
    if sizes is None:
        per = [scene_sizes(mc) for mc in caches]
        sizes = {k: max(p[k] for p in per) for k in per[0]}
    rows = [to_pdm_arrays(mc, sizes) for mc in caches]
    return PDMScene(**{k: np.stack([r[k] for r in rows]) for k in rows[0]})


def times_and_reference(caches: list[dict]) -> dict[str, np.ndarray]:
    """Per scene: knot_us (B, 9), query_us (B, 41) int64 and the PDM-Closed reference states
    (B, 41, 11) float64 that navsim simulates as proposal 0."""
    t0 = np.array([int(mc["timestamp_us"]) for mc in caches], np.int64)
    knots, queries = navsim_times_us(t0)
    return {
        "knot_us": knots,
        "query_us": queries,
        "reference_states": np.stack([mc["trajectory_states"] for mc in caches]),
    }


__all__ = [
    "MetricCacheError",
    "REQUIRED",
    "check_metric_cache",
    "load_metric_cache",
    "navsim_times_us",
    "reference_poses_local",
    "scene_sizes",
    "to_pdm_arrays",
    "to_pdm_scene",
    "times_and_reference",
]
