"""NAVSIM v1.1 PDM score in JAX: tracker, comfort, geometry, sub-scores, PDMS.

- `pdm_score(scenes, candidates)`: (B, K, 8, 3) candidates -> `PDMResult` of (B, K) arrays.
- `simulate_trajectory` / `interpolate_proposal` / `track_proposal`: NAVSIM's LQR tracker.
- `comfort_signals` / `comfort_checks` / `comfort_score`: Savitzky-Golay comfort.
- `PDMScene` (scene.py): the padded scene geometry; `recentre` moves it to the ego frame.
"""

from cfjax.metrics.comfort import comfort_checks, comfort_score, comfort_signals
from cfjax.metrics.geometry import (
    boxes_intersect,
    points_in_polygons,
    project_onto_polyline,
    segment_intersects_box,
)
from cfjax.metrics.pdm import (
    PDMConfig,
    PDMResult,
    check_pdm_inputs,
    combine_scores,
    driving_direction_compliance,
    ego_areas,
    ego_areas_culled,
    no_at_fault_collision,
    pdm_score,
    pdm_score_states,
    proposal_metrics,
    recentre,
    time_to_collision,
)
from cfjax.metrics.scene import MapLayer, ObjectType, PDMScene
from cfjax.metrics.tracker import (
    TrackerParams,
    compose_poses,
    fit_profiles,
    interpolate_proposal,
    lqr_command,
    simulate_trajectory,
    track_proposal,
)

__all__ = [
    "comfort_checks",
    "comfort_score",
    "comfort_signals",
    "boxes_intersect",
    "points_in_polygons",
    "project_onto_polyline",
    "segment_intersects_box",
    "PDMConfig",
    "PDMResult",
    "check_pdm_inputs",
    "combine_scores",
    "driving_direction_compliance",
    "ego_areas",
    "ego_areas_culled",
    "no_at_fault_collision",
    "pdm_score",
    "pdm_score_states",
    "proposal_metrics",
    "recentre",
    "time_to_collision",
    "MapLayer",
    "ObjectType",
    "PDMScene",
    "TrackerParams",
    "compose_poses",
    "fit_profiles",
    "interpolate_proposal",
    "lqr_command",
    "simulate_trajectory",
    "track_proposal",
]
