"""Configs, the launcher's command line, the checks before step 1, the paired statistics of
eval tables. (The end-to-end CLI run of both stages is in test_real_training.py.)"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import json
import math
import os
import pathlib
import re
import shutil
import signal
import threading
import time

import jax
import numpy as np
import pytest
import real_chainflow as R

from cfjax.experiments import configs, launch
from cfjax.experiments import train as launcher
from cfjax.models.chainflow import ChainFlowConfig
from cfjax.training import checkpoints as ck
from cfjax.training import config as cfg_mod
from cfjax.training import evaluate as ev
from cfjax.training import pipeline as C
from cfjax.training.config import DataConfig, EvalConfig, RunConfig, TrainConfig

MANIFEST = {"world": {"bev": {"size": 64}, "vlm_dim": 48}, "bev_channels": list("abcdefgh")}


def test_registry_names_and_typo_suggestion():
    for name in ("quickstart", "debug", "paper", "table3_chain_only", "table3_chain_dit_bev",
                 "table3_chain_dit_vlm", "table3_chain_dit_bev_vlm", "table4_trajectory",
                 "table4_blocks8",
                 "table5_ddim2", "table5_ddim16"):  # fmt: skip
        assert configs.get_config(name).name == name
    with pytest.raises(KeyError, match="Did you mean 'quickstart'"):
        configs.get_config("quikstart")
    with pytest.raises(KeyError, match="table4_blocks8"):
        configs.get_config("table4_block8")


def test_every_config_is_a_whole_model_filled_from_the_data_set():
    manifest = dict(MANIFEST, bev_channels=list("abcde"))
    for name, cfg in configs.REGISTRY.items():
        assert isinstance(cfg.model, ChainFlowConfig), name
        m = cfg_mod.for_dataset(cfg.model, manifest)
        assert (m.encoder.image_size, m.encoder.in_channels) == ((64, 64), 5), name
        assert m.scorer.vlm_dim == 48, name
        want = m.encoder.d_model if cfg.model.flow_context == "bev" else 48
        assert m.flow.vlm_dim == want, name
        # nothing else changes
        assert cfg_mod.determining_fields(dataclasses.replace(cfg, model=m)) == (
            cfg_mod.determining_fields(cfg)
        ), name
    paper = configs.get_config("paper").model
    assert (paper.chain.num_modes, paper.flow.num_blocks, paper.encoder.d_model) == (64, 12, 256)
    assert configs.get_config("table4_blocks8").model.flow.num_blocks == 8
    assert configs.get_config("table4_trajectory").model.flow.space == "trajectory"
    assert not configs.get_config("table3_chain_only").model.use_flow
    assert configs.get_config("table5_ddim12").model.ddim_steps == 12
    # the quickstart model as the main job has trained it
    q = configs.get_config("quickstart").model
    assert (q.encoder.lora_rank, q.flow.prediction, q.encoder.d_model) == (8, "sample", 64)
    with pytest.raises(C.DataSetError, match=r"BEV size 60 .* patch size 8.*--model\.encoder"):
        cfg_mod.for_dataset(q, dict(MANIFEST, world={"bev": {"size": 60}, "vlm_dim": 8}))


def test_config_json_round_trip():
    for name, cfg in configs.REGISTRY.items():
        stored = json.loads(json.dumps(dataclasses.asdict(cfg)))
        assert cfg_mod.config_from_dict(stored) == cfg, name
    # a field an older version wrote is dropped, a missing one keeps its default
    stored = dataclasses.asdict(configs.get_config("debug"))
    stored["train"]["retired_field"] = 1
    del stored["eval"]["num_pictures"]
    back = cfg_mod.config_from_dict(stored)
    assert back.eval.num_pictures == EvalConfig().num_pictures


def test_cli_overrides_and_flags(capsys):
    cfg = launcher.parse(
        ["table5_ddim12", "--train.stage1-steps", "7", "--model.flow.num-blocks", "8",
         "--model.chain.num-modes", "4", "--resume"]
    )  # fmt: skip
    assert (cfg.train.stage1_steps, cfg.model.flow.num_blocks, cfg.model.ddim_steps) == (7, 8, 12)
    assert cfg.model.chain.num_modes == 4 and cfg.name == "table5_ddim12"
    assert cfg.resume and not cfg.overwrite and not cfg.allow_config_change
    cfg = launcher.parse(["quickstart", "--resume", "--allow-config-change"])
    assert cfg.resume and cfg.allow_config_change and not cfg.overwrite
    assert launcher.parse(["quickstart"]) == configs.get_config("quickstart")
    with pytest.raises(SystemExit) as err:
        launcher.parse(["quikstart"])
    assert err.value.code == 2 and "Did you mean 'quickstart'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as err:
        launcher.parse(["quickstart", "--resume", "--overwrite"])
    assert err.value.code == 2
    assert "--resume and --overwrite exclude each other" in capsys.readouterr().err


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


def test_run_config_checks_name_the_flag():
    lora = dataclasses.replace(ChainFlowConfig().encoder, lora_rank=-1)
    with pytest.raises(ValueError, match=re.escape("--model.encoder.lora-rank")):
        RunConfig(model=dataclasses.replace(ChainFlowConfig(), encoder=lora))
    with pytest.raises(ValueError, match=re.escape("--resume and --overwrite")):
        RunConfig(resume=True, overwrite=True)
    with pytest.raises(ValueError, match=re.escape("--name")):
        RunConfig(name="a/b")


@pytest.mark.parametrize(
    "args, says",
    [
        (["--train.base-lr", "inf"], "--train.base-lr"),
        (["--train.warmup-fraction", "1.5"], "--train.warmup-fraction"),
        (["--model.chain.num-modes", "0"], "num_modes"),
        (["--model.encoder.lora-rank", "-1"], "--model.encoder.lora-rank"),
        (["--model.ddim-steps", "17"], "ddim_steps"),
        (["--model.flow.space", "noise"], "--model.flow.space"),
        (["--data.num-workers", "2"], "--data.num-workers"),
    ],
)
def test_cli_rejects_bad_values_before_any_work(capsys, args, says):
    with pytest.raises(SystemExit) as err:
        launcher.parse(["quickstart", *args])
    assert err.value.code == 2, args
    assert says in " ".join(re.sub(r"[│╭╮╰╯─]", " ", capsys.readouterr().err).split())


def _field_docstrings(module, classes: dict[str, str]) -> dict[str, str]:
    """{"train.base_lr": its docstring, ...} from the source of `module`: the string that
    follows each field of the named classes (class name -> flag prefix)."""
    tree = ast.parse(inspect.getsource(module))
    docs = {}
    for node in tree.body:
        if not (isinstance(node, ast.ClassDef) and node.name in classes):
            continue
        body = node.body
        for a, b in zip(body, body[1:]):
            if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr):
                prefix = classes[node.name]
                docs[f"{prefix}.{a.target.id}" if prefix else a.target.id] = b.value.value
    return docs


def _model_field_docstrings() -> dict[str, str]:
    """Field docstrings of the model's configs (the --model.* flags) that exist."""
    from cfjax.models import chain, chainflow, encoder, flow, scorer

    docs = _field_docstrings(chainflow, {"ChainFlowConfig": "model"})
    for module, cls, prefix in ((encoder, "EncoderConfig", "model.encoder"),
                                (chain, "ChainConfig", "model.chain"),
                                (flow, "FlowConfig", "model.flow"),
                                (scorer, "ScorerConfig", "model.scorer")):  # fmt: skip
        docs.update(_field_docstrings(module, {cls: prefix}))
    return docs


def test_help_shows_each_fields_own_docstring(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "100")  # one column of panels
    docs = _field_docstrings(
        cfg_mod, {"DataConfig": "data", "TrainConfig": "train", "EvalConfig": "eval",
                  "RunConfig": ""},
    )  # fmt: skip
    nested = {"data", "model", "train", "eval"}
    every = [
        f"{s}.{f.name}"
        for s, cls in (("data", DataConfig), ("train", TrainConfig), ("eval", EvalConfig))
        for f in dataclasses.fields(cls)
    ] + [f.name for f in dataclasses.fields(RunConfig) if f.name not in nested - {"model"}]
    assert sorted(docs) == sorted(every), "every config field needs a docstring (its --help)"
    docs = {k: v for k, v in docs.items() if k not in nested} | _model_field_docstrings()
    with pytest.raises(SystemExit) as err:
        launcher.parse(["debug", "--help"])
    assert err.value.code == 0
    text = " ".join(re.sub(r"[│╭╮╰╯─]", " ", capsys.readouterr().out).split())
    for flag in ("--resume", "--overwrite", "--allow-config-change", "--model.chain.num-modes",
                 "--model.flow.num-blocks", "--model.encoder.lora-rank"):  # fmt: skip
        assert flag in text
    for key, doc in docs.items():
        flag = cfg_mod.flag(key)
        match = re.search(re.escape(flag) + r"[ ,]", text)
        assert match, flag
        help_text = text[match.end() : text.index("(default:", match.end())]
        assert " ".join(doc.split()) in help_text, (flag, help_text)
    # the config list, with each config's description
    for argv in (["--help"], ["--list"]):
        with pytest.raises(SystemExit) as err:
            launcher.parse(argv)
        assert err.value.code == 0
        text = " ".join(re.sub(r"[│╭╮╰╯─]", " ", capsys.readouterr().out).split())
        for name, cfg in configs.REGISTRY.items():
            assert name in text and " ".join(cfg.description.split()[:4]) in text, name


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
    from cfjax.experiments import main as main_launcher

    def fail(*args, **kwargs):
        raise error

    monkeypatch.setattr(launcher, "run", fail)
    monkeypatch.setattr(main_launcher, "main_job", fail)
    for entry in (lambda: launcher.main(["debug"]), lambda: main_launcher.main([])):
        assert entry() == code
        err = capsys.readouterr().err.strip()
        assert err == f"error: {error}" and "Traceback" not in err


def test_main_job_seed_flag_sets_every_stages_train_seed(monkeypatch, capsys):
    from cfjax.experiments import main as main_launcher

    seen = {}

    def record(run_dir, **kwargs):
        seen.update(kwargs, run_dir=run_dir)

    monkeypatch.setattr(main_launcher, "main_job", record)
    assert main_launcher.main(["--seed", "3", "--run-dir", "runs/seed3"]) == 0
    assert seen["train"] == {"seed": 3} and seen["run_dir"] == "runs/seed3"
    config = main_launcher.main_config(seen["run_dir"], train=seen["train"])
    assert config.train.seed == 3 and config.data.seed == 0 and config.workdir == "runs/seed3"
    monkeypatch.undo()
    # A negative seed is refused before anything runs, naming the field.
    assert main_launcher.main(["--seed", "-1", "--run-dir", "/nonexistent/run"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "train.seed" in err and "Traceback" not in err


# --- Resume with a changed config ------------------------------------------------------------


def _started_run(data: pathlib.Path, run: pathlib.Path) -> RunConfig:
    """A run folder as a killed run leaves it: config.json and a checkpoint folder."""
    config = launcher.parse(_cli(data, run))
    C.prepare(config)
    (run / "stage1" / "checkpoints" / "2").mkdir(parents=True)
    return config


def test_resume_with_a_changed_config_is_refused(tiny_data, tmp_path):
    run = tmp_path / "run"
    config = _started_run(tiny_data, run)
    stored = (run / "config.json").read_text()
    # config.json holds the model as built for the data set
    assert json.loads(stored)["model"]["encoder"]["image_size"] == [16, 16]
    with pytest.raises(C.ConfigChangedError, match=r"--train\.seed: 0 -> 1.*--allow-config"):
        launcher.run(_cli(tiny_data, run, "--resume", "--train.seed", "1"))
    with pytest.raises(C.ConfigChangedError, match=r"--model\.chain\.num-modes: 4 -> 8"):
        launcher.run(_cli(tiny_data, run, "--resume", "--model.chain.num-modes", "8"))
    with pytest.raises(C.ConfigChangedError, match=r"--model\.flow\.num-blocks: 1 -> 2"):
        launcher.run(_cli(tiny_data, run, "--resume", "--model.flow.num-blocks", "2"))
    assert (run / "config.json").read_text() == stored
    # Evaluation and bookkeeping fields may change, and so may the placeholders the data set
    # fills; asked for, any field may.
    changed = launcher.parse(_cli(tiny_data, run, "--model.ddim-steps", "4", "--train.log-every",
                                  "5", "--model.flow.remat", "--model.encoder.image-size",
                                  "32", "32", "--resume"))  # fmt: skip
    C.prepare(changed)
    seed = dataclasses.replace(config, train=dataclasses.replace(config.train, seed=1))
    with pytest.warns(UserWarning, match=r"--train\.seed: 0 -> 1"):
        C.prepare(dataclasses.replace(seed, resume=True, allow_config_change=True))
    assert json.loads((run / "config.json").read_text())["train"]["seed"] == 1


def test_stage_spec_records_what_determines_the_stage(tiny_data):
    manifest = C.ensure_dataset(R.data_config(tiny_data))
    config = R.run_config(tiny_data, tiny_data.parent / "run", stage1=4, stage2=2)
    one = C.stage_identity(config, manifest, 1)
    two = C.stage_identity(config, manifest, 2)
    assert one["fields"]["train.stage1_steps"] == 4 and "train.stage2_steps" not in one["fields"]
    assert two["fields"]["train.stage2_steps"] == 2 and "model.flow_context" in two["fields"]
    assert two["fields"]["model.flow.num_blocks"] == 1
    assert not any(k.startswith("model.flow.") for k in one["fields"])
    assert one["fields"]["model.chain.num_modes"] == 4
    for key in ("model.ddim_steps", "model.flow.remat", "train.log_every", "resume",
                "model.encoder.image_size", "model.flow.vlm_dim"):  # fmt: skip
        assert key not in two["fields"], key
    assert one["dataset"]["splits"] == {"test": 4, "train": 16}
    assert one["dataset"]["bev_channels"] == manifest["bev_channels"]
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
    assert spec.validates_at(3) and not spec.validates_at(2)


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


def test_compilation_cache_helper(monkeypatch, tmp_path):
    import jax

    before = jax.config.jax_compilation_cache_dir
    try:
        monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "env"))
        assert launch.enable_compilation_cache() == str(tmp_path / "env")
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "env")
        monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR")
        monkeypatch.chdir(tmp_path)
        assert launch.enable_compilation_cache() == str(tmp_path / ".cache" / "jax")
        assert launch.enable_compilation_cache("given") == str(tmp_path / "given")
        import cfjax

        assert cfjax.enable_compilation_cache is launch.enable_compilation_cache
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


def test_distributed_is_off_unless_asked(monkeypatch):
    for value in (None, "", "0", "false"):
        if value is None:
            monkeypatch.delenv("CFJAX_DISTRIBUTED", raising=False)
        else:
            monkeypatch.setenv("CFJAX_DISTRIBUTED", value)
        assert launch.distributed_from_env() is False


# --- Paired statistics of eval tables -------------------------------------------------------


def _evaluation(pdms, ids=None) -> ev.Evaluation:
    pdms = np.asarray(pdms, np.float64)
    per_scene = {k: pdms for k in ev.SUBSCORES}
    ids = np.arange(len(pdms)) if ids is None else np.asarray(ids)
    return ev.Evaluation(ev.summarize(per_scene), per_scene, ids)


def test_paired_difference_by_hand(tmp_path):
    # d = a - b = (0.5, 0, 0.2, 0.2): mean 0.225; deviations (0.275, -0.225, -0.025, -0.025),
    # sum of squares 0.1275, std (ddof 1) sqrt(0.1275 / 3) = 0.206155, se = 0.206155 / 2.
    base = _evaluation([0.5, 0.5, 0.6, 0.7])
    better = _evaluation([1.0, 0.5, 0.8, 0.9])
    # d = (0.1, -0.1, 0, 0): mean 0, within 2 SE
    same = _evaluation([1.1, 0.4, 0.8, 0.9])
    paired = ev.paired_differences({"base": base, "better": better, "same": same})
    assert list(paired) == ["better", "same"]
    p = paired["better"]
    assert p.versus == "base" and p.num_scenes == 4
    assert p.diff == pytest.approx(0.225) and p.se == pytest.approx(0.1030776, rel=1e-6)
    assert not p.within  # 0.225 > 2 * 0.1031
    q = paired["same"]
    assert q.versus == "better" and q.diff == pytest.approx(0.0, abs=1e-12) and q.within
    table = ev.write_report(tmp_path, {k: e.summary for k, e in
                                       {"base": base, "better": better, "same": same}.items()},
                            paired)  # fmt: skip
    rows = table.splitlines()
    assert "ΔPDMS vs row above ± SE" in rows[0]
    assert rows[2].endswith("| 4 | |")
    assert rows[3].endswith("| +22.50 ± 10.31 |")
    assert rows[4].endswith("(within 2 SE) |") and "+0.00 ± 4.08" in rows[4]
    stored = json.loads((tmp_path / "eval_paired.json").read_text())
    assert stored["better"]["within_2se"] is False and stored["same"]["within_2se"] is True
    assert (tmp_path / "eval.md").read_text() == table + "\n"
    with pytest.raises(ValueError, match="different scenes"):
        ev.paired_differences({"a": base, "b": _evaluation([1, 1, 1, 1], ids=[0, 1, 2, 9])})
    # without paired statistics the table is as before
    assert "ΔPDMS" not in ev.markdown_table({"base": base.summary})


def test_decision_summary_and_extra_columns_by_hand():
    from cfjax.world.scenes import FACTS

    red, closed = FACTS.index("red_light"), FACTS.index("closed_exit")
    fact = np.array([red, red, red, red, closed, closed])
    correct = np.array([True, False, True, True, False, False])
    out = ev.decision_summary(correct, fact)
    assert out["decision"] == pytest.approx(3 / 6)
    assert out["decision_red_light"] == pytest.approx(3 / 4)
    assert out["decision_closed_exit"] == 0.0 and "decision_hazard" not in out
    row = {k: 0.5 for k in ev.SUBSCORES} | {"tlc": 1.0, "crc": 0.25, "extended": 0.125}
    table = ev.markdown_table({"a": row | out, "b": row | out})
    head = table.splitlines()[0]
    assert (
        head.index("C |")
        < head.index("TLC")
        < head.index("ext. PDMS")
        < head.index("decision acc.")
        < head.index("acc. closed exit")
    )
    assert "| 100.00 | 25.00 | 12.50 | 50.00 | 0.00 | 75.00 |" in table.splitlines()[2]
    # a column only some rows have is left out
    assert "TLC" not in ev.markdown_table({"a": row, "b": {k: 0.5 for k in ev.SUBSCORES}})


# --- Packaging --------------------------------------------------------------------------------


def test_wheel_holds_no_top_level_experiments_package():
    import importlib
    import tomllib

    import setuptools

    repo = pathlib.Path(__file__).resolve().parents[1]
    project = tomllib.loads((repo / "pyproject.toml").read_text())
    include = project["tool"]["setuptools"]["packages"]["find"]["include"]
    found = setuptools.find_packages(str(repo), include=include)
    assert "cfjax.experiments" in found and "cfjax.training" in found
    assert not [p for p in found if not p.startswith("cfjax")], found
    module, _, attr = project["project"]["scripts"]["cfjax-train"].partition(":")
    assert getattr(importlib.import_module(module), attr) is launcher.main
    # the checkout shims run the packaged launchers
    from cfjax.experiments import main as main_launcher
    from experiments import main as main_shim
    from experiments import train as train_shim

    assert train_shim.main is launcher.main and main_shim.main is main_launcher.main


# --- The main job's rows side by side ----------------------------------------------------------


def test_rows_side_by_side_give_results_in_task_order_and_a_failure_waits_for_the_rest(capsys):
    from cfjax.experiments.main import run_tasks

    finished = []

    def slow(stop):
        time.sleep(0.5)  # still running when the other row fails
        finished.append("slow")
        return 1

    def broken(stop):
        raise ValueError("row broke")

    done, took = run_tasks({"slow": slow, "quick": lambda stop: 2}, side_by_side=True)
    assert list(done.items()) == [("slow", 1), ("quick", 2)] and set(took) == {"slow", "quick"}
    finished.clear()
    with pytest.raises(ValueError, match="row broke"):
        run_tasks({"slow": slow, "broken": broken}, side_by_side=True)
    assert finished == ["slow"]  # what the other row trains is not thrown away
    err = capsys.readouterr().err
    assert "broken failed (ValueError: row broke); still running: slow" in err
    with pytest.raises(ValueError, match="row broke"):  # in turn: the first failure ends it
        run_tasks({"broken": broken, "slow": slow}, side_by_side=False)
    assert finished == ["slow"]


def test_ctrl_c_while_rows_run_side_by_side_stops_them_and_is_raised():
    from cfjax.experiments.main import run_tasks

    seen, started = [], threading.Barrier(2, timeout=60)

    def row(stop):
        started.wait()
        os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C reaches the main thread, which waits
        seen.append(stop.wait(60))

    def other(stop):
        started.wait()
        seen.append(stop.wait(60))

    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            run_tasks({"a": row, "b": other}, True)
    finally:
        signal.signal(signal.SIGINT, previous)
    assert seen == [True, True]  # both rows were told to stop, and had ended


def test_a_stage_lowered_ahead_is_the_program_the_stage_compiles(tiny_data, tmp_path):
    """`loop.lower_stage` (shapes only: no state, no step) gives the very program that
    `run_stage` compiles from its state and prefetched batch (`loop._set_up`,
    `DevicePrefetch`), so a compile ahead fills the compilation cache the stage reads.
    The real tiny stage I: its batch holds an int64 scene id and its Chain a scan."""
    from cfjax.training import loop

    manifest = R.read_manifest(tiny_data)
    config = R.run_config(tiny_data, tmp_path, 1, 2)
    config = dataclasses.replace(
        config, train=dataclasses.replace(config.train, online_pdm_targets=False)
    )  # the PDM score would be most of the tracing time
    spec = R.stage_spec(config, manifest, 1, validate=False)
    ahead = loop.lower_stage(spec).as_text()
    mesh, _, _, state, _, train_step = loop._set_up(spec, None)
    batch, _ = next(loop.DevicePrefetch(spec.make_data(), mesh, 0, 1))
    assert ahead == train_step.lower(state, batch, jax.random.key(spec.seed + 1)).as_text()


@pytest.mark.parametrize("section, values", [("train", {"stage2_steps": 0}),
                                             ("model", {"use_flow": False})])  # fmt: skip
def test_main_job_without_a_flow_is_refused_naming_the_field(section, values):
    from cfjax.experiments.main import main_config

    with pytest.raises(ValueError, match=re.escape(f"{section}.{next(iter(values))}")):
        main_config("runs/x", **{section: values})
