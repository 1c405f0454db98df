"""benchmarks/heads.py runs end to end on the small preset, so the heads benchmark cannot
rot, and the whole plan heads give the same plan with attention one head at a time as with
the fused kernel, at a context long enough (600 VLM tokens) to take the per-head path.

The script's process compiles at LLVM -O0 (`procs.O0_XLA_FLAGS`): both paths run in it, so
their outputs are compared under the same flags; its timings are not checked.
"""

from __future__ import annotations

import importlib.util
import json
import pathlib
import sys

import pytest

from tests import procs
from tests.conftest import REPO

SCRIPT = str(REPO / "benchmarks" / "heads.py")


def test_heads_benchmark_runs_and_both_attention_paths_plan_the_same(tmp_path):
    out = tmp_path / "heads.json"
    cmd = [sys.executable, SCRIPT, "--preset", "small", "--settings", "2x600", "1x16",
           "--out", str(out)]  # fmt: skip
    log = procs.run("heads benchmark (small)", cmd, timeout=1200, env=procs.o0_env(), cwd=str(REPO))
    result = json.loads(out.read_text())
    assert result["environment"]["commit"] and "wrote" in log
    assert result["per_head_min_keys"] <= 600 and result["official_same_run"] is None
    rows = {(r["ddim_steps"], r["vlm_len"]): r for r in result["rows"]}
    assert set(rows) == {(2, 600), (1, 16)}
    for row in rows.values():
        assert row["official_quoted_s"] is None  # quoted only for the paper preset
        for path in ("shipped", "fused"):
            timing = row[path]
            assert len(timing["times_s"]) == 3 and timing["median_s"] > 0
            assert timing["same_selected_mode"]
            assert timing["max_abs_candidate_diff_vs_first_path"] <= 1e-4


def _heads_module():
    spec = importlib.util.spec_from_file_location("heads_bench", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize(
    "options, says",
    [
        ({"settings": ("4x0",)}, "N and L must be >= 1"),
        ({"settings": ("four",)}, "is not 'NxL'"),
        ({"official_python": pathlib.Path(sys.executable)}, "go together"),
        ({"official_python": pathlib.Path("/nowhere/python"),
          "official_repo": pathlib.Path("/")}, "does not exist"),
        ({"paths": ("fast",)}, "choose from"),
        ({"repeats": 2}, "at least 3"),
    ],
)  # fmt: skip
def test_heads_benchmark_names_a_bad_setting_or_option(options, says):
    heads = _heads_module()
    with pytest.raises(SystemExit, match=says):
        heads.main(heads.Args(**options))
