"""PDM-Closed-style reference selection with the real PDM score (`cfjax.metrics`).

PDM-Closed scores its own candidates (IDM speed profiles x lateral offsets) with the PDM
scorer and keeps the best; its EP normalises progress by the best candidate. Here:

    states_k = simulate(initial_state, candidate_k)           (LQR tracker + bicycle)
    w_k      = progress_k * NC_k * DAC_k,   m = max_k w_k
    EP_k     = w_k / m if m > 5 m else 1 (0 where NC_k * DAC_k = 0)
    PDMS_k   = NC_k * DAC_k * (5 EP_k + 5 TTC_k + 2 C_k) / 12
    reference = candidate argmax_k (PDMS_k - 1e-6 |offset_k|)

It runs as a batched, jitted pass over the candidates that the generator stores in
`reference_candidates`; it costs far more than generating the scene (see docs/schema.md), so
the generator's default stays the simple selector and this is opt-in
(`WorldConfig(reference_selector="pdm")`, `--reference-selector pdm`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from cfjax.data.loader import PadConfig, pad_scene, to_pdm_scene
from cfjax.metrics import PDMConfig, proposal_metrics, simulate_trajectory


@functools.partial(jax.jit, static_argnames="config")
def candidate_pdms(scene, candidates, offsets, config: PDMConfig = PDMConfig()):
    """PDMS (B, K) of candidates (B, K, 8, 3) with EP normalised over the K candidates, and
    the index (B,) of the best (ties go to the smaller |offset| (K,))."""
    states = simulate_trajectory(scene.initial_state[:, None], candidates, params=config.tracker)
    m = proposal_metrics(scene, states, config)
    mult = m["nc"] * m["dac"]
    w = m["progress_raw"] * mult
    best = jnp.max(w, axis=1, keepdims=True)
    above = best > config.progress_threshold
    ep = jnp.where(above, w / jnp.where(above, best, 1.0), jnp.where(mult == 0, 0.0, 1.0))
    total = config.weight_progress * ep + config.weight_ttc * m["ttc"]
    total = total + config.weight_comfort * m["comfort"]
    norm = config.weight_progress + config.weight_ttc + config.weight_comfort
    pdms = mult * total / norm
    choice = jnp.argmax(pdms - 1e-6 * jnp.abs(offsets)[None], axis=1)
    return pdms, choice


def select_reference_pdm(
    records: list[dict], offsets: np.ndarray, bev_size: int, batch: int = 32
) -> np.ndarray:
    """Replace each record's `reference` by its PDM-best candidate; returns the choices (N,).

    The scenes are padded to one `PadConfig` and the last batch is filled with copies, so the
    function compiles once.
    """
    pad = PadConfig()
    choices = []
    for lo in range(0, len(records), batch):
        chunk = records[lo : lo + batch]
        padded = [pad_scene(r, pad, bev_size) for r in chunk]
        padded += [padded[-1]] * (batch - len(padded))
        stacked = {k: np.stack([p[k] for p in padded]) for k in padded[0]}
        scene = to_pdm_scene({k: jnp.asarray(v) for k, v in stacked.items()})
        cands = [r["reference_candidates"] for r in chunk]
        cands += [cands[-1]] * (batch - len(cands))
        _, choice = candidate_pdms(scene, jnp.asarray(np.stack(cands)), jnp.asarray(offsets))
        choices.append(np.asarray(choice)[: len(chunk)])
    choices = np.concatenate(choices) if choices else np.zeros(0, int)
    for r, k in zip(records, choices):
        r["reference"] = r["reference_candidates"][int(k)].copy()
    return choices
