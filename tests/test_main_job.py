"""The main job end to end on a tiny world: data with a twin split, stage I, the BEV and the
BEV + VLM stage IIs, both evaluation tables, the resume, the twin-split blindness bound."""

from __future__ import annotations

import json
import pathlib
import sys

import main_job_worker as worker
import numpy as np
import procs
import pytest

from cfjax.experiments import main as M
from cfjax.training import evaluate as ev


@pytest.fixture(scope="module")
def job(tmp_path_factory):
    """The main job, its resume and the evaluate CLI, in one worker process compiled at -O0
    (see `main_job_worker`): the numbers compared below all come from there."""
    root = tmp_path_factory.mktemp("main")
    out = root / "worker.json"
    cmd = [sys.executable, str(pathlib.Path(worker.__file__)), str(root), str(out)]
    log = procs.run("main job worker", cmd, timeout=3600, env=procs.o0_env())
    report = json.loads(out.read_text())
    return root / "run", report, log


def test_main_job_writes_both_tables_with_every_method(job):
    run_dir, report, _ = job
    results = report["results"]
    assert set(results) == {"test", "twin"}
    for split, count in (("test", 8), ("twin", 8)):
        assert list(results[split]) == list(M.METHODS)
        for summary in results[split].values():
            assert summary["num_scenes"] == count
            assert all(np.isfinite(summary[k]) for k in ev.SUBSCORES)
            assert all(0.0 <= summary[k] <= 1.0 for k in ("tlc", "crc", "extended"))
            assert summary["extended"] <= summary["pdms"] + 1e-9
    assert "decision" in results["twin"][M.METHODS[1]]
    assert "decision" not in results["test"][M.METHODS[1]]
    table = (run_dir / "eval.md").read_text()
    assert "ext. PDMS" in table and "ΔPDMS vs row above" in table
    assert "decision acc." in (run_dir / "eval_twin.md").read_text()
    for name in ("eval.json", "eval_paired.json", "eval_twin.json", "eval_twin_paired.json"):
        assert json.loads((run_dir / name).read_text())
    assert list(json.loads((run_dir / "eval_twin_paired.json").read_text())) == list(M.METHODS[1:])
    # one network; the BEV row is it with the VLM states withheld
    for tag, withheld in (("bev", True), ("bev_vlm", False)):
        config = json.loads((run_dir / tag / "config.json").read_text())
        assert config["model"]["flow_context"] == "bev+vlm"
        assert config["model"]["flow"]["scene_tokens"] is True
        assert config["data"]["withhold_vlm"] is withheld
        assert (run_dir / tag / "stage2" / "checkpoints").is_dir()
    assert not (run_dir / "bev" / "stage1").exists()  # one stage I, shared
    pictures = sorted(p.name for p in (run_dir / "pictures").glob("*.png"))
    assert pictures == ["chain_flow_bev_00.png", "chain_flow_bev_vlm_00.png",
                        "chain_only_stage_i_00.png"], pictures  # fmt: skip
    timings = json.loads((run_dir / "timings.json").read_text())
    assert timings["total"] >= timings["stage I"] + timings["rows"] > 0
    # one device in one process: the rows after stage I ran side by side
    for row in ("BEV + VLM", "BEV", "baselines"):
        assert 0 < timings[f"{row} (side by side)"] <= timings["rows"], timings


def test_models_blind_to_the_fact_are_right_on_at_most_half_of_the_twins(job):
    """Both twins of a pair have the same BEV, ego status and DDIM start noise: a planner
    that reads neither the caption nor the VLM states makes one decision for both, and the
    pair's two scenes want opposite ones."""
    results = job[1]["results"]
    for method in M.METHODS[:3]:  # constant velocity, Chain only, Chain + Flow (BEV)
        assert results["twin"][method]["decision"] <= 0.5 + 1e-9, method


def test_running_the_main_job_again_resumes_and_gives_the_same_tables(job):
    _, report, log = job
    assert report["again_equal"], "the resumed main job's tables differ from the first run's"
    assert report["again"] == report["results"]
    assert "WORKER resumed job done" in log


def test_evaluate_cli_reproduces_the_main_jobs_rows(job):
    run_dir, report, log = job
    results = report["results"]
    assert report["evaluate_rc"] == dict.fromkeys(worker.evaluate_argv(run_dir), 0)
    report_twin = json.loads((run_dir / "bev_vlm" / "evaluate" / "twin.json").read_text())
    (summary,) = report_twin.values()
    want = results["twin"][M.METHODS[3]]
    assert summary.keys() == want.keys()
    np.testing.assert_allclose([summary[k] for k in want], list(want.values()), rtol=1e-6)
    assert "decision acc." in log
    # the BEV row, test split
    (summary,) = json.loads((run_dir / "bev" / "evaluate" / "test.json").read_text()).values()
    want = results["test"][M.METHODS[2]]
    np.testing.assert_allclose([summary[k] for k in want], list(want.values()), rtol=1e-6)
    # --stage 1: the shared stage I alone, the Chain-only row
    stage1 = run_dir / "bev_vlm" / "evaluate" / "test_stage1.json"
    (summary,) = json.loads(stage1.read_text()).values()
    want = results["test"][M.METHODS[1]]
    np.testing.assert_allclose([summary[k] for k in want], list(want.values()), rtol=1e-6)


@pytest.mark.parametrize(
    "argv, says",
    [
        (["{run}/nowhere"], "config.json does not exist"),
        (["{run}/bev", "--split", "val"], "has no val/ split"),
        (["{run}/bev", "--data-path", "{run}/nodata"], "no data set at"),
        (["{run}/bev", "--step", "7"], "has no step 7"),
        (["{run}/bev", "--num-scenes", "-1"], "--num-scenes: got -1"),
        (["{run}/bev", "--stage", "3"], "--stage: got 3"),
        (["{run}/bev", "--stage", "1"], "stage1/checkpoints holds no checkpoint"),
    ],
)
def test_evaluate_cli_names_a_bad_run_split_or_option(job, capsys, argv, says):
    from cfjax.experiments import evaluate as E

    run_dir = job[0]
    assert E.main([a.format(run=run_dir) for a in argv]) == 2
    err = capsys.readouterr().err
    assert says in err and len(err.strip().splitlines()) == 1, err
