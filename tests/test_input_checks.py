"""Input checks at the public functions: bad dtypes, shapes and values are errors that name
the field (outside jit) or are flagged in the result (inside jit); masked padding is inert."""

from __future__ import annotations

import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from cfjax import diffusion
from cfjax import kinematics as K
from cfjax.metrics import PDMScene, pdm_score
from cfjax.metrics import pdm as P
from cfjax.models import chainflow as cf
from cfjax.models.chain import ChainConfig
from cfjax.models.layers import jit_init


# ----------------------------------------------------------------------------- PDM score
def _scene(batch: int = 1, agents: int = 1) -> PDMScene:
    """A straight road along +x (drivable strip + one lane on route), float32, no agents."""
    strip = np.array([[-50.0, -5.0], [150.0, -5.0], [150.0, 5.0], [-50.0, 5.0]])
    lane = np.array([[-50.0, -2.0], [150.0, -2.0], [150.0, 2.0], [-50.0, 2.0]])
    centre = np.stack([np.linspace(-50, 150, 101), np.zeros(101), np.zeros(101)], -1)
    init = np.zeros(11)
    init[3] = 5.0
    t = 0.5 * np.arange(1, 9)
    ref = np.stack([5.0 * t, np.zeros(8), np.zeros(8)], -1)

    def rows(x, dtype=np.float32):
        return jnp.asarray(np.broadcast_to(x, (batch,) + np.shape(x)), dtype)

    return PDMScene(
        initial_state=rows(init),
        polygon_vertices=rows(np.stack([strip, lane])),
        polygon_vertex_mask=rows(np.ones((2, 4)), bool),
        polygon_layer=rows(np.array([17, 0]), np.int32),
        polygon_on_route=rows(np.array([False, True]), bool),
        centerline=rows(centre),
        centerline_mask=rows(np.ones(101), bool),
        agent_box=rows(np.zeros((agents, 51, 5))),
        agent_velocity=rows(np.zeros((agents, 51, 2))),
        agent_present=rows(np.zeros((agents, 51)), bool),
        agent_type=rows(-np.ones(agents), np.int32),
        agent_is_dynamic=rows(np.zeros(agents), bool),
        reference_poses=rows(ref),
    )


def _candidates(batch: int = 1, k: int = 2):
    t = 0.5 * np.arange(1, 9)
    one = np.stack([5.0 * t, np.zeros(8), np.zeros(8)], -1)
    return jnp.asarray(np.broadcast_to(one, (batch, k, 8, 3)), jnp.float32)


def _poison(scene: PDMScene, name: str, index) -> PDMScene:
    value = np.array(getattr(scene, name))
    value[index] = np.nan
    return scene.replace(**{name: jnp.asarray(value)})


@pytest.mark.parametrize(
    "name,index",
    [
        ("initial_state", (0, 3)),
        ("agent_box", (0, 0, 10, 0)),
        ("agent_velocity", (0, 0, 10, 1)),
        ("centerline", (0, 50, 1)),
        ("polygon_vertices", (0, 1, 2, 0)),
        ("reference_poses", (0, 4, 2)),
    ],
)
def test_pdm_score_names_a_non_finite_scene_field(name, index):
    want = rf"pdm_score\.scenes\.{name}: 1 non-finite values .* at index {re.escape(str(index))}"
    with pytest.raises(ValueError, match=want):
        pdm_score(_poison(_scene(), name, index), _candidates())


def test_pdm_score_under_jit_flags_a_non_finite_scene_invalid():
    # Inside jit the values cannot be checked: the scene's candidates are invalid and 0, and
    # the clean scene of the same batch is untouched.
    scene = _scene(batch=2)
    bad = _poison(scene, "initial_state", (1, 3))
    result = jax.jit(pdm_score)(bad, _candidates(batch=2))
    np.testing.assert_array_equal(result.valid, [[True, True], [False, False]])
    np.testing.assert_array_equal(result.pdms[1], 0.0)
    assert float(result.pdms[0, 0]) > 0.5


def test_pdm_score_rejects_integer_candidates_and_batch_mismatch():
    with pytest.raises(ValueError, match=r"pdm_score\.candidates: got int32.*dtype int32"):
        pdm_score(_scene(), _candidates().astype(jnp.int32))
    with pytest.raises(ValueError, match=r"pdm_score\.scenes\.initial_state.*B=2"):
        pdm_score(_scene(batch=1), _candidates(batch=2))
    with pytest.raises(ValueError, match=r"polygon_layer: got float32.*dtype float32"):
        scene = _scene()
        pdm_score(
            scene.replace(polygon_layer=scene.polygon_layer.astype(jnp.float32)), _candidates()
        )
    with pytest.raises(ValueError, match=r"knot_times: got float32 shape \(1, 8\)"):
        pdm_score(_scene(), _candidates(), knot_times=jnp.zeros((1, 8)))
    # Shape and dtype errors are raised at trace time under jit too.
    with pytest.raises(ValueError, match=r"pdm_score\.candidates: got int32"):
        jax.jit(pdm_score)(_scene(), _candidates().astype(jnp.int32))


def test_pdm_scene_validate_checks_dtypes():
    scene = _scene()
    with pytest.raises(ValueError, match=r"PDMScene\.agent_present: got float32"):
        scene.replace(agent_present=scene.agent_present.astype(jnp.float32)).validate()
    with pytest.raises(ValueError, match=r"PDMScene\.agent_type: got float32"):
        scene.replace(agent_type=scene.agent_type.astype(jnp.float32)).validate()


def test_isin_under_rank_promotion_raise():
    with jax.numpy_rank_promotion("raise"):
        got = P._isin(jnp.asarray([[0, 5, 17], [11, 1, -1]]), P.LANE_LAYERS)
    np.testing.assert_array_equal(got, [[True, False, False], [True, False, False]])


# ----------------------------------------------------------------------------- kinematics
def test_rollout_unicycle_rejects_wrong_control_columns_and_dt():
    speed0 = jnp.ones((2,))
    with pytest.raises(
        ValueError, match=r"rollout_unicycle\.controls: got float32 shape \(2, 8, 1\)"
    ):
        K.rollout_unicycle(speed0, jnp.zeros((2, 8, 1)))
    with pytest.raises(
        ValueError, match=r"rollout_unicycle\.controls: got float32 shape \(2, 8, 3\)"
    ):
        K.rollout_unicycle(speed0, jnp.zeros((2, 8, 3)))
    with pytest.raises(ValueError, match=r"rollout_unicycle\.controls: got int32"):
        K.rollout_unicycle(speed0, jnp.zeros((2, 8, 2), jnp.int32))
    for dt in (0.0, -0.5, float("nan"), float("inf")):
        with pytest.raises(ValueError, match=r"rollout_unicycle: dt must be a finite number > 0"):
            K.rollout_unicycle(speed0, jnp.zeros((2, 8, 2)), dt=dt)
    # One step length for the whole rollout: an array is not silently broadcast over modes.
    with pytest.raises(ValueError, match=r"rollout_unicycle: dt must be a scalar, got shape"):
        K.rollout_unicycle(speed0, jnp.zeros((2, 8, 2)), dt=np.array([0.5, 0.5]))
    with pytest.raises(ValueError, match=r"dt must be a scalar"):
        jax.jit(K.rollout_unicycle)(speed0, jnp.zeros((2, 8, 2)), jnp.full((2,), 0.5))
    with pytest.raises(
        ValueError, match=r"rollout_unicycle\.speed0: got float32 shape \(3,\).*batch=\(2,\)"
    ):
        K.rollout_unicycle(jnp.ones((3,)), jnp.zeros((2, 8, 2)))
    bad = np.zeros((2, 8, 2), np.float32)
    bad[1, 4, 1] = np.nan
    with pytest.raises(ValueError, match=r"controls: 1 non-finite.*\(1, 4, 1\)"):
        K.rollout_unicycle(speed0, bad)
    poses, _ = K.rollout_unicycle(speed0, bad, check=False)  # the opt-out
    assert not np.isfinite(np.asarray(poses[1])).all()
    # Under jit the shape check still runs (trace time); values are not looked at.
    with pytest.raises(ValueError, match=r"controls: got float32 shape \(2, 8, 1\)"):
        jax.jit(K.rollout_unicycle)(speed0, jnp.zeros((2, 8, 1)))
    jax.jit(K.rollout_unicycle)(speed0, jnp.asarray(bad))


def test_inverse_unicycle_rejects_bad_poses_and_dt():
    poses, _ = K.rollout_unicycle(jnp.ones((2,)), jnp.zeros((2, 8, 2)))
    with pytest.raises(ValueError, match=r"inverse_unicycle\.poses: got float32 shape \(2, 8, 2\)"):
        K.inverse_unicycle(poses[..., :2], jnp.ones((2,)))
    with pytest.raises(ValueError, match=r"inverse_unicycle: dt must be a finite number > 0"):
        K.inverse_unicycle(poses, jnp.ones((2,)), dt=-0.5)
    with pytest.raises(ValueError, match=r"unicycle_residual: dt must be"):
        K.unicycle_residual(poses, 1.0, dt=0.0)


def test_trajectory_validate_checks_dtype():
    with pytest.raises(ValueError, match=r"Trajectory\.poses: got int32"):
        K.Trajectory(poses=np.zeros((2, 8, 3), np.int32)).validate()


# ----------------------------------------------------------------------------- sampler
def test_ddim_sample_rejects_non_finite_or_integer_noise():
    schedule = diffusion.scaled_linear_schedule()

    def eps(x, t):
        return jnp.zeros_like(x)

    x = np.zeros((2, 3), np.float32)
    x[1, 2] = np.inf
    with pytest.raises(ValueError, match=r"ddim_sample\.x_T: 1 non-finite.*\(1, 2\)"):
        diffusion.ddim_sample(eps, jnp.asarray(x), schedule, 2)
    with pytest.raises(ValueError, match=r"ddim_sample\.x_T: got int32"):
        diffusion.ddim_sample(eps, jnp.zeros((2, 3), jnp.int32), schedule, 2)


# ----------------------------------------------------------------------------- plan
VLM_DIM, VLM_LEN, BEV = 16, 4, 16


@pytest.fixture(scope="module")
def tiny():
    config = cf.ChainFlowConfig.small(2, bev_size=BEV, vlm_dim=VLM_DIM)
    config = dataclasses.replace(
        config,
        encoder=dataclasses.replace(config.encoder, depth=1, width=32, num_heads=2),
        chain=dataclasses.replace(config.chain, num_modes=2, num_refiner_layers=0),
        flow=dataclasses.replace(config.flow, num_blocks=1),
    )
    assert config.flow.honour_vlm_mask
    graphdef, state = nnx.split(jit_init(lambda: cf.ChainFlow(config, rngs=nnx.Rngs(0))))
    return config, graphdef, state, jax.jit(cf.plan, static_argnums=(0, 3))


def _plan_batch(b: int = 2):
    rng = np.random.default_rng(0)
    mask = np.arange(VLM_LEN)[None] < np.array([[2], [4]])[:b]
    return {
        "bev": jnp.asarray(rng.standard_normal((b, 2, BEV, BEV)), jnp.float32),
        "ego_status": jnp.asarray(rng.standard_normal((b, 11)), jnp.float32),
        "scene_id": jnp.arange(b, dtype=jnp.int32),
        "vlm_hidden": jnp.asarray(rng.standard_normal((b, VLM_LEN, VLM_DIM)), jnp.float32),
        "vlm_mask": jnp.asarray(mask),
    }


def test_plan_masked_vlm_padding_cannot_leak(tiny):
    _, graphdef, state, jplan = tiny
    batch = _plan_batch()
    zeroed = dict(batch, vlm_hidden=batch["vlm_hidden"].at[0, 2:].set(0.0))
    poisoned = dict(batch, vlm_hidden=batch["vlm_hidden"].at[0, 2:].set(jnp.nan))
    want = jplan(graphdef, state, zeroed, 2)
    got = jplan(graphdef, state, poisoned, 2)
    assert np.isfinite(np.asarray(got.trajectory)).all()
    np.testing.assert_array_equal(got.trajectory, want.trajectory)
    np.testing.assert_array_equal(got.valid, [True, True])
    # Outside jit the check accepts NaN in padding and refuses it in a valid token.
    cf.check_plan_batch(tiny[0], poisoned)
    with pytest.raises(ValueError, match=r"vlm_hidden: 1 non-finite.*\(1, 3, 5\)"):
        cf.check_plan_batch(
            tiny[0], dict(batch, vlm_hidden=batch["vlm_hidden"].at[1, 3, 5].set(jnp.nan))
        )


def test_plan_flags_non_finite_inputs(tiny):
    _, graphdef, state, jplan = tiny
    batch = _plan_batch()
    bad = dict(batch, ego_status=batch["ego_status"].at[1, 3].set(jnp.nan))
    with pytest.raises(ValueError, match=r"plan: batch\.ego_status: 1 non-finite.*\(1, 3\)"):
        cf.plan(graphdef, state, bad, 2)
    out = jplan(graphdef, state, bad, 2)  # inside jit: flagged, not raised
    np.testing.assert_array_equal(out.valid, [True, False])


def test_plan_names_a_missing_or_misshapen_key(tiny):
    _, graphdef, state, _ = tiny
    batch = _plan_batch()
    no_id = {k: v for k, v in batch.items() if k != "scene_id"}
    with pytest.raises(ValueError, match=r"plan: batch lacks \['scene_id'\]"):
        cf.plan(graphdef, state, no_id, 2)
    with pytest.raises(ValueError, match=r"batch\.scene_id: got float32"):
        cf.plan(graphdef, state, dict(batch, scene_id=jnp.zeros((2,))), 2)
    with pytest.raises(ValueError, match=r"batch\.ego_status: got float32 shape \(2, 10\)"):
        cf.plan(graphdef, state, dict(batch, ego_status=jnp.zeros((2, 10))), 2)
    with pytest.raises(ValueError, match=r"batch\.vlm_mask: got bool shape \(3, 4\).*B=2"):
        cf.plan(graphdef, state, dict(batch, vlm_mask=jnp.ones((3, 4), bool)), 2)


@pytest.mark.parametrize(
    "field,value", [("num_modes", 0), ("num_modes", -1), ("num_poses", 0), ("dt", 0.0)]
)
def test_chain_config_rejects_empty_or_non_positive_sizes(field, value):
    with pytest.raises(ValueError, match=rf"ChainConfig\.{field}: got {value}"):
        ChainConfig(**{field: value})
