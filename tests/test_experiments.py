"""Configs, the launcher's command line, and one tiny end-to-end run of both stages."""

from __future__ import annotations

import dataclasses
import json

import pytest

from cfjax.training import chainflow as C
from cfjax.training import checkpoints as ck
from experiments import configs
from experiments import train as launcher


def test_registry_names_and_typo_suggestion():
    for name in ("quickstart", "paper", "table3_chain_only", "table3_chain_dit_bev",
                 "table3_chain_dit_vlm", "table4_trajectory", "table4_blocks8",
                 "table5_ddim2", "table5_ddim16"):  # fmt: skip
        assert configs.get_config(name).name == name
    with pytest.raises(KeyError, match="Did you mean 'quickstart'"):
        configs.get_config("quikstart")
    with pytest.raises(KeyError, match="table4_blocks8"):
        configs.get_config("table4_block8")


def test_every_config_builds_a_valid_model_config():
    manifest = {"world": {"bev": {"size": 64}, "vlm_dim": 64}, "bev_channels": list("abcdefgh")}
    for name, cfg in configs.REGISTRY.items():
        mcfg = C.model_config(cfg.model, manifest)
        assert mcfg.use_flow == cfg.model.use_flow, name
        if cfg.model.dit_blocks is not None:
            assert mcfg.flow.num_blocks == cfg.model.dit_blocks
        if cfg.model.flow_context == "bev":
            assert mcfg.flow.vlm_dim == mcfg.encoder.d_model
    paper = C.model_config(configs.get_config("paper").model, manifest)
    assert (paper.chain.num_modes, paper.flow.num_blocks, paper.encoder.d_model) == (64, 12, 256)


def test_cli_overrides_and_flags():
    cfg, resume, overwrite = launcher.parse(
        ["table5_ddim12", "--train.stage1-steps", "7", "--model.dit-blocks", "8", "--resume"]
    )
    assert (cfg.train.stage1_steps, cfg.model.dit_blocks, cfg.eval.ddim_steps) == (7, 8, 12)
    assert resume and not overwrite
    with pytest.raises(SystemExit):
        launcher.parse(["no_such_config"])


@pytest.mark.slow
def test_tiny_two_stage_run_end_to_end(tmp_path):
    base = configs.get_config("quickstart")
    cfg = dataclasses.replace(
        base,
        workdir=str(tmp_path / "run"),
        data=dataclasses.replace(base.data, path=str(tmp_path / "data"), train_scenes=32,
                                 test_scenes=16),
        model=dataclasses.replace(base.model, num_modes=4, dit_blocks=1, num_refiner_layers=0),
        train=dataclasses.replace(base.train, stage1_steps=2, stage2_steps=2, batch_size=8,
                                  log_every=1, checkpoint_every=1),
        eval=dataclasses.replace(base.eval, num_scenes=8, batch_size=8, num_pictures=1),
    )  # fmt: skip
    results = C.train_and_evaluate(cfg)
    run = tmp_path / "run"
    summary = results["quickstart"]
    assert summary["num_scenes"] == 8
    assert all(0.0 <= summary[k] <= 1.0 for k in ("pdms", "nc", "dac", "ttc", "ep", "comfort"))
    assert json.loads((run / "eval.json").read_text()) == results
    assert "| quickstart |" in (run / "eval.md").read_text()
    assert sorted(p.name for p in (run / "pictures").glob("*.png")) == ["quickstart_00.png"]
    for stage in ("stage1", "stage2"):
        lines = (run / stage / "metrics.jsonl").read_text().splitlines()
        logged = json.loads(lines[0])
        assert {"loss", "lr", "samples_per_second", "traj", "scorer"} <= set(logged)
        assert any((run / stage / "tensorboard").iterdir())
        assert ck.Checkpointer(run / stage / "checkpoints").steps()[-1] == 2
    stage2 = [json.loads(x) for x in (run / "stage2" / "metrics.jsonl").read_text().splitlines()]
    assert stage2[0]["diffusion"] > 0.0 and stage2[0]["refined_traj"] > 0.0
    # A second launch without --resume / --overwrite refuses to touch the run.
    with pytest.raises(ck.RunFolderExistsError):
        C.train_and_evaluate(cfg)
