"""`experiments.train paper` on a packed NAVSIM set (the bridge fixture, train + test splits,
with the `vlm` and `cam` shard groups), then `python -m cfjax.navsim.evaluate RUN_DIR --data
OUT --split test`.

The fixture has no camera images and no VLM states; `tests/navsim_staging.py` adds stand-ins
(small real JPEGs, random bf16 states of 40 x 24). The `paper` config's code path runs on
the 4 cameras (resized to 28 x 56, 14-pixel patches) with the Flow on the VLM states, a tiny
model (the flags below); stage I and stage II train with online PDM targets. It is
compile-bound: one module-level run is shared by the tests that read its outputs. The BEV
input is covered by the cheap config checks of `test_the_trainer_checks_a_packed_set`.
"""

from __future__ import annotations

import dataclasses
import json
import sys

import numpy as np
import procs
import pytest
from conftest import FIXTURES, REPO
from navsim_staging import VLM_SHAPE, fixture_scenes, write_staging

from cfjax.data import navsim as NP
from cfjax.data.loader import SceneInputs, dataset_padding, pad_config
from cfjax.navsim import evaluate as E
from cfjax.navsim.predictions import read_predictions

ROOT = FIXTURES / "navsim_bridge"
TEST = ["3d681aeeab99f225", "ade5a924cec24c2e", "101c8efa367382aa", "bc9717180ae5c13d",
        "728010d2db6b8af6", "8ad306de3a856ad2", "8e58ae95483fa564", "bed62b09053a7a40"]  # fmt: skip
# The paper config's every part at the least cost: a 4 x 4-patch ViT of width 32 on the
# 64-pixel raster, d_model 16, 4 modes, one layer / block each, 2 DDIM steps.
TINY = (
    "--model.encoder.patch-size 16 --model.encoder.width 32 --model.encoder.depth 1 "
    "--model.encoder.num-heads 2 --model.encoder.num-registers 1 "
    "--model.encoder.num-scene-tokens 4 --model.encoder.d-model 16 --model.encoder.lora-rank 2 "
    "--model.no-encoder-pretrained --model.chain.d-model 16 --model.chain.d-ffn 32 "
    "--model.chain.num-heads 2 --model.chain.num-modes 4 --model.chain.num-refiner-layers 1 "
    "--model.chain.refiner-num-heads 1 --model.flow.d-model 16 --model.flow.num-heads 2 "
    "--model.flow.d-ffn 32 --model.flow.num-blocks 1 --model.flow.vlm-dim 16 "
    "--model.scorer.d-model 16 --model.scorer.d-ffn 32 --model.scorer.num-heads 1 "
    "--model.scorer.num-layers 1 --model.scorer.vlm-dim 16 --model.ddim-steps 2"
).split()
# The release's input: 4 cameras (reduced to 28 x 56 pixels) and the VLM states.
CAMERAS = ("--data.scene-input cameras --data.image-size 28 56 --model.encoder.patch-size 14 "
           f"--data.vlm-dim {VLM_SHAPE[1]}").split()  # fmt: skip
RUN = ("--train.stage1-steps 2 --train.stage2-steps 2 --train.batch-size 4 --train.log-every 1 "
       "--train.checkpoint-every 2 --eval.batch-size 4 --eval.num-scenes 8 "
       "--eval.num-pictures 0").split()  # fmt: skip

pytestmark = pytest.mark.skipif(not (ROOT / "logs").is_dir(), reason=f"fixture {ROOT} absent")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """The fixture packed as one set with both shard groups: 35 train scenes, then the 8 TEST
    scenes --add'ed."""
    base = tmp_path_factory.mktemp("navsim_train")
    train = sorted(set(fixture_scenes(ROOT)) - set(TEST))
    write_staging(ROOT, base / "st_train", tokens=train, groups=("vlm", "cam"))
    write_staging(ROOT, base / "st_test", tokens=TEST, groups=("vlm", "cam"))
    out = base / "packed"
    assert NP.main(["pack", str(base / "st_train"), str(out), "--split", "train"]) == 0
    assert NP.main(["pack", str(base / "st_test"), str(out), "--split", "test", "--add"]) == 0
    return base, out


def _args(out, workdir, *extra) -> list[str]:
    return ["paper", "--data.path", str(out), "--workdir", str(workdir), *TINY, *RUN, *extra]


def test_the_trainer_checks_a_packed_set(dataset, tmp_path):
    """What `prepare` refuses before step 1, naming the option to pass."""
    from cfjax.experiments.train import parse
    from cfjax.training import pipeline
    from cfjax.training.config import DataSetError, for_dataset

    _, out = dataset
    manifest = json.loads((out / "manifest.json").read_text())
    d = VLM_SHAPE[1]
    # paper's VLM width (1536) is not the pack's: the message gives the flag and value.
    config = parse(_args(out, tmp_path / "a", "--model.flow-context", "bev"))
    with pytest.raises(DataSetError, match=f"--data.vlm-dim {d}"):
        pipeline.check_dataset(config, manifest)
    # A set without VLM states (as packed without the vlm group): a Flow that reads them is
    # refused, naming --model.flow-context bev; cameras are refused without the cam group.
    bare = {**manifest, "shard_groups": [], "world": {**manifest["world"], "vlm_dim": 64},
            "navsim": {**manifest["navsim"], "vlm_length": 0}}  # fmt: skip
    config = parse(_args(out, tmp_path / "b", "--data.vlm-dim", "64"))
    with pytest.raises(DataSetError, match="--model.flow-context bev"):
        pipeline.check_dataset(config, bare)
    config = parse(_args(out, tmp_path / "b2", *CAMERAS[:-2], "--data.vlm-dim", "64",
                         "--model.flow-context", "bev"))  # fmt: skip
    with pytest.raises(DataSetError, match="--data.scene-input bev"):
        pipeline.check_dataset(config, bare)
    # ... a stage-I planner needs no VLM states.
    config = parse(_args(out, tmp_path / "c", "--data.vlm-dim", "64", "--train.stage2-steps",
                         "0"))  # fmt: skip
    pipeline.check_dataset(config, bare)
    # The BEV input on the set with both groups: the raster, 8 channels, one view; the loader
    # then reads neither group (stage II with a BEV-context Flow).
    config = parse(_args(out, tmp_path / "d", "--data.vlm-dim", str(d), "--model.flow-context",
                         "bev"))  # fmt: skip
    pipeline.check_dataset(config, manifest)
    model = for_dataset(config.model, manifest, config.data)
    assert model.encoder.image_size == (64, 64) and model.encoder.in_channels == 8
    assert pipeline.scene_inputs(config, model) == SceneInputs(vlm=False)
    # Cameras: 4 views of --data.image-size, 3 channels; 16-pixel patches do not divide it.
    config = parse(_args(out, tmp_path / "e", *CAMERAS))
    pipeline.check_dataset(config, manifest)
    model = for_dataset(config.model, manifest, config.data)
    assert (model.encoder.image_size, model.encoder.num_views, model.encoder.in_channels) == (
        (28, 56), 4, 3)  # fmt: skip
    assert model.flow.vlm_dim == model.scorer.vlm_dim == d
    assert pipeline.scene_inputs(config, model) == SceneInputs(vlm=True, cameras=(28, 56))
    stage_one = pipeline.scene_inputs(config, dataclasses.replace(model, use_flow=False))
    assert not stage_one.vlm  # stage I never opens vlm/
    config = parse(_args(out, tmp_path / "f", *CAMERAS[:-4], "--data.vlm-dim", str(d)))
    with pytest.raises(DataSetError, match="--model.encoder.patch-size 14"):
        pipeline.check_dataset(config, manifest)
    # The loader's padding is the set's (maxima over both splits); VLM length the set's L,
    # 1 when the vlm group is not read.
    pad = dataset_padding(str(out / "train"))  # what every loader call pads to (pad=None)
    assert (pad.polygons, pad.vertices, pad.centerline, pad.agents, pad.vlm_length) == (
        *(manifest["navsim"]["padding"][k] for k in NP.SIZE_FIELDS),
        VLM_SHAPE[0],
    )
    assert pad_config(manifest, read_vlm=False).vlm_length == 1
    assert pad_config({"splits": {}}) == type(pad)()  # synthetic sets: defaults


@pytest.fixture(scope="module")
def trained(dataset):
    """`python -m experiments.train paper` on the packed set, both stages, online PDM
    targets, in its own process: there it compiles with LLVM at -O0 (`procs.O0_XLA_FLAGS`),
    a third of the compile time, which this process cannot use (see
    conftest.FAST_COMPILE_FLAGS); nothing here compares its numbers with this process's."""
    base, out = dataset
    run_dir = base / "run"
    env = procs.o0_env()
    cmd = [sys.executable, "-m", "experiments.train", *_args(out, run_dir, *CAMERAS)]
    procs.run("experiments.train paper (packed set)", cmd, timeout=3600, env=env, cwd=str(REPO))
    return base, out, run_dir


def test_paper_trains_both_stages_on_the_packed_set(trained):
    _, _, run_dir = trained
    config = json.loads((run_dir / "config.json").read_text())
    assert config["name"] == "paper" and config["train"]["online_pdm_targets"]
    assert config["model"]["flow_context"] == "vlm" and config["data"]["scene_input"] == "cameras"
    enc = config["model"]["encoder"]
    assert (enc["image_size"], enc["num_views"], enc["in_channels"]) == ([28, 56], 4, 3)
    assert config["model"]["flow"]["vlm_dim"] == VLM_SHAPE[1]
    for stage in ("stage1", "stage2"):
        lines = (run_dir / stage / "metrics.jsonl").read_text().splitlines()
        rows = [json.loads(x) for x in lines]
        steps = [r for r in rows if "loss" in r]
        assert [r["step"] for r in steps] == [1, 2], stage
        assert all(np.isfinite(r["loss"]) for r in steps), stage
        assert (run_dir / stage / "checkpoints" / "2").is_dir(), stage
    summary = json.loads((run_dir / "eval.json").read_text())["paper"]
    assert 0.0 <= summary["pdms"] <= 1.0


def test_evaluate_the_run_on_the_test_split(trained, capsys):
    _, out, run_dir = trained
    dest = run_dir / "navsim_test"
    rc = E.main([str(run_dir), "--data", str(out), "--split", "test", "--out", str(dest),
                 "--batch-size", "8"])  # fmt: skip
    printed = capsys.readouterr().out
    assert rc == 0 and "N = 8 tokens, 8 scored" in printed and "0 failed, 0 skipped" in printed
    pred = read_predictions(dest / "predictions.npz", expected_tokens=TEST)
    assert pred["meta"]["method"] == "paper" and pred["meta"]["ddim_steps"] == 2
    assert pred["meta"]["split"] == "test"
    assert pred["meta"]["tokens_sha256"] == NP.token_list_sha256(TEST)
    with np.load(dest / "cfjax_scores.npz") as z:
        for name in E.NAVSIM_NAMES.values():
            assert ((z[name] >= 0) & (z[name] <= 1)).all(), name
    # Several splits: evaluate needs --split.
    assert E.main([str(run_dir), "--data", str(out), "--out", str(dest)]) == 2
    assert "pass --split" in capsys.readouterr().err
