"""The semantic facts of a scene as labels, and the twin split's trajectory-defined decisions.

Facts (`cfjax.world.scenes.FACTS`): red_light, closed_exit, hazard, lead_braking. Each scene
stores the labels and, for scoring a plan's *decision* on the twin split:

    yielding families (red_light, hazard, lead_braking):
        decision = "yields"  iff  path length of the plan over its 8 poses < decision_distance,
        where decision_distance is the midpoint of the 4 s path lengths of the fact-aware
        expert and the semantics-blind expert of the pair; correct iff it yields exactly
        where the fact is on (twin_side 1).
    closed_exit:
        decision = the exit the plan heads for: left if its final heading > EXIT_HEADING,
        right if < -EXIT_HEADING, else straight; correct iff it is the exit the scene's PDM
        route takes (the detour where the exit is closed, the command where it is open).

Both twins of a pair have identical model inputs, so a plan that depends on them alone makes
the same decision on both and is correct on at most one: decision accuracy <= 50 %.
"""

from __future__ import annotations

import numpy as np

from cfjax.world.scenes import FACTS, LEFT, LIGHT_RED, RIGHT, SCENE_TYPES, STRAIGHT

EXIT_HEADING = 0.25  # rad
YIELDING = ("red_light", "hazard", "lead_braking")


def _get(batch, name):
    return np.asarray(batch[name])


def fact_labels(batch) -> dict[str, np.ndarray]:
    """FACTS name -> (B,) bool, from a batch or stacked records."""
    return {
        "red_light": _get(batch, "traffic_light") == LIGHT_RED,
        "closed_exit": _get(batch, "closed_exit") >= 0,
        "hazard": _get(batch, "hazard").astype(bool),
        "lead_braking": _get(batch, "lead_braking").astype(bool),
    }


def lead_ahead(batch) -> np.ndarray:
    """(B,) bool: a moving vehicle ahead in the ego lane at t = 0 (|y| < 1.2 m, 3 < x < 60 m,
    speed > 0.3 m/s) -- visible in the BEV and the agents' history."""
    box = _get(batch, "agent_history_box")[..., 3, :]  # (B, A, 5) at t = 0
    speed = np.hypot(*np.moveaxis(_get(batch, "agent_velocity")[..., 0, :], -1, 0))
    seen = _get(batch, "agent_history_present")[..., 3] & (_get(batch, "agent_type") == 0)
    ahead = (np.abs(box[..., 1]) < 1.2) & (box[..., 0] > 3.0) & (box[..., 0] < 60.0)
    return np.any(seen & ahead & (speed > 0.3), axis=-1)


def applicable(batch) -> dict[str, np.ndarray]:
    """FACTS name -> (B,) bool: scenes of the kind the fact is drawn in (its probe population),
    decided on what the model sees.

    red_light: junctions with a light (those with both cross arms); closed_exit: every
    junction; hazard: straight and curve roads; lead_braking: straight / curve roads with a
    lead car ahead (`lead_ahead`) and no hazard.
    """
    kind = _get(batch, "scene_type")
    junction = kind == SCENE_TYPES.index("junction")
    road = (kind == SCENE_TYPES.index("straight")) | (kind == SCENE_TYPES.index("curve"))
    return {
        "red_light": junction & (_get(batch, "traffic_light") > 0),
        "closed_exit": junction,
        "hazard": road,
        "lead_braking": road & lead_ahead(batch) & ~_get(batch, "hazard").astype(bool),
    }


def travelled(plans: np.ndarray) -> np.ndarray:
    """Path length [m] from the origin through the poses (..., T, 3)."""
    plans = np.asarray(plans, np.float64)
    xy = np.concatenate([np.zeros(plans.shape[:-2] + (1, 2)), plans[..., :2]], -2)
    return np.linalg.norm(np.diff(xy, axis=-2), axis=-1).sum(-1)


def exit_taken(plans: np.ndarray) -> np.ndarray:
    """Exit (LEFT / STRAIGHT / RIGHT) each plan (..., T, 3) heads for, from its last heading."""
    h = np.asarray(plans)[..., -1, 2]
    return np.where(h > EXIT_HEADING, LEFT, np.where(h < -EXIT_HEADING, RIGHT, STRAIGHT))


def decision_correct(plans: np.ndarray, batch) -> np.ndarray:
    """(B,) bool: the plan's decision fits its twin-split scene (module docstring).

    plans: (B, 8, 3) in the rear-axle frame at t = 0; batch: twin-split scenes (twin_fact,
    twin_side, decision_distance, route_exit). Scenes outside the twin split are False.
    """
    fact = _get(batch, "twin_fact")
    side = _get(batch, "twin_side")
    yields = travelled(plans) < _get(batch, "decision_distance")
    yield_ok = yields == (side == 1)
    exit_ok = exit_taken(plans) == _get(batch, "route_exit")
    closed = fact == FACTS.index("closed_exit")
    return np.where(fact < 0, False, np.where(closed, exit_ok, yield_ok))


def decision_accuracy(plans: np.ndarray, batch) -> dict[str, float]:
    """FACTS name -> share of that family's twin scenes whose decision is correct (NaN if
    the batch holds none); "all" over every twin scene."""
    ok = decision_correct(plans, batch)
    fact = _get(batch, "twin_fact")
    out = {}
    for i, name in enumerate(FACTS):
        m = fact == i
        out[name] = float(ok[m].mean()) if m.any() else float("nan")
    m = fact >= 0
    out["all"] = float(ok[m].mean()) if m.any() else float("nan")
    return out


__all__ = [
    "EXIT_HEADING",
    "YIELDING",
    "fact_labels",
    "applicable",
    "lead_ahead",
    "travelled",
    "exit_taken",
    "decision_correct",
    "decision_accuracy",
]
