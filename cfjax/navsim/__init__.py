"""NAVSIM v1.1 bridge, cfjax side (no navsim needed).

- metric_cache: exported metric-cache npz -> float64 global `PDMScene`, navsim's us time grid.
- crosscheck: `python -m cfjax.navsim.crosscheck DIR`, cfjax PDM vs navsim's scores.
- predictions: `predictions.npz` (token, 8 x 3 poses, meta) writer / reader with checks.
"""
