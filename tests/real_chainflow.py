"""The tiniest real ChainFlow-VLA training setup, for the multi-device, 2-process and SIGKILL
tests (test_real_multidevice.py, test_real_training.py), which run the real model.

Everything goes through the library: the synthetic world (`cfjax.world.generate`), the grain
loader, `cfjax.training.pipeline._stage_spec` (the real objectives with online PDM targets,
the real trainable filter, data and validation) and `loop.run_stage`. Only the sizes are tiny:

- data: 16 train and 4 test scenes, 16 x 16 BEV rasters (8 channels), VLM width 8;
- encoder: one ViT block of width 32 with rank-2 LoRA on q and v, `encoder_pretrained=True`,
  so stage I trains the LoRA weights and leaves the ViT frozen, as the paper does. Its patch
  embedding has 8 * 8 * 8 * 32 = 2**14 weights, the FSDP threshold, so on an fsdp > 1 mesh one
  frozen parameter really is split;
- Chain: 4 modes, 1 refiner layer; scorer: 1 layer; Flow (stage II): 1 DiT block.
"""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np

from cfjax.experiments.configs import tiny_model
from cfjax.models import chainflow as cf
from cfjax.training import loop
from cfjax.training import pipeline as C
from cfjax.training.config import DataConfig, EvalConfig, RunConfig, TrainConfig, for_dataset

BEV_SIZE, VLM_DIM, TRAIN_SCENES, TEST_SCENES = 16, 8, 16, 4
BATCH = 8  # one sample per device on the (data 4, fsdp 2) mesh
MODEL = tiny_model()


def make_dataset(folder: pathlib.Path) -> dict:
    """Generate the tiny synthetic world into `folder` (shards of 6 scenes, one worker) and
    return its manifest as the main job reads it (`ensure_dataset`)."""
    from cfjax.world.generate import GenerateArgs, generate_dataset

    generate_dataset(
        GenerateArgs(
            out=str(folder), train=TRAIN_SCENES, test=TEST_SCENES, seed=0, shard_size=6,
            workers=1, vlm_dim=VLM_DIM, bev_size=BEV_SIZE,
        )
    )  # fmt: skip
    return read_manifest(folder)


def read_manifest(folder: pathlib.Path) -> dict:
    """The data set's manifest, read as the main job reads it."""
    return C.ensure_dataset(data_config(folder))


def data_config(folder: pathlib.Path) -> DataConfig:
    return DataConfig(
        path=str(folder), train_scenes=TRAIN_SCENES, test_scenes=TEST_SCENES, seed=0,
        bev_size=BEV_SIZE, vlm_dim=VLM_DIM,
    )  # fmt: skip


def run_config(data: pathlib.Path, workdir: pathlib.Path, stage1: int, stage2: int) -> RunConfig:
    """A RunConfig for the tiny world: batch 8, checkpoints every 2 steps, online PDM targets,
    validation on the 4 test scenes, 2 DDIM steps."""
    return RunConfig(
        name="tiny",
        workdir=str(workdir),
        data=data_config(data),
        model=MODEL,
        train=TrainConfig(
            stage1_steps=stage1,
            stage2_steps=stage2,
            batch_size=BATCH,
            base_lr=2e-3,
            log_every=1,
            checkpoint_every=2,
            keep_checkpoints=2,
            online_pdm_targets=True,
        ),  # fmt: skip
        eval=EvalConfig(num_scenes=TEST_SCENES, batch_size=4, num_pictures=0),
    )


def model_config(manifest: dict, use_flow: bool) -> cf.ChainFlowConfig:
    """The tiniest ChainFlow that still has every part (see the module docstring): the
    `tiny_model` preset, which the `debug` config and the CLI tests use too."""
    cfg = for_dataset(MODEL, manifest)
    return cfg if use_flow else dataclasses.replace(cfg, use_flow=False)


def stage_spec(
    config: RunConfig, manifest: dict, stage: int, init_params=None, validate: bool = True
) -> loop.StageSpec:
    """The library's stage spec for the tiny model (stage 2 has the Flow)."""
    steps = config.train.stage1_steps if stage == 1 else config.train.stage2_steps
    model = model_config(manifest, use_flow=stage == 2)
    spec = C._stage_spec(config, model, stage, steps, init_params, manifest=manifest)
    spec = dataclasses.replace(spec, progress=False)
    if not validate:
        spec = dataclasses.replace(spec, validate=None)
    return spec


def train_both_stages(
    config: RunConfig, manifest: dict, run_dir: pathlib.Path, mesh=None, validate: bool = True
):
    """Stage I then stage II from stage I, as `pipeline.train_stages` chains them; only
    stage II validates (one `plan` and one PDM-score compilation), and only if `validate`."""
    spec1 = stage_spec(config, manifest, 1, validate=False)
    one = loop.run_stage(spec1, run_dir / "stage1", mesh=mesh)
    spec2 = stage_spec(config, manifest, 2, init_params=C.stage_two_init(one), validate=validate)
    two = loop.run_stage(spec2, run_dir / "stage2", mesh=mesh)
    return one, two


def metrics_log(stage_dir: pathlib.Path) -> list[dict]:
    """The per-step metrics the loop wrote (metrics.jsonl), one row per step in step order:
    a resumed run appends again the steps after its checkpoint, the last row of a step wins."""
    import json

    rows = [json.loads(line) for line in (stage_dir / "metrics.jsonl").read_text().splitlines()]
    by_step = {r["step"]: r for r in rows if "loss" in r}
    return [by_step[s] for s in sorted(by_step)]


def host_leaves(state) -> list[np.ndarray]:
    import jax

    return [np.asarray(x) for x in jax.tree.leaves(jax.device_get(state))]


class ConcatenatedShards:
    """The global batch that `count` processes feed together, built in one process.

    Process i of `count` reads `make_iterator(..., batch // count, shard_index=i,
    shard_count=count)` (what `_stage_spec`'s make_data does under jax.distributed); the
    global batch is their rows in process order. A 1-process reference fed by this sees the
    same global batches as the multi-process run. Checkpointable like the grain iterator.
    """

    def __init__(self, config: RunConfig, stage: int, count: int):
        from cfjax.data.loader import make_iterator

        t = config.train
        path = str(pathlib.Path(config.data.path) / "train")
        self.its = [
            make_iterator(
                path, t.batch_size // count, seed=t.seed + stage, shard_index=i, shard_count=count
            )  # fmt: skip
            for i in range(count)
        ]

    def __next__(self) -> dict:
        parts = [next(it) for it in self.its]
        return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}

    def get_state(self) -> dict:
        return {str(i): it.get_state() for i, it in enumerate(self.its)}

    def set_state(self, state: dict) -> None:
        for i, it in enumerate(self.its):
            it.set_state(state[str(i)])


def leaf_paths(state) -> list[str]:
    """Key paths of `jax.tree.leaves(state)`, in the same order."""
    import jax

    return [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(state)[0]]


def shift_invariant(path: str, size: int) -> slice | None:
    """The query and key parts of a fused attention in-projection (entries 0:2D along the
    last axis of a (..., 3 D) qkv bias or kernel).

    Softmax is invariant to adding one constant to every logit of a query, so the loss does
    not depend on the key bias: its gradient is 0 in exact arithmetic and rounding noise in
    float32. The query bias b_q moves logit j by b_q . k_j, so its gradient is
    sum_j g_j (k_j - mean k): near 0 where a layer's keys are nearly equal, as the tiny
    scorer's candidates are after a few steps; the query and key kernels' gradients carry
    the same factor. AdamW divides the gradient by its own running
    RMS, so that noise moves the parameter by up to one learning rate per step in a
    direction set by rounding alone: two correct runs that reduce in a different order agree
    on these entries only to ~ the sum of the learning rates (measured: key biases up to
    1.0e-4 after 2 steps of lr <= 7.1e-4; once the layers were stacked and scanned, the
    scorer's self-attention query bias 6.5e-5 and query kernel 9.6e-5 after 6 steps with a
    learning-rate sum of 2.1e-3; every other parameter agrees to < 1e-5).
    """
    if ("in_proj" in path or "qkv" in path) and size % 3 == 0:
        return slice(0, 2 * size // 3)
    return None


def assert_params_close(
    got: list[np.ndarray], want: list[np.ndarray], paths: list[str], rtol: float,
    atol: float, lr_sum: float,
) -> None:  # fmt: skip
    """Every parameter to (rtol, atol), except query and key projections (`shift_invariant`), which
    must agree to 2 * lr_sum (each run moves them by at most about lr_sum)."""
    assert len(got) == len(want) == len(paths)
    for g, w, path in zip(got, want, paths):
        g, w = np.array(g, np.float64), np.array(w, np.float64)
        assert g.shape == w.shape, path
        # a bias is (3 D,) and a kernel (D, 3 D), with a leading L for stacked layers
        key = shift_invariant(path, w.shape[-1]) if w.ndim >= 1 else None
        if key is not None:
            assert np.max(np.abs(g[..., key] - w[..., key])) <= 2 * lr_sum, path
            g[..., key] = w[..., key]
        np.testing.assert_allclose(g, w, rtol=rtol, atol=atol, err_msg=path)


def lr_sum(config: RunConfig, steps: int) -> float:
    """Sum of the learning rates of the first `steps` steps of a stage of `config`."""
    from cfjax.training import optim

    t = config.train
    schedule = optim.learning_rate_schedule(steps, t.batch_size, t.base_lr, t.warmup_fraction)
    return float(sum(schedule(i) for i in range(steps)))
