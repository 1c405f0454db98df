"""Turn sampled layouts into stored scenes: ego frame, agents, expert, reference, BEV, caption.

`generate_scene(seed, split, index, config)` is a pure function of its arguments: scene
`index` of a split draws from `np.random.default_rng([seed, split_id, index])`, so the data
set does not depend on how the work is split across processes. A layout whose expert fails a
check (at-fault collision, leaving the drivable area, controls outside the limits) is
redrawn from the same stream, up to `max_attempts` times.

Reference trajectory (PDM-Closed style, REFERENCE.md section 7): IDM at target speeds
{0.2, 0.4, 0.6, 0.8, 1.0} x the route's top limit times lateral offsets {-1, 0, 1} m of the
route centreline (15 candidates, stored as `reference_candidates`). Two selectors:

- "simple" (default, fast): among candidates without an at-fault collision (box overlap on
  the planned poses at 0.1 s) and inside the drivable area, the one with the most progress
  along the route (ties: the smaller offset); if none is clean, the collision-free one with
  the most progress; otherwise the slowest.
- "pdm": the candidate with the best PDM score (`cfjax.world.reference`), as PDM-Closed
  does; far slower (a jitted LQR simulation and scoring of all 15 candidates).
"""

from __future__ import annotations

import copy
import dataclasses

import ml_dtypes
import numpy as np

from cfjax.kinematics.geometry import EGO_WHEELBASE
from cfjax.metrics.scene import NUM_OBSERVATION_STEPS, MapLayer, ObjectType
from cfjax.world import planner
from cfjax.world.bev import BevConfig, render_bev
from cfjax.world.maps import MAX_VERTICES
from cfjax.world.paths import Path, points_to_local, to_local
from cfjax.world.scenes import (
    FACTS,
    SCENE_TYPES,
    AgentSpec,
    Layout,
    sample_layout,
)
from cfjax.world.text import FrozenTextEncoder, caption

SPLITS = {"train": 0, "test": 1, "val": 2, "twin": 3}
TWIN_SPLIT = "twin"  # scene 2i is pair i with its fact on, scene 2i + 1 the same with it off
HISTORY_TIMES = np.array([-1.5, -1.0, -0.5, 0.0])  # s, 2 Hz history (last = now)
FUTURE_TIMES = 0.1 * np.arange(NUM_OBSERVATION_STEPS)  # 0 .. 5 s
CENTERLINE_SPACING = 2.0  # m
REFERENCE_SPEEDS = (0.2, 0.4, 0.6, 0.8, 1.0)
REFERENCE_OFFSETS = (-1.0, 0.0, 1.0)  # m
MAX_PATH_ERROR = 0.5  # m, expert rollout vs its path samples


class GenerationError(RuntimeError):
    """No valid scene after `max_attempts` layouts."""


@dataclasses.dataclass(frozen=True)
class WorldConfig:
    """What a data set is generated with (stored in every shard's header)."""

    bev: BevConfig = BevConfig()
    vlm_dim: int = 64  # 1536 matches the ReCogDrive cache width
    vlm_layers: int = 2
    vlm_heads: int = 4
    encoder_seed: int = 0
    max_attempts: int = 50
    reference_selector: str = "simple"  # or "pdm" (cfjax.world.reference)
    # Facts the twin split cycles through (pair i differs in twin_facts[i % len]).
    twin_facts: tuple[str, ...] = FACTS

    def __post_init__(self):
        facts = self.twin_facts
        if isinstance(facts, str) or not isinstance(facts, (tuple, list)) or not facts:
            raise ValueError(f"WorldConfig.twin_facts: {facts!r}, wanted a non-empty tuple of "
                             f"facts from {FACTS}")  # fmt: skip
        object.__setattr__(self, "twin_facts", tuple(facts))
        for fact in facts:
            if fact not in FACTS:
                raise ValueError(
                    f"WorldConfig.twin_facts: {fact!r} has no twin (a twin differs from its "
                    f"pair in one semantic fact the BEV does not show); choose from {FACTS}"
                )
        if len(set(facts)) != len(facts):
            raise ValueError(f"WorldConfig.twin_facts: {facts!r} repeats a fact")
        if self.reference_selector not in ("simple", "pdm"):
            raise ValueError(
                f"WorldConfig.reference_selector: {self.reference_selector!r}, wanted "
                "'simple' or 'pdm'"
            )
        bev = self.bev
        if not (isinstance(bev.size, int) and bev.size >= 1):
            raise ValueError(f"WorldConfig.bev.size: {bev.size!r}, wanted pixels per side >= 1")
        if not (np.isfinite(bev.resolution) and bev.resolution > 0):
            raise ValueError(
                f"WorldConfig.bev.resolution: {bev.resolution!r}, wanted metres per pixel > 0"
            )
        if not np.isfinite(bev.behind):
            raise ValueError(f"WorldConfig.bev.behind: {bev.behind!r}, wanted finite metres")
        for name in ("vlm_dim", "vlm_heads", "vlm_layers", "max_attempts"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"WorldConfig.{name}: {value!r}, wanted an integer >= 1")
        if self.vlm_dim % self.vlm_heads or self.vlm_dim % 2:
            raise ValueError(
                f"WorldConfig.vlm_dim: {self.vlm_dim} is not an even multiple of vlm_heads "
                f"{self.vlm_heads} (the text encoder splits the width over its heads and "
                "pairs sine / cosine positions)"
            )

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> WorldConfig:
        d = dict(d)
        d["bev"] = BevConfig(**d["bev"])
        if "twin_facts" in d:
            d["twin_facts"] = tuple(d["twin_facts"])
        return cls(**d)

    def encoder(self) -> FrozenTextEncoder:
        return FrozenTextEncoder(self.vlm_dim, self.vlm_layers, self.vlm_heads,
                                 seed=self.encoder_seed)  # fmt: skip


def _agent_track(spec: AgentSpec, times: np.ndarray, ego_track) -> tuple[np.ndarray, ...]:
    """Map-frame box (T, 5), velocity (T, 2), present (T,) of one agent at `times`."""
    if spec.follow_lag is not None:
        t_ego, s_ego, v_ego = ego_track
        t = times - spec.follow_lag
        s = np.interp(t, t_ego, s_ego, left=np.nan) - spec.follow_gap
        v = np.interp(t, t_ego, v_ego)
        early = t < t_ego[0]
        s = np.where(early, s_ego[0] + v_ego[0] * (t - t_ego[0]) - spec.follow_gap, s)
        v = np.where(early, v_ego[0], v)
    else:
        t = times
        tau_max = (spec.v0 - spec.v_min) / spec.decel if spec.decel > 0 else 0.0
        after = np.clip(t - spec.t_brake, 0.0, None) if np.isfinite(spec.t_brake) else 0.0 * t
        tau = np.minimum(after, tau_max)
        s = (
            spec.s0
            + spec.v0 * np.minimum(t, spec.t_brake)
            + spec.v0 * tau
            - 0.5 * spec.decel * tau**2
            + spec.v_min * (after - tau)
        )
        v = spec.v0 - spec.decel * tau
    present = (s >= 0.0) & (s <= spec.path.length)
    pose = spec.path.sample(s)
    box = np.concatenate([pose, np.broadcast_to([spec.length, spec.width], (len(times), 2))], -1)
    vel = v[:, None] * np.stack([np.cos(pose[:, 2]), np.sin(pose[:, 2])], -1)
    return box, vel, present


def _agents_to_ego(tracks, origin):
    boxes = np.stack([t[0] for t in tracks])
    vels = np.stack([t[1] for t in tracks])
    present = np.stack([t[2] for t in tracks])
    local = to_local(boxes[..., :3], origin)
    c, s = np.cos(origin[2]), np.sin(origin[2])
    vel = np.stack([c * vels[..., 0] + s * vels[..., 1], -s * vels[..., 0] + c * vels[..., 1]], -1)
    return np.concatenate([local, boxes[..., 3:]], -1), vel, present


def _ego_speeds(poses: np.ndarray, dt: float = 0.1) -> np.ndarray:
    """Speeds (R, T) from consecutive rear-axle positions (R, T, 3), row 0 = origin."""
    d = np.linalg.norm(np.diff(poses[..., :2], axis=-2), axis=-1) / dt
    return np.concatenate([d[..., :1], d], -1)


def _plan(lay: Layout, route: Path, box, vel, present, v0, a0):
    """IDM rows: row 0 is the expert, rows 1.. the reference candidates."""
    tracks = planner.project_tracks(route, box, vel, present)
    offsets = [lay.expert_offset] + [
        np.full(route.s.shape, o) for o in REFERENCE_OFFSETS for _ in REFERENCE_SPEEDS
    ]
    top = float(lay.limit.max())
    targets = np.array([np.inf] + [f * top for _ in REFERENCE_OFFSETS for f in REFERENCE_SPEEDS])
    by_offset = {o: planner.speed_envelope(route, np.full(route.s.shape, o), lay.limit)
                 for o in REFERENCE_OFFSETS}  # fmt: skip
    envelopes = [planner.speed_envelope(route, offsets[0], lay.limit)] + [
        by_offset[o] for o in REFERENCE_OFFSETS for _ in REFERENCE_SPEEDS
    ]
    s, v = planner.idm_rollout(
        route, np.stack(offsets), targets, np.stack(envelopes), tracks, v0, a0, lay.s_ego,
        lay.stop_s,
    )  # fmt: skip
    return offsets, s, v


def _check(poses8: np.ndarray, box, present, drivable) -> tuple[np.ndarray, np.ndarray]:
    """(collided, off_road) per row of 8-pose trajectories (R, 8, 3) over 41 steps."""
    fine = planner.resample_poses(poses8, 41)
    speed = _ego_speeds(fine)
    collided = planner.at_fault_collisions(fine, speed, box[:, :41], present[:, :41])
    off = planner.off_drivable(fine, drivable)
    return collided, off


ANTICIPATION = 1.0  # s: planners see a braking car's brake lights, i.e. its state this much later


def _raster_overlap(box: np.ndarray, bev: BevConfig) -> np.ndarray:
    """Boxes (..., 5) in the ego frame whose bounding box meets the raster (grown by one
    pixel, more than the renderer's half-pixel inflation)."""
    corners = planner.box_corners(box)
    lo, hi = corners.min(-2), corners.max(-2)
    x0, x1, y0, y1 = bev.extent
    pad = bev.resolution
    return (
        (hi[..., 0] > x0 - pad)
        & (lo[..., 0] < x1 + pad)
        & (hi[..., 1] > y0 - pad)
        & (lo[..., 1] < y1 + pad)
    )


def _history_visible(spec: AgentSpec, origin, bev: BevConfig) -> bool:
    box, _, present = _agents_to_ego([_agent_track(spec, HISTORY_TIMES, None)], origin)
    return bool(np.any(_raster_overlap(box[0], bev) & present[0]))


def _place_hidden(lay: Layout, origin, cfg: WorldConfig, blind: dict | None) -> bool:
    """Put the fact's hidden agents outside the raster at t <= 0: shift a hazard ahead;
    time red-light cross traffic to meet the blind expert where it crosses the cross lane.
    Returns False when a hazard cannot be hidden."""
    static = [a for a in lay.agents if a.hidden]
    for _ in range(20):
        if not any(_history_visible(a, origin, cfg.bev) for a in static):
            break
        for a in static:
            a.s0 += 4.0
        lay.hazard_distance += 4.0
    else:
        return False
    if static:
        lay.semantics["hazard_distance"] = lay.hazard_distance
    if not lay.cross_paths or blind is None:
        return True
    # The car is where the blind ego's front bumper crosses its lane: a front collision,
    # at fault under the PDM score.
    front = blind["fine"][:, :2] + planner.EGO_FRONT * np.stack(
        [np.cos(blind["fine"][:, 2]), np.sin(blind["fine"][:, 2])], -1
    )
    for path, speed in lay.cross_paths:
        local = path.transform(origin)
        s_k, lat_k = local.project(front)
        near = np.nonzero(np.abs(lat_k) < 0.6)[0]
        if near.size == 0:
            continue
        k = int(near[0])
        t_c, s_conf = FUTURE_TIMES[k], float(s_k[k])
        car = AgentSpec(path, 0.0, float(speed), ObjectType.VEHICLE, 4.6, 1.9, hidden=True)
        for v in np.arange(speed, 20.0, 1.0):
            car.v0, car.s0 = float(v), s_conf - float(v) * t_c
            if not _history_visible(car, origin, cfg.bev):
                break
        else:
            car.v0 = float(speed)
            while _history_visible(car, origin, cfg.bev) and car.s0 > 0.0:
                car.s0 -= 2.0
        if car.s0 > 0.0:
            lay.agents.append(car)
    return True


def _try_layout(lay: Layout, cfg: WorldConfig, blind: dict | None = None, render: bool = True):
    origin = lay.route.sample(np.array([lay.s_ego]))[0]
    # A uniform 0.5 m grid along the route (the IDM indexes it directly).
    route = lay.route.slice(0.0, lay.route.length).transform(origin)
    lay.limit = np.interp(route.s, lay.route.s, lay.limit)
    lay.expert_offset = np.interp(route.s, lay.route.s, lay.expert_offset)
    if not _place_hidden(lay, origin, cfg, blind):
        return None
    all_polygons = [points_to_local(p, origin) for p in lay.map.polygons]
    all_layers = np.array(lay.map.layers, np.int64)
    keep = [i for i in range(len(all_polygons)) if i not in lay.removed]
    polygons = [all_polygons[i] for i in keep]
    layers = all_layers[keep]
    on_route = np.array(lay.map.on_route)[keep]
    drivable_layers = (int(MapLayer.ROADBLOCK), int(MapLayer.INTERSECTION))
    drivable = [p for p, layer in zip(polygons, layers) if layer in drivable_layers]
    times = np.concatenate([HISTORY_TIMES, FUTURE_TIMES])
    scripted = [a for a in lay.agents if a.follow_lag is None]
    followers = [a for a in lay.agents if a.follow_lag is not None]
    v0, a0 = float(lay.v0), float(lay.a0)
    if scripted:
        box, vel, present = _agents_to_ego([_agent_track(a, times, None) for a in scripted], origin)
        plan_box, plan_vel, plan_present = box.copy(), vel.copy(), present.copy()
        for i, a in enumerate(scripted):
            if np.isfinite(a.t_brake):
                seen = _agents_to_ego([_agent_track(a, times + ANTICIPATION, None)], origin)
                plan_box[i], plan_vel[i], plan_present[i] = seen[0][0], seen[1][0], seen[2][0]
    else:
        box, vel, present = np.zeros((0, 55, 5)), np.zeros((0, 55, 2)), np.zeros((0, 55), bool)
        plan_box, plan_vel, plan_present = box, vel, present
    fut = slice(4, None)
    offsets, s, v = _plan(lay, route, plan_box[:, fut], plan_vel[:, fut], plan_present[:, fut],
                          v0, a0)  # fmt: skip

    # Expert: 10 samples at 0.5 s of row 0, made reachable by the Chain's integrator.
    cache: dict = {}
    samples, speeds = planner.row_poses(route, offsets[0], s[0, 5::5], v[0, 5::5])
    samples = to_local(samples, np.zeros(3))
    expert10, controls = planner.unicycle_from_samples(samples, speeds, v0)
    if np.max(np.linalg.norm(expert10[:, :2] - samples[:, :2], axis=-1)) > MAX_PATH_ERROR:
        return None
    if np.any(controls[:8, 0] < planner.ACCEL_LIMITS[0]) or np.any(
        controls[:8, 0] > planner.ACCEL_LIMITS[1]
    ):
        return None
    if np.any(np.abs(controls[:8, 1]) > planner.YAW_RATE_LIMIT):
        return None
    fine = planner.row_poses(route, offsets[0], s[0], v[0])[0]

    if followers:
        ego_track = (FUTURE_TIMES, s[0], v[0])
        # Followers replay the ego track in the map frame (route arc length is frame-free).
        f_tracks = [_agent_track(a, times, ego_track) for a in followers]
        fb, fv, fp = _agents_to_ego(f_tracks, origin)
        box = np.concatenate([box, fb])
        vel = np.concatenate([vel, fv])
        present = np.concatenate([present, fp])
        scripted = scripted + followers

    collided, off = _check(expert10[None, :8], box[:, fut], present[:, fut], drivable)
    if collided[0] or off[0]:
        return None

    # Reference: PDM-Closed-style candidates with the simple selector (module docstring).
    ref_poses = np.stack(
        [planner.row_poses(route, offsets[r], s[r, 5:41:5], v[r, 5:41:5], cache)[0]
         for r in range(1, len(offsets))]
    )  # fmt: skip
    ref_collided, ref_off = _check(ref_poses, box[:, fut], present[:, fut], drivable)
    prog = planner.progress(route, ref_poses)
    abs_off = np.array([abs(o) for o in REFERENCE_OFFSETS for _ in REFERENCE_SPEEDS])
    clean = ~ref_collided & ~ref_off
    if clean.any():
        key = np.where(clean, prog - 1e-3 * abs_off, -np.inf)
    elif (~ref_collided).any():
        key = np.where(~ref_collided, prog - 1e-3 * abs_off, -np.inf)
    else:
        key = -prog
    reference = ref_poses[int(np.argmax(key))]

    kappa0 = float(np.interp(lay.s_ego, route.s, np.gradient(np.unwrap(route.heading)) / 0.5))
    initial_state = np.zeros(11)
    initial_state[3], initial_state[5] = v0, a0
    initial_state[7] = np.arctan(EGO_WHEELBASE * kappa0)
    initial_state[9] = v0 * kappa0
    command = np.zeros(4)
    command[lay.command] = 1.0
    ego_status = np.concatenate([np.zeros(3), [v0, 0.0, a0, 0.0], command])

    n_c = max(int(np.ceil(route.length / CENTERLINE_SPACING)), 1) + 1
    centerline = route.sample(np.linspace(0.0, route.length, n_c))
    types = np.array([int(a.kind) for a in scripted], np.int64)
    bev = None
    if render:
        # The raster is drawn from the map the navigation knows (stale where an exit is
        # closed) and the agents seen at t <= 0.
        flags = np.array(lay.bev_on_route if lay.bev_on_route is not None else lay.map.on_route)
        bev = render_bev(cfg.bev, all_polygons, all_layers, flags, box[:, :4], present[:, :4],
                         types)  # fmt: skip
    return dict(
        polygons=polygons,
        layers=layers,
        on_route=on_route,
        lanes=[points_to_local(lane.path.points[::4], origin) for lane in lay.map.lanes],
        centerline=centerline,
        agent_box=box,
        agent_velocity=vel,
        agent_present=present,
        agent_type=types,
        agent_is_dynamic=np.array([a.dynamic for a in scripted], bool),
        expert=expert10[:8],
        expert_long=planner.long_target(expert10),
        reference=reference,
        reference_candidates=ref_poses,
        initial_state=initial_state,
        ego_status=ego_status,
        bev=bev,
        fine=fine,
    )


def travelled(poses: np.ndarray) -> np.ndarray:
    """Path length [m] from the origin through poses (..., T, 3)."""
    xy = np.concatenate([np.zeros(poses.shape[:-2] + (1, 2)), poses[..., :2]], -2)
    return np.linalg.norm(np.diff(xy, axis=-2), axis=-1).sum(-1)


def _draw(seed: int, split: str, index: int, cfg: WorldConfig, family: str | None,
          family_on: bool | None):  # fmt: skip
    """Plan a scene and its semantics-off version from the same visible draws.

    family None: facts as drawn; returns ((lay, geo), (lay_off, geo_off), attempts), the
    second equal to the first when no fact is on. family set: a scene type the fact occurs
    in, the family fact forced on (family_on) or off, every other fact off.
    """
    rng = np.random.default_rng([seed, SPLITS[split], index])
    tries = 0
    attempts = 0
    while True:
        if attempts == cfg.max_attempts or tries == 4 * cfg.max_attempts:
            raise GenerationError(
                f"scene {split}/{index} (seed {seed}): no valid layout in {attempts} tries"
            )
        tries += 1
        state = copy.deepcopy(rng.bit_generator.state)
        sem_key = [seed, SPLITS[split], index, 1, tries]
        overrides = None
        if family is not None:
            overrides = dict.fromkeys(FACTS, False)
            overrides[family] = bool(family_on)
        lay = sample_layout(rng, np.random.default_rng(sem_key), overrides, family)
        if family is not None and family_on and not lay.facts[family]:
            continue  # the drawn layout cannot hold the fact (e.g. no lead car)
        attempts += 1
        on = any(lay.facts.values())
        if not on:
            geo = _try_layout(lay, cfg)
            if geo is not None:
                return (lay, geo), (lay, geo), attempts
            continue
        twin_rng = np.random.Generator(type(rng.bit_generator)())
        twin_rng.bit_generator.state = state
        lay_off = sample_layout(twin_rng, np.random.default_rng(sem_key),
                                dict.fromkeys(FACTS, False), family)  # fmt: skip
        geo_off = _try_layout(lay_off, cfg)
        if geo_off is None:
            continue
        geo = _try_layout(lay, cfg, blind=geo_off, render=False)
        if geo is None:
            continue
        geo["bev"] = geo_off["bev"]
        return (lay, geo), (lay_off, geo_off), attempts


def _decision_distance(geo: dict, geo_off: dict) -> float:
    """Midpoint of the 4 s path lengths of the fact-aware and the blind expert [m]."""
    return float(0.5 * (travelled(geo["expert"]) + travelled(geo_off["expert"])))


def generate_scene(seed: int, split: str, index: int, cfg: WorldConfig) -> dict:
    """One scene as a dict of numpy arrays (the shard record, without `vlm_hidden`).

    The twin split's scene 2i / 2i + 1 is pair i with fact `cfg.twin_facts[i % len]` on /
    off (`generate_twins`). Raises GenerationError if no layout passes the expert checks in
    `cfg.max_attempts`.
    """
    if split not in SPLITS:
        raise ValueError(f"generate_scene: split {split!r} is not one of {sorted(SPLITS)}")
    if split == TWIN_SPLIT:
        return generate_twins(seed, index // 2, cfg)[index % 2]
    (lay, geo), (lay_off, geo_off), attempts = _draw(seed, split, index, cfg, None, None)
    rng = np.random.default_rng([seed, SPLITS[split], index, 2])
    text = caption(lay.semantics, lay.scene_type, lay.command, lay.route_exit, rng)
    extra = dict(expert_blind=geo_off["expert"], decision_distance=-1.0)
    if any(lay.facts.values()):
        extra["decision_distance"] = _decision_distance(geo, geo_off)
    return to_record(geo, lay, index, attempts, text, cfg, **extra)


def generate_twins(seed: int, pair: int, cfg: WorldConfig) -> tuple[dict, dict]:
    """Twin pair `pair`: (fact on, fact off) records with identical BEV raster and ego
    status, differing in the fact `cfg.twin_facts[pair % len]` (scene ids 2 pair, 2 pair + 1).
    """
    family = cfg.twin_facts[pair % len(cfg.twin_facts)]
    (lay, geo), (lay_off, geo_off), attempts = _draw(seed, TWIN_SPLIT, pair, cfg, family, True)
    out = []
    dd = _decision_distance(geo, geo_off)
    for side, (ly, g) in enumerate(((lay, geo), (lay_off, geo_off))):
        rng = np.random.default_rng([seed, SPLITS[TWIN_SPLIT], pair, 2])
        text = caption(ly.semantics, ly.scene_type, ly.command, ly.route_exit, rng)
        rec = to_record(g, ly, 2 * pair + side, attempts, text, cfg,
                        expert_blind=geo_off["expert"], decision_distance=dd)  # fmt: skip
        rec["twin_id"] = np.array(pair, np.int32)
        rec["twin_fact"] = np.array(FACTS.index(family), np.int8)
        rec["twin_side"] = np.array(1 - side, np.int8)
        out.append(rec)
    return out[0], out[1]


def to_record(geo: dict, lay: Layout, index: int, attempts: int, text: str, cfg: WorldConfig,
              expert_blind: np.ndarray | None = None, decision_distance: float = -1.0):  # fmt: skip
    """Flatten a planned scene into the schema's arrays (see `cfjax.data.schema`)."""
    polys = geo["polygons"]
    if any(len(p) > MAX_VERTICES for p in polys):
        raise GenerationError(f"scene {index}: a polygon has more than {MAX_VERTICES} vertices")
    lanes = geo["lanes"]
    sem = lay.semantics
    f32 = np.float32
    blind = geo["expert"] if expert_blind is None else expert_blind
    return {
        "scene_id": np.array(index, np.int64),
        "scene_type": np.array(SCENE_TYPES.index(lay.scene_type), np.int8),
        "command": np.array(lay.command, np.int8),
        "attempts": np.array(attempts, np.int16),
        "ego_status": geo["ego_status"].astype(f32),
        "initial_state": geo["initial_state"].astype(f32),
        "expert": geo["expert"].astype(f32),
        "expert_long": geo["expert_long"].astype(f32),
        "expert_blind": np.asarray(blind).astype(f32),
        "reference": geo["reference"].astype(f32),
        "reference_candidates": geo["reference_candidates"].astype(f32),
        "bev": np.packbits(geo["bev"].reshape(geo["bev"].shape[0], -1), axis=-1),
        "polygon_vertices": np.concatenate(polys).astype(f32),
        "polygon_num_vertices": np.array([len(p) for p in polys], np.int32),
        "polygon_layer": geo["layers"].astype(np.int8),
        "polygon_on_route": geo["on_route"].astype(bool),
        "lane_points": np.concatenate(lanes).astype(f32),
        "lane_num_points": np.array([len(p) for p in lanes], np.int32),
        "centerline": geo["centerline"].astype(f32),
        "agent_box": geo["agent_box"][:, 4:].astype(f32),
        "agent_velocity": geo["agent_velocity"][:, 4:].astype(f32),
        "agent_present": geo["agent_present"][:, 4:].astype(bool),
        "agent_history_box": geo["agent_box"][:, :4].astype(f32),
        "agent_history_present": geo["agent_present"][:, :4].astype(bool),
        "agent_type": geo["agent_type"].astype(np.int8),
        "agent_is_dynamic": geo["agent_is_dynamic"].astype(bool),
        "agent_id": np.arange(len(geo["agent_type"]), dtype=np.int32),
        "traffic_light": np.array(sem.get("traffic_light", 0), np.int8),
        "closed_exit": np.array(sem.get("closed_exit", -1), np.int8),
        "route_exit": np.array(lay.route_exit, np.int8),
        "stop_distance": np.array(lay.stop_distance, f32),
        "hazard": np.array(bool(sem.get("hazard", False))),
        "hazard_distance": np.array(sem.get("hazard_distance", -1.0), f32),
        "construction": np.array(bool(sem.get("construction", False))),
        "lead_braking": np.array(bool(sem.get("lead_braking", False))),
        "lane_change": np.array(sem.get("lane_change", 0), np.int8),
        "speed_limit": np.array(sem.get("speed_limit", 0.0), f32),
        "decision_distance": np.array(decision_distance, f32),
        "twin_id": np.array(-1, np.int32),
        "twin_fact": np.array(-1, np.int8),
        "twin_side": np.array(-1, np.int8),
        "caption": np.frombuffer(text.encode("utf-8"), np.uint8).copy(),
    }


def generate_scenes(
    seed: int, split: str, indices, cfg: WorldConfig, encoder: FrozenTextEncoder | None = None
) -> list[dict]:
    """Scenes `indices` of a split, with VLM stand-in hidden states (bfloat16, unpadded).

    Captions are encoded one at a time, so a scene's hidden states are bit-identical however
    the indices are grouped into shards or workers. In the twin split both scenes of a pair
    come from one planning pass.
    """
    encoder = encoder or cfg.encoder()
    if split == TWIN_SPLIT:
        pairs: dict[int, tuple[dict, dict]] = {}
        records = []
        for i in indices:
            i = int(i)
            if i // 2 not in pairs:
                pairs[i // 2] = generate_twins(seed, i // 2, cfg)
            records.append(pairs[i // 2][i % 2])
    else:
        records = [generate_scene(seed, split, int(i), cfg) for i in indices]
    for r in records:
        (h,) = encoder.encode([r["caption"].tobytes().decode("utf-8")])
        r["vlm_hidden"] = h.astype(ml_dtypes.bfloat16)
    if cfg.reference_selector == "pdm" and records:
        from cfjax.world.reference import select_reference_pdm

        select_reference_pdm(records, candidate_offsets(), cfg.bev.size)
    return records


def candidate_offsets() -> np.ndarray:
    """Lateral offset [m] of each of the 15 reference candidates, in stored order."""
    return np.array([o for o in REFERENCE_OFFSETS for _ in REFERENCE_SPEEDS])


__all__ = [
    "SPLITS",
    "WorldConfig",
    "GenerationError",
    "generate_scene",
    "generate_scenes",
    "generate_twins",
    "travelled",
    "candidate_offsets",
    "to_record",
]
