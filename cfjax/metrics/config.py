"""`PDMConfig`: the PDM scorer's constants and the performance settings of its culls."""

from __future__ import annotations

import dataclasses

from cfjax.metrics.tracker import TrackerParams


@dataclasses.dataclass(frozen=True)
class PDMConfig:
    """Scorer constants; the defaults are NAVSIM v1.1's `PDMScorerConfig`.

    `nan_relative_angle`: nuPlan's relative angle of an agent, as computed: arccos of the dot
    product of the heading and the unit vector to the agent, which can round to
    1.0000000000000002 for an agent exactly on the ego's heading line. arccos is then NaN
    and the agent is neither ahead nor behind: for TTC it goes onto the ignore list for good
    outside a risky area (TTC = 1 where a robust angle gives 0), for NC it is not behind.
    NAVSIM scores this way, so it is the default; False clips the dot product to [-1, 1].
    """

    tracker: TrackerParams = TrackerParams()
    weight_progress: float = 5.0
    weight_ttc: float = 5.0
    weight_comfort: float = 2.0
    weight_ddc: float = 0.0
    collision_stopped_speed: float = 5e-2  # m/s, <= is stopped (ego and track)
    ttc_stopped_speed: float = 5e-3  # m/s, < skips TTC
    ttc_future_steps: tuple[int, ...] = (0, 3, 6, 9)
    progress_threshold: float = 5.0  # m, strict >
    ddc_horizon_steps: int = 10
    ddc_compliance: float = 2.0  # m
    ddc_violation: float = 6.0  # m
    ahead_deg: float = 30.0
    behind_deg: float = 150.0
    static_collision_score: float = 0.5
    nan_relative_angle: bool = True
    # Performance only (results are exact either way, see `areas.ego_areas_batch`): per
    # window of 41 / cull_windows steps, the polygon rings tested after the bounding-box cull
    # and, of rings tested whole, the edges tested after the edge cull (`areas._window_areas`:
    # those that can meet a window point's crossing ray); None tests every ring / every edge
    # of those. Windows over budget are redone with the second-chance budget,
    # second_chance_fraction of the windows per pass (one pass where that many suffice).
    # The edge cull halves the world scenes' area test: of a window's 8 x 20 ring edges,
    # 15 are kept on average (2 windows in 1,000 keep more than 48).
    polygons_per_window: int | None = 8
    edges_per_window: int | None = 48
    cull_windows: int = 4
    # Rings of more than 32 edges (NAVSIM's) are cut into chunks of `chunk_edges` edges
    # instead: the tiers test only the chunks that can meet a window point's crossing ray or
    # hold one, at most chunks_per_window (second tier: second_chance_chunks) per window
    # (`areas._pick_chunks`). With chunks_per_window None they are tested whole like short
    # rings, with the edge budgets.
    chunk_edges: int = 8
    chunks_per_window: int | None = 40
    second_chance_polygons: int = 16
    second_chance_edges: int | None = None
    second_chance_chunks: int = 128
    second_chance_fraction: float = 0.05
    # NC / TTC test only the agents that can meet a proposal of the scene, this many per scene
    # per pass (one pass where that many suffice; None: every agent at once); see
    # `collisions.collisions_batch`.
    agents_per_scene: int | None = 8
