"""The PDM score against PDM-Closed's 41 stored reference states (a NAVSIM metric cache's
`trajectory_states`), as the online scorer targets and the evaluation use on packed sets.

navsim tracks those 41 states as its proposal 0; simulating only the 8 reference poses (the
synthetic world's reference) moves the reference's progress and so every candidate's EP.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import FIXTURES

from cfjax.metrics import pdm_score
from cfjax.navsim.metric_cache import load_metric_cache, times_and_reference, to_pdm_scene
from cfjax.training.objectives import pdm_targets

ROOT = FIXTURES / "navsim_bridge"
SCENES = ("shared_038_junction_hole", "shared_036_merge_multipolygon", "shared_001")


@pytest.fixture(scope="module")
def fixture():
    if not (ROOT / "navsim_scores.npz").exists():
        pytest.skip(f"fixture {ROOT} not available")
    with np.load(ROOT / "navsim_scores.npz", allow_pickle=False) as z:
        scores = {k: z[k] for k in z.files}
    names = [str(n) for n in scores["scene_name"]]
    rows = [next(i for i, n in enumerate(names) if n.startswith(s)) for s in SCENES]
    caches = [load_metric_cache(ROOT / "metric_cache" / f"{scores['token'][i]}.npz")
              for i in rows]  # fmt: skip
    return {k: v[rows] if v.shape[:1] == (len(names),) else v for k, v in scores.items()}, caches


@pytest.fixture(scope="module")
def targets(fixture):
    """pdm_targets (one jitted program, float64) with the 41 states, and with a NaN in the
    second scene's states."""
    scores, caches = fixture
    with jax.enable_x64(True):
        scene = jax.tree.map(jnp.asarray, to_pdm_scene(caches))
        reference = np.asarray(times_and_reference(caches)["reference_states"])
        batch = {f.name: getattr(scene, f.name) for f in dataclasses.fields(scene)}
        batch = {k: v for k, v in batch.items() if v is not None}
        candidates = jnp.asarray(scores["candidate_poses"], jnp.float64)
        bad = reference.copy()
        bad[1, 7, 0] = np.nan
        run = jax.jit(pdm_targets)
        good = run({**batch, "reference_states": jnp.asarray(reference)}, candidates)
        voided = run({**batch, "reference_states": jnp.asarray(bad)}, candidates)
        return scene, candidates, bad, np.asarray(good), np.asarray(voided)


def test_targets_read_the_41_reference_states_and_match_navsim(fixture, targets):
    scores, _ = fixture
    good = targets[3]
    ep, want = good[..., 2], scores["ego_progress"]
    # Ideal 0.5 s / 0.1 s times here (navsim's own microsecond grid differs by < 1 ms). With
    # the 8 reference poses simulated instead, EP moved by up to 3.4e-3 on the fixture.
    assert np.abs(ep - want).max() <= 1e-6, np.abs(ep - want).max()
    for col, name in enumerate(("no_at_fault_collisions", "drivable_area_compliance")):
        np.testing.assert_array_equal(good[..., col], scores[name])
    np.testing.assert_array_equal(good[..., 4], scores["comfort"])


def test_non_finite_reference_states_are_named_outside_jit_and_void_their_scene(targets):
    scene, candidates, bad, good, voided = targets
    with jax.enable_x64(True):
        with pytest.raises(ValueError, match="reference_states"):
            pdm_score(scene, candidates, reference_states=jnp.asarray(bad))
        with pytest.raises(ValueError, match="reference_states"):
            pdm_score(scene, candidates, reference_states=jnp.asarray(bad[:, :40]))
    np.testing.assert_array_equal(voided[1], 0.0)
    np.testing.assert_array_equal(voided[[0, 2]], good[[0, 2]])
