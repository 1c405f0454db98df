"""Evaluation: PDMS and every sub-score on a test split, as NAVSIM reports them.

NAVSIM's benchmark number is the mean over scenes of each scene's PDMS (and likewise for each
sub-score), with one submitted trajectory per scene. `score_trajectories` scores a batch of
chosen trajectories with the JAX PDM score; `summarize` averages over scenes; `write_report`
writes `eval.json` and `eval.md` into the run folder.
"""

from __future__ import annotations

import json
import pathlib
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from cfjax.metrics.pdm import pdm_score
from cfjax.metrics.scene import PDMScene

SUBSCORES = ("pdms", "nc", "dac", "ttc", "ep", "comfort", "ddc")
_LABELS = {
    "pdms": "PDMS",
    "nc": "NC",
    "dac": "DAC",
    "ttc": "TTC",
    "ep": "EP",
    "comfort": "C",
    "ddc": "DDC",
}


def constant_velocity(ego_status: Float[Array, "B 11"], dt: float = 0.5, num_poses: int = 8):
    """The constant-velocity baseline: keep speed |(vx, vy)| and heading for 4 s. (B, 8, 3)."""
    speed = jnp.linalg.norm(ego_status[:, 3:5], axis=-1)
    t = dt * jnp.arange(1, num_poses + 1, dtype=ego_status.dtype)
    x = speed[:, None] * t[None]
    return jnp.stack([x, jnp.zeros_like(x), jnp.zeros_like(x)], -1)


@jax.jit
def _score_one(scenes: PDMScene, trajectories: Float[Array, "B 8 3"]) -> dict[str, Array]:
    result = pdm_score(scenes, trajectories[:, None])
    return {name: getattr(result, name)[:, 0] for name in SUBSCORES}


def score_trajectories(
    scenes: PDMScene, trajectories: Float[Array, "B 8 3"]
) -> dict[str, np.ndarray]:
    """Every sub-score (B,) of one chosen trajectory per scene."""
    return {k: np.asarray(v) for k, v in _score_one(scenes, trajectories).items()}


def summarize(per_scene: Mapping[str, np.ndarray]) -> dict[str, float]:
    """Mean over scenes of each sub-score, plus the number of scenes."""
    out = {k: float(np.mean(per_scene[k])) for k in SUBSCORES}
    out["num_scenes"] = int(len(per_scene["pdms"]))
    return out


def markdown_table(results: Mapping[str, Mapping[str, float]]) -> str:
    """Methods as rows, PDMS and sub-scores (in %) as columns."""
    head = "| method | " + " | ".join(_LABELS[k] for k in SUBSCORES) + " | scenes |"
    rule = "|---|" + "---:|" * (len(SUBSCORES) + 1)
    rows = [
        f"| {name} | "
        + " | ".join(f"{100 * r[k]:.2f}" for k in SUBSCORES)
        + f" | {r.get('num_scenes', '')} |"
        for name, r in results.items()
    ]
    return "\n".join([head, rule, *rows])


def write_report(folder: str | pathlib.Path, results: Mapping[str, Mapping[str, float]]) -> str:
    """Write eval.json and eval.md (the Markdown table); returns the table."""
    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "eval.json").write_text(json.dumps(results, indent=2))
    table = markdown_table(results)
    (folder / "eval.md").write_text(table + "\n")
    return table
