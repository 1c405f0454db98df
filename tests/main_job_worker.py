"""Worker of test_main_job: the main job on a tiny world, the same job again (the resume),
and the evaluate CLI on its runs, all in this one process.

    python tests/main_job_worker.py ROOT OUT_JSON

The test starts it with LLVM at -O0 (`procs.O0_XLA_FLAGS`), which halves the compile time
but can move float results by an ulp, so every number the test compares (the resume's
tables, the CLI's rows) is produced here, under the same flags. Writes OUT_JSON with the
tables of both runs, whether they are equal, and the CLI's exit codes.
"""

from __future__ import annotations

import json
import pathlib
import sys


def overrides(root: pathlib.Path) -> dict:
    """The tiny main job: a 16 + 8 scene world with 4 twin pairs, two steps per stage."""
    from cfjax.experiments.configs import tiny_model

    tiny = tiny_model()
    return {
        "data": {"path": str(root / "data"), "synthetic": True, "train_scenes": 16,
                 "test_scenes": 8, "twin_pairs": 4, "bev_size": 16, "vlm_dim": 8},
        "model": {"encoder": tiny.encoder, "chain": tiny.chain, "flow": tiny.flow,
                  "scorer": tiny.scorer, "ddim_steps": 2, "flow__prediction": "sample"},
        # Online PDM targets off: the PDM score inlined in three train steps would be most
        # of this test's compile time; they are trained with in test_real_training.
        "train": {"stage1_steps": 2, "stage2_steps": 2, "batch_size": 8, "log_every": 1,
                  "checkpoint_every": 2, "online_pdm_targets": False},
        "eval": {"num_scenes": 8, "batch_size": 4, "num_pictures": 1},
    }  # fmt: skip


def evaluate_argv(run_dir: pathlib.Path) -> dict[str, list[str]]:
    """The evaluate CLI calls whose rows the test compares with the main job's tables."""
    return {
        "bev_vlm twin": [str(run_dir / "bev_vlm"), "--split", "twin", "--batch-size", "4"],
        "bev test": [str(run_dir / "bev"), "--batch-size", "4"],
        "bev_vlm stage 1": [str(run_dir / "bev_vlm"), "--stage", "1", "--batch-size", "4"],
    }


def main(root: pathlib.Path, out: pathlib.Path) -> None:
    from cfjax.experiments import evaluate as E
    from cfjax.experiments import main as M

    run_dir = root / "run"
    results = M.main_job(str(run_dir), **overrides(root))
    print("WORKER main job done", flush=True)
    again = M.main_job(str(run_dir), **overrides(root))
    print("WORKER resumed job done", flush=True)
    codes = {name: E.main(argv) for name, argv in evaluate_argv(run_dir).items()}
    report = {"results": results, "again": again, "again_equal": again == results,
              "evaluate_rc": codes}  # fmt: skip
    out.write_text(json.dumps(report))


if __name__ == "__main__":
    main(pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2]))
