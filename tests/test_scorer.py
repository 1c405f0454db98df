"""The scorer against the official fixtures, and properties of the selection rule."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import load_fixture
from fixture_config import chainflow_config
from flax import nnx
from test_chain import abstract, apply, assert_parity, build, fast_jit, normal

from cfjax.models import torch_convert as tc
from cfjax.models.layers import count_params
from cfjax.models.scorer import (
    HEAD_NAMES,
    Scorer,
    ScorerConfig,
    SelectionWeights,
    select,
    selection_score,
)

SMALL = ScorerConfig(d_model=16, d_ffn=32, num_poses=4, num_heads=2, num_layers=1)


# Each fixture's scorer is sized from its own meta/config_json; e2e_heads keeps its scorer
# under the model-level prefix.
@pytest.mark.parametrize(
    "name, prefix",
    [("score_decoder", ""), ("score_decoder_ext", ""), ("e2e_heads", "score_decoder.")],
)
def test_scorer_parity(name, prefix):
    z = load_fixture(f"chainflow_official/{name}.npz")
    config = chainflow_config(z).scorer
    sd = tc.fixture_state_dict(z)
    scorer = tc.load_scorer(abstract(lambda: Scorer(config, rngs=nnx.Rngs(0))), sd, prefix)
    own = {k: v for k, v in sd.items() if k.startswith(prefix)}
    assert count_params(scorer) == sum(v.size for v in own.values())
    pmap = tc.scorer_map(config.num_layers, config.mode_attention, config.serial_vlm_context)
    assert tc.unmatched_keys(own, pmap, prefix) == []
    if name == "e2e_heads":
        # The scorer of the end-to-end file reads the final proposals and the ego token.
        inputs = (z["output/proposals"], z["input/scene_features"], z["inter/ego_token"])
    else:
        inputs = (z["input/proposals"], z["input/scene_features"], z["input/ego_token"])
    out = apply(scorer, *inputs, z.get("input/vlm_hidden_state"))
    for i, head in enumerate(HEAD_NAMES):
        assert_parity(out.logits[..., i], z[f"output/logit/{head}"], name=head)
    assert_parity(out.score, z["output/pdm_score"], name="pdm_score")
    np.testing.assert_array_equal(out.selected, z["output/selected_idx"])


def test_selection_score_formula_and_extremes():
    logits = normal(0, (4, 5, 6)) * 3.0
    w = SelectionWeights(noc=1.0, dac=1.0, ddc=0.5, ttc=5.0, ep=5.0, comfort=2.0)
    s = 1.0 / (1.0 + np.exp(-np.asarray(logits, np.float64)))
    want = (
        np.log(s[..., 0]) + np.log(s[..., 1]) + 0.5 * np.log(s[..., 4])
        + np.log(5 * s[..., 2] + 5 * s[..., 3] + 2 * s[..., 5])
    )  # fmt: skip
    np.testing.assert_allclose(selection_score(logits, w), want, rtol=1e-5, atol=1e-5)
    # Far below the float32 range of sigmoid, the score stays finite and still ranks modes.
    extreme = np.zeros((1, 2, 6), np.float32)
    extreme[0, :, 0] = [-300.0, -200.0]
    score = selection_score(extreme)
    assert np.all(np.isfinite(score)) and score[0, 1] > score[0, 0]


def test_select_picks_the_argmax_proposal():
    proposals = normal(1, (3, 5, 4, 3))
    score = normal(2, (3, 5))
    chosen, idx = select(proposals, score)
    np.testing.assert_array_equal(idx, np.argmax(score, -1))
    np.testing.assert_array_equal(chosen, np.asarray(proposals)[np.arange(3), idx])


def test_scorer_detaches_proposals_and_trains_its_heads():
    scorer = build(lambda: Scorer(SMALL, rngs=nnx.Rngs(0)))
    proposals, scene, ego = normal(3, (2, 5, 4, 3)), normal(4, (2, 6, 16)), normal(5, (2, 1, 16))
    graphdef, params = nnx.split(scorer, nnx.Param)

    @fast_jit
    def grads(params, proposals):
        def f(params, proposals):
            return nnx.merge(graphdef, params)(proposals, scene, ego).logits.sum()

        return jax.grad(f, argnums=(0, 1))(params, proposals)

    g_params, g_prop = grads(params, proposals)
    assert float(jnp.abs(g_prop).sum()) == 0.0
    zero = [p for p, v in nnx.to_flat_state(g_params) if float(jnp.abs(v[...]).sum()) == 0]
    assert zero == []


def test_serial_vlm_needs_vlm_tokens_and_checks_poses():
    config = ScorerConfig(**{**SMALL.__dict__, "serial_vlm_context": True, "vlm_dim": 8})
    # Inputs are checked before any parameter is used: an abstract module suffices.
    scorer = nnx.eval_shape(lambda: Scorer(config, rngs=nnx.Rngs(0)))
    proposals, scene, ego = jnp.zeros((1, 2, 4, 3)), jnp.zeros((1, 3, 16)), jnp.zeros((1, 1, 16))
    with pytest.raises(ValueError, match="vlm_hidden"):
        scorer(proposals, scene, ego)
    with pytest.raises(ValueError, match="poses"):
        scorer(jnp.zeros((1, 2, 5, 3)), scene, ego, jnp.zeros((1, 3, 8)))
