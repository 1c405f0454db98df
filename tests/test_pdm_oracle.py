"""JAX PDM score vs the numpy + shapely oracle on random scenes; float32 vs float64 agreement."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from pdm_oracle import pdm_score_one, random_candidates, random_scene, stack_scenes

from cfjax.metrics import PDMScene, pdm_score, recentre

KEYS = ("nc", "dac", "ddc", "ttc", "ep", "comfort", "pdms", "progress_raw")
_score = jax.jit(pdm_score)


def _batch(seed, n_scenes, k):
    rng = np.random.default_rng(seed)
    scenes = [random_scene(rng) for _ in range(n_scenes)]
    cands = np.stack([random_candidates(rng, s, k) for s in scenes])
    return scenes, cands


@pytest.mark.usefixtures("x64")
def test_jax_matches_the_oracle_on_random_scenes():
    n_scenes = 160
    scenes, cands = _batch(0, n_scenes, 1)
    batch = PDMScene(**{k: jnp.asarray(v) for k, v in stack_scenes(scenes).items()}).validate()
    result = _score(batch, jnp.asarray(cands))
    oracle = {k: np.zeros(n_scenes) for k in KEYS}
    for i, scene in enumerate(scenes):
        one = pdm_score_one(scene, cands[i, 0])
        for k in KEYS:
            oracle[k][i] = one[k]
    for k in KEYS:
        got = np.asarray(getattr(result, k))[:, 0]
        bad = np.abs(got - oracle[k]) > 1e-6
        assert not bad.any(), f"{k}: scenes {np.flatnonzero(bad)} got {got[bad]} {oracle[k][bad]}"
    # The random scenes exercise every outcome of every sub-score.
    for k in ("nc", "dac", "ttc", "comfort"):
        assert 0 < np.mean(oracle[k] == 1.0) < 1, k
    assert np.any(oracle["nc"] == 0.5) and np.any((oracle["ep"] > 0) & (oracle["ep"] < 1))
    assert np.any(oracle["ddc"] < 1)


def test_float32_on_ego_centred_scenes_agrees_with_float64():
    # Same shapes as the oracle test above: the float64 run reuses its compile.
    scenes, cands = _batch(1, 160, 1)
    fields = stack_scenes(scenes)
    with jax.enable_x64(True):
        glob = PDMScene(**{k: jnp.asarray(v) for k, v in fields.items()})
        r64 = _score(glob, jnp.asarray(cands))
        local, _ = recentre(glob)
        local = jax.tree.map(np.asarray, local)
    local32 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32) if x.dtype == np.float64 else x,
                           local)  # fmt: skip
    r32 = _score(local32, jnp.asarray(cands, jnp.float32))
    assert r32.pdms.dtype == jnp.float32
    same = np.ones(cands.shape[:2], bool)
    for k in ("nc", "dac", "ddc", "ttc", "comfort"):
        same &= np.asarray(getattr(r64, k)) == np.asarray(getattr(r32, k))
    same &= np.abs(np.asarray(r64.ep) - np.asarray(r32.ep)) < 1e-3
    print(f"float32 == float64 on {same.size} candidates: {same.mean():.4f}")
    assert same.mean() >= 0.98, same.mean()


@pytest.mark.usefixtures("x64")
def test_jax_matches_the_oracle_on_synthetic_world_scenes():
    world = pytest.importorskip("cfjax.world")
    from cfjax.data import PadConfig, pad_scene, to_pdm_scene

    cfg = world.WorldConfig()
    records = world.generate_scenes(3, "test", range(12), cfg)
    padded = [pad_scene(r, PadConfig(), cfg.bev.size) for r in records]
    batch = {
        k: np.stack([p[k] for p in padded]).astype(
            np.float64 if padded[0][k].dtype == np.float32 else padded[0][k].dtype
        )
        for k in padded[0]
    }
    scene = to_pdm_scene({k: jnp.asarray(v) for k, v in batch.items()})
    expert = batch["expert"]
    slow = expert * np.array([0.6, 1.0, 1.0])
    swerve = expert + np.array([0.0, 2.5, 0.0]) * np.linspace(0, 1, 8)[:, None]
    even = (np.arange(len(records)) % 2 == 0)[:, None, None]
    cands = np.stack([expert, np.where(even, slow, swerve)], 1)  # (12, 2, 8, 3)
    result = _score(scene, jnp.asarray(cands))
    # optional fields (polygon_object) are None for the world's one-ring polygons
    fields = {
        n: np.asarray(getattr(scene, n))
        for n in scene.__dataclass_fields__
        if getattr(scene, n) is not None
    }
    for i in range(len(records)):
        one = {k: v[i] for k, v in fields.items()}
        for j in range(cands.shape[1]):
            want = pdm_score_one(one, cands[i, j])
            for k in KEYS:
                got = float(getattr(result, k)[i, j])
                assert abs(got - want[k]) <= 1e-6, (i, j, k, got, want[k])
