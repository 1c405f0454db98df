"""Configs, the launcher's command line, the checks before step 1, and one tiny end-to-end
run of both stages."""

from __future__ import annotations

import ast
import dataclasses
import inspect
import json
import math
import pathlib
import re
import shutil

import pytest
import real_chainflow as R

from cfjax.training import chainflow as C
from cfjax.training import checkpoints as ck
from cfjax.training import config as cfg_mod
from cfjax.training.config import DataConfig, EvalConfig, ModelConfig, RunConfig, TrainConfig
from experiments import configs, launch
from experiments import train as launcher


def test_registry_names_and_typo_suggestion():
    for name in ("quickstart", "debug", "paper", "table3_chain_only", "table3_chain_dit_bev",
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
    launch_ = launcher.parse_launch(["quickstart", "--resume", "--allow-config-change"])
    assert launch_.resume and launch_.allow_config_change and not launch_.overwrite
    with pytest.raises(SystemExit):
        launcher.parse(["no_such_config"])
    with pytest.raises(SystemExit):
        launcher.parse(["quickstart", "--resume", "--overwrite"])


# --- Every field checked when the config is built, naming its flag --------------------------

BAD_FIELDS = [
    (TrainConfig, "base_lr", math.inf, "--train.base-lr"),
    (TrainConfig, "base_lr", math.nan, "--train.base-lr"),
    (TrainConfig, "base_lr", 0.0, "--train.base-lr"),
    (TrainConfig, "base_lr", -1e-3, "--train.base-lr"),
    (TrainConfig, "weight_decay", -1e-4, "--train.weight-decay"),
    (TrainConfig, "weight_decay", math.inf, "--train.weight-decay"),
    (TrainConfig, "warmup_fraction", 1.0, "--train.warmup-fraction"),
    (TrainConfig, "warmup_fraction", -0.1, "--train.warmup-fraction"),
    (TrainConfig, "stage1_steps", 0, "--train.stage1-steps"),
    (TrainConfig, "stage2_steps", -1, "--train.stage2-steps"),
    (TrainConfig, "batch_size", 0, "--train.batch-size"),
    (TrainConfig, "checkpoint_every", 0, "--train.checkpoint-every"),
    (TrainConfig, "log_every", 0, "--train.log-every"),
    (TrainConfig, "eval_every", -1, "--train.eval-every"),
    (TrainConfig, "keep_checkpoints", 0, "--train.keep-checkpoints"),
    (TrainConfig, "fsdp", 0, "--train.fsdp"),
    (TrainConfig, "seed", -1, "--train.seed"),
    (TrainConfig, "stage1_steps", 2.5, "--train.stage1-steps"),
    (ModelConfig, "num_modes", 0, "--model.num-modes"),
    (ModelConfig, "dit_blocks", 0, "--model.dit-blocks"),
    (ModelConfig, "num_refiner_layers", -1, "--model.num-refiner-layers"),
    (ModelConfig, "lora_rank", -1, "--model.lora-rank"),
    (ModelConfig, "preset", "huge", "--model.preset"),
    (ModelConfig, "flow_space", "noise", "--model.flow-space"),
    (EvalConfig, "ddim_steps", 0, "--eval.ddim-steps"),
    (EvalConfig, "ddim_steps", 17, "--eval.ddim-steps"),
    (EvalConfig, "batch_size", 0, "--eval.batch-size"),
    (EvalConfig, "num_scenes", 0, "--eval.num-scenes"),
    (EvalConfig, "num_pictures", -1, "--eval.num-pictures"),
    (DataConfig, "train_scenes", 0, "--data.train-scenes"),
    (DataConfig, "bev_size", 4, "--data.bev-size"),
    (DataConfig, "num_threads", -1, "--data.num-threads"),
    (DataConfig, "path", "", "--data.path"),
]


@pytest.mark.parametrize("cls, field, value, flag", BAD_FIELDS)
def test_config_rejects_bad_values_naming_the_flag(cls, field, value, flag):
    with pytest.raises(ValueError, match=re.escape(flag)):
        cls(**{field: value})


def test_cli_rejects_bad_values_before_any_work(capsys):
    for args in (["--train.base-lr", "inf"], ["--train.warmup-fraction", "1.5"],
                 ["--model.num-modes", "0"], ["--data.num-workers", "2"]):  # fmt: skip
        with pytest.raises(SystemExit) as err:
            launcher.parse(["quickstart", *args])
        assert err.value.code == 2, args
    assert "--train.base-lr" in capsys.readouterr().err.replace("\n", "")


def _field_docstrings() -> dict[str, str]:
    """{"train.base_lr": its docstring, ...} from the source of cfjax.training.config."""
    tree = ast.parse(inspect.getsource(cfg_mod))
    sections = {"DataConfig": "data", "ModelConfig": "model", "TrainConfig": "train",
                "EvalConfig": "eval", "RunConfig": ""}  # fmt: skip
    docs = {}
    for node in tree.body:
        if not (isinstance(node, ast.ClassDef) and node.name in sections):
            continue
        body = node.body
        for a, b in zip(body, body[1:]):
            if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr):
                prefix = sections[node.name]
                docs[f"{prefix}.{a.target.id}" if prefix else a.target.id] = b.value.value
    return docs


def test_help_shows_each_fields_own_docstring(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "100")  # one column of panels
    docs = _field_docstrings()
    nested = {"data", "model", "train", "eval"}
    every = [
        f"{s}.{f.name}"
        for s, cls in (
            ("data", DataConfig),
            ("model", ModelConfig),
            ("train", TrainConfig),
            ("eval", EvalConfig),
        )  # fmt: skip
        for f in dataclasses.fields(cls)
    ] + [f.name for f in dataclasses.fields(RunConfig) if f.name not in nested]
    assert sorted(docs) == sorted(every), "every config field needs a docstring (its --help)"
    with pytest.raises(SystemExit):
        launcher.parse(["quickstart", "--help"])
    text = " ".join(re.sub(r"[│╭╮╰╯─]", " ", capsys.readouterr().out).split())
    for flag in ("--resume", "--overwrite", "--allow-config-change"):
        assert flag in text
    for key, doc in docs.items():
        flag = "--" + key.replace("_", "-")
        match = re.search(re.escape(flag) + r"[ ,]", text)
        assert match, flag
        help_text = text[match.end() : text.index("(default:", match.end())]
        assert " ".join(doc.split()) in help_text, (flag, help_text)


# --- Data sets: training never writes into one it did not create -------------------------


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    """The tiny world of real_chainflow (16 train, 4 test scenes, 16 x 16 BEV, VLM 8)."""
    folder = tmp_path_factory.mktemp("tiny") / "data"
    R.make_dataset(folder)
    return folder


def _snapshot(folder: pathlib.Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def test_training_never_rewrites_a_data_set_without_manifest(tiny_data, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(tiny_data, data)
    (data / "manifest.json").unlink()
    before = _snapshot(data)
    for synthetic in (None, True, False):
        cfg = DataConfig(path=str(data), synthetic=synthetic, train_scenes=8, test_scenes=4,
                         bev_size=16, vlm_dim=8)  # fmt: skip
        with pytest.raises(C.DataSetError, match=re.escape(str(data)) + ".*no manifest"):
            C.ensure_dataset(cfg)
        assert _snapshot(data) == before


def test_only_the_default_path_is_generated_unless_asked(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert DataConfig().may_generate and DataConfig(path="./data/synth/").may_generate
    assert not DataConfig(path="data/navsim").may_generate
    assert DataConfig(path="data/navsim", synthetic=True).may_generate
    assert not DataConfig(synthetic=False).may_generate
    typo = tmp_path / "data" / "navsm"
    with pytest.raises(C.DataSetError, match=re.escape(str(typo)) + ".*--data.synthetic True"):
        C.ensure_dataset(DataConfig(path=str(typo), train_scenes=4, test_scenes=4))
    assert not typo.exists()
    # Asked for: generated into an empty folder, then read as it is.
    typo.mkdir(parents=True)
    cfg = DataConfig(path=str(typo), synthetic=True, train_scenes=4, test_scenes=4,
                     bev_size=16, vlm_dim=8)  # fmt: skip
    manifest = C.ensure_dataset(cfg)
    assert manifest["splits"]["train"]["scenes"] == 4
    before = _snapshot(typo)
    assert C.ensure_dataset(dataclasses.replace(cfg, train_scenes=8)) == manifest
    assert _snapshot(typo) == before


# --- Checks before step 1 -------------------------------------------------------------------


def _cli(data: pathlib.Path, run: pathlib.Path, *extra: str) -> list[str]:
    return ["debug", "--data.path", str(data), "--workdir", str(run), "--eval.batch-size", "4",
            "--eval.num-scenes", "4", *extra]  # fmt: skip


def _no_test_split(src: pathlib.Path, dst: pathlib.Path) -> pathlib.Path:
    shutil.copytree(src, dst)
    shutil.rmtree(dst / "test")
    manifest = json.loads((dst / "manifest.json").read_text())
    del manifest["splits"]["test"]
    (dst / "manifest.json").write_text(json.dumps(manifest))
    return dst


@pytest.mark.parametrize(
    "case, extra, error",
    [
        ("no test split", (), r"no test/ split"),
        ("eval batch > test scenes", ("--eval.batch-size", "8"), r"--eval.batch-size 8 .* 4 test"),
        ("train batch > train scenes", ("--train.batch-size", "32"), r"--train.batch-size 32"),
        ("BEV size of another set", ("--data.bev-size", "64"), r"--data.bev-size is 64 .* 16"),
        ("VLM width of another set", ("--data.vlm-dim", "16"), r"--data.vlm-dim is 16 .* 8"),
    ],
)
def test_bad_data_set_fails_before_step_one(tiny_data, tmp_path, case, extra, error):
    data = _no_test_split(tiny_data, tmp_path / "data") if case == "no test split" else tiny_data
    run = tmp_path / "run"
    with pytest.raises(C.DataSetError, match=error):
        launcher.run(_cli(data, run, *extra))
    assert not list(run.rglob("checkpoints")), "nothing may be trained before the check"


def test_cli_reports_a_bad_data_set_in_one_line(tmp_path, capsys):
    missing = tmp_path / "nothing"
    argv = _cli(missing, tmp_path / "run", "--data.synthetic", "False")
    assert launcher.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: no data set at {missing}") and "Traceback" not in err
    assert not missing.exists()


@pytest.mark.parametrize(
    "error, code",
    [
        (ck.CheckpointWriteError("checkpoint step 4 in runs/x/stage1/checkpoints: no space left "
                                 "(12 MiB free); the partial step was removed"), 1),
        (__import__("cfjax.training.state", fromlist=["x"]).NonFiniteLossError(
            "step 3: loss=nan; newest checkpoint on disk is step 2"), 1),
        (ck.CheckpointMismatchError("train_state.params: float32[256] on disk"), 2),
    ],
)  # fmt: skip
def test_launchers_print_run_faults_in_one_line(monkeypatch, capsys, error, code):
    from experiments import main as main_launcher

    def fail(*args, **kwargs):
        raise error

    monkeypatch.setattr(launcher, "run", fail)
    monkeypatch.setattr(main_launcher, "main_job", fail)
    for entry in (lambda: launcher.main(["debug"]), lambda: main_launcher.main([])):
        assert entry() == code
        err = capsys.readouterr().err.strip()
        assert err == f"error: {error}" and "Traceback" not in err


# --- Resume with a changed config ------------------------------------------------------------


def _started_run(data: pathlib.Path, run: pathlib.Path) -> RunConfig:
    """A run folder as a killed run leaves it: config.json and a checkpoint folder."""
    config = launcher.parse(_cli(data, run))[0]
    C.prepare(config, resume=False, overwrite=False)
    (run / "stage1" / "checkpoints" / "2").mkdir(parents=True)
    return config


def test_resume_with_a_changed_config_is_refused(tiny_data, tmp_path):
    run = tmp_path / "run"
    config = _started_run(tiny_data, run)
    stored = (run / "config.json").read_text()
    with pytest.raises(C.ConfigChangedError, match=r"--train\.seed: 0 -> 1.*--allow-config"):
        launcher.run(_cli(tiny_data, run, "--resume", "--train.seed", "1"))
    with pytest.raises(C.ConfigChangedError, match=r"--model\.num-modes: None -> 8"):
        launcher.run(_cli(tiny_data, run, "--resume", "--model.num-modes", "8"))
    assert (run / "config.json").read_text() == stored
    # Evaluation and bookkeeping fields may change; asked for, any field may.
    changed = launcher.parse(_cli(tiny_data, run, "--eval.ddim-steps", "4",
                                  "--train.log-every", "5"))[0]  # fmt: skip
    C.prepare(changed, resume=True, overwrite=False)
    seed = dataclasses.replace(config, train=dataclasses.replace(config.train, seed=1))
    with pytest.warns(UserWarning, match=r"--train\.seed: 0 -> 1"):
        C.prepare(seed, resume=True, overwrite=False, allow_config_change=True)
    assert json.loads((run / "config.json").read_text())["train"]["seed"] == 1


def test_stage_spec_records_what_determines_the_stage(tiny_data):
    manifest = C.ensure_dataset(R.data_config(tiny_data))
    config = R.run_config(tiny_data, tiny_data.parent / "run", stage1=4, stage2=2)
    one = C.stage_identity(config, manifest, 1)
    two = C.stage_identity(config, manifest, 2)
    assert one["fields"]["train.stage1_steps"] == 4 and "train.stage2_steps" not in one["fields"]
    assert two["fields"]["train.stage2_steps"] == 2 and "model.flow_context" in two["fields"]
    assert "eval.ddim_steps" not in two["fields"] and "train.log_every" not in two["fields"]
    assert one["dataset"]["splits"] == {"test": 4, "train": 16}
    json.dumps(one)  # stored with each checkpoint as JSON


# --- Dead flags wired ------------------------------------------------------------------------


def test_loader_and_validation_flags_reach_the_stage(tiny_data, monkeypatch):
    calls = []
    monkeypatch.setattr(C, "make_iterator", lambda *a, **kw: calls.append(kw))
    manifest = C.ensure_dataset(R.data_config(tiny_data))
    config = R.run_config(tiny_data, tiny_data.parent / "run", stage1=4, stage2=0)
    config = dataclasses.replace(
        config,
        data=dataclasses.replace(config.data, num_threads=2, skip_bad_scenes=True),
        train=dataclasses.replace(config.train, eval_every=3),
    )
    spec = C._stage_spec(config, R.model_config(manifest, False), 1, 4, manifest=manifest)
    spec.make_data()
    assert calls[0]["num_threads"] == 2
    assert calls[0]["on_bad_scene"] == "skip"
    assert spec.validate_every == 3


# --- Multi-host launch from the environment -------------------------------------------------


@pytest.mark.parametrize(
    "env, error",
    [
        ({"CFJAX_DISTRIBUTED": "maybe"}, "CFJAX_DISTRIBUTED='maybe'"),
        ({"CFJAX_DISTRIBUTED": "1", "CFJAX_NUM_PROCESSES": "two"}, "CFJAX_NUM_PROCESSES='two'"),
        ({"CFJAX_DISTRIBUTED": "1", "CFJAX_COORDINATOR": "localhost"}, "host:port"),
        ({"CFJAX_DISTRIBUTED": "1", "CFJAX_NUM_PROCESSES": "2", "CFJAX_PROCESS_ID": "2"},
         "CFJAX_PROCESS_ID=2 must be below"),
    ],
)  # fmt: skip
def test_bad_distributed_environment_is_refused(monkeypatch, env, error):
    for name in ("CFJAX_DISTRIBUTED", "CFJAX_COORDINATOR", "CFJAX_NUM_PROCESSES",
                 "CFJAX_PROCESS_ID"):  # fmt: skip
        monkeypatch.delenv(name, raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    with pytest.raises(SystemExit, match=re.escape(error)):
        launch.distributed_from_env()


def test_distributed_is_off_unless_asked(monkeypatch):
    for value in (None, "", "0", "false"):
        if value is None:
            monkeypatch.delenv("CFJAX_DISTRIBUTED", raising=False)
        else:
            monkeypatch.setenv("CFJAX_DISTRIBUTED", value)
        assert launch.distributed_from_env() is False


# --- End to end ------------------------------------------------------------------------------


@pytest.mark.slow
def test_tiny_two_stage_run_end_to_end(tiny_data, tmp_path):
    run = tmp_path / "run"
    cfg = launcher.parse(_cli(tiny_data, run, "--eval.num-pictures", "1"))[0]
    results = C.train_and_evaluate(cfg)
    summary = results["debug"]
    assert summary["num_scenes"] == 4
    assert all(0.0 <= summary[k] <= 1.0 for k in ("pdms", "nc", "dac", "ttc", "ep", "comfort"))
    assert json.loads((run / "eval.json").read_text()) == results
    assert "| debug |" in (run / "eval.md").read_text()
    assert sorted(p.name for p in (run / "pictures").glob("*.png")) == ["debug_00.png"]
    for stage, steps in (("stage1", cfg.train.stage1_steps), ("stage2", cfg.train.stage2_steps)):
        lines = (run / stage / "metrics.jsonl").read_text().splitlines()
        logged = json.loads(lines[0])
        assert {"loss", "lr", "samples_per_second", "traj", "scorer"} <= set(logged)
        assert any((run / stage / "tensorboard").iterdir())
        assert ck.Checkpointer(run / stage / "checkpoints").steps()[-1] == steps
    stage2 = [json.loads(x) for x in (run / "stage2" / "metrics.jsonl").read_text().splitlines()]
    assert stage2[0]["diffusion"] > 0.0 and stage2[0]["refined_traj"] > 0.0
    # A second launch without --resume / --overwrite refuses to touch the run.
    with pytest.raises(ck.RunFolderExistsError):
        C.train_and_evaluate(cfg)
