"""NAVSIM v1.1 PDM score in JAX: tracker, comfort, geometry, sub-scores, PDMS.

- `pdm_score(scenes, candidates)`: (B, K, 8, 3) candidates -> `PDMResult` of (B, K) arrays.
- `simulate_trajectory` / `interpolate_proposal` / `track_proposal`: NAVSIM's LQR tracker.
- `comfort_signals` / `comfort_checks` / `comfort_score`: Savitzky-Golay comfort.
- `PDMScene` (scene.py): the padded scene geometry (map rings with optional objects for
  holes and MultiPolygons); `PDMScene.from_polygons` / `with_agents` / `stack_scenes` build
  one for the common cases; `recentre` moves it to the ego frame.
- The score's parts: `areas` (ego areas, culling tiers), `collisions` (NC / TTC, agent
  culling), `pdm` (the aggregate), `config` (`PDMConfig`).
"""

from cfjax.metrics.areas import ego_areas_batch, points_in_objects
from cfjax.metrics.collisions import collisions_batch, relative_angle_deg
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
from cfjax.metrics.scene import AgentSpec, MapLayer, ObjectType, PDMScene, stack_scenes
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
    "AgentSpec",
    "collisions_batch",
    "ego_areas_batch",
    "points_in_objects",
    "relative_angle_deg",
    "stack_scenes",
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
