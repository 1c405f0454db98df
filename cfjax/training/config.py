"""Run configuration: frozen dataclasses shared by the launcher, the loop and evaluation.

The named configs (quickstart, paper, the ablations) live in `experiments/configs.py`.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

# as cfjax.models.layers.COMPUTE_DTYPES (kept here so that configs import without JAX)
COMPUTE_DTYPES = ("float32", "bfloat16")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Where the scenes come from; a missing synthetic set is generated on first use."""

    path: str = "data/synth"
    synthetic: bool = True
    train_scenes: int = 2000
    test_scenes: int = 200
    seed: int = 0
    bev_size: int = 64
    vlm_dim: int = 64
    num_workers: int = 0


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """The ChainFlow-VLA model (see cfjax.models.chainflow for what each field sets)."""

    preset: Literal["small", "paper"] = "small"
    d_model: int | None = None
    num_modes: int | None = None
    dit_blocks: int | None = None
    num_refiner_layers: int | None = None
    use_flow: bool = True
    # What the Flow cross-attends to: VLM hidden states (the paper) or the BEV scene tokens
    # (Table 3's "Chain + DiT" row).
    flow_context: Literal["vlm", "bev"] = "vlm"
    flow_space: Literal["residual", "trajectory"] = "residual"
    use_proposal_tokens: bool = False
    # What the DiT predicts: the noise (the release) or the clean residual ("sample"): with a
    # few hundred stage-II steps the eps model's shrunken predictions are amplified by DDIM
    # (see FlowConfig.prediction), a sample model starts as "proposal unchanged".
    flow_prediction: Literal["epsilon", "sample"] = "epsilon"
    lora_rank: int = 8
    remat_dit: bool = False
    # Activations and matmuls in bfloat16 over float32 parameters and optimiser state
    # (--model.compute-dtype bfloat16); kinematics, diffusion update, losses and the PDM
    # targets stay float32. Meant for GPUs; on a CPU measure first (benchmarks/train.py --bf16).
    compute_dtype: Literal["float32", "bfloat16"] = "float32"

    def __post_init__(self):
        if self.compute_dtype not in COMPUTE_DTYPES:
            raise ValueError(
                f"ModelConfig.compute_dtype: got {self.compute_dtype!r}, wanted one of "
                f"{', '.join(map(repr, COMPUTE_DTYPES))}"
            )


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Two stages (REFERENCE.md section 5); lr = base_lr * sqrt(global_batch / 64)."""

    stage1_steps: int = 500
    stage2_steps: int = 300
    batch_size: int = 16
    base_lr: float = 2e-4
    weight_decay: float = 1e-4
    warmup_fraction: float = 0.1
    seed: int = 0
    log_every: int = 20
    checkpoint_every: int = 200
    eval_every: int = 0  # 0: validate only at the end of each stage
    keep_checkpoints: int = 3
    fsdp: int = 1
    online_pdm_targets: bool = True


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    num_scenes: int = 200
    ddim_steps: int = 4
    batch_size: int = 16
    num_pictures: int = 6


@dataclasses.dataclass(frozen=True)
class RunConfig:
    name: str = "quickstart"
    description: str = ""
    workdir: str = ""  # default: runs/<name>
    data: DataConfig = DataConfig()
    model: ModelConfig = ModelConfig()
    train: TrainConfig = TrainConfig()
    eval: EvalConfig = EvalConfig()

    @property
    def run_dir(self) -> str:
        return self.workdir or f"runs/{self.name}"
