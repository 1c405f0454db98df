"""benchmarks/gpu.py runs end to end at reduced size on CPU, so the GPU script cannot rot
between the sessions that have a GPU.

The script's process compiles at XLA backend optimisation level 0 (the notebook kernels'
flags): this test checks that every row runs and is written, not how fast it runs or the
exact numbers it computes, and compiling the train step (the PDM score inside it) is most
of its time.
"""

from __future__ import annotations

import json
import sys

from tests import procs
from tests.conftest import REPO


def test_gpu_benchmark_runs_reduced_on_cpu(tmp_path):
    out = tmp_path / "gpu.json"
    env = procs.o0_env()
    log = procs.run(
        "gpu benchmark (--reduced)",
        [sys.executable, str(REPO / "benchmarks" / "gpu.py"), "--reduced", "--out", str(out)],
        timeout=1800,
        env=env,
        cwd=str(REPO),
    )
    result = json.loads(out.read_text())
    assert result["environment"]["commit"], result["environment"]
    train = result["train_step"]
    assert [r["compute_dtype"] for r in train] == list(result["sizes"]["train_dtypes"])
    assert all(r["online_pdm_targets"] and r["stage"] == 2 for r in train)
    assert all(r["step_s_median"] > 0 and r["compile_s"] > 0 for r in train)
    assert [r["batch"] for r in result["plan"]] == list(result["sizes"]["plan_batches"])
    assert all(r["median_s"] > 0 for r in result["plan"])
    pdm = result["pdm_score"]
    assert pdm["candidates_per_s"] > 0 and 0.0 <= pdm["mean_pdms"] <= 1.0
    assert "wrote" in log
