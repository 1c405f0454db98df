"""Checkpoints with orbax's CheckpointManager.

Items per step: `train_state` (params, frozen state, optimiser state, step), `params` (the
inference weights: trainable + frozen, what `plan` needs), `data` (the data iterator's state,
JSON), `config` (the run's config, JSON). The manager keeps the last `keep` steps and the
best by validation PDMS. Saving is synchronous, and orbax writes each step to a temporary
folder renamed on completion, so a SIGKILL never leaves a half-written step that looks final.
A step that fails to restore (corrupted files) is skipped with a warning naming it, and the
previous one is tried.

Pytrees are stored as flat {leaf_00000: array, ...} dicts plus their key paths in JSON: this
survives any container types (nnx.State, optax states) and lets a restore check that the
structure it expects is the one on disk, naming the first path that differs.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import shutil
import warnings
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from orbax.checkpoint import checkpoint_managers as cm

BEST_METRIC = "val_pdms"


class RunFolderExistsError(FileExistsError):
    """The run folder has checkpoints and neither resume nor overwrite was asked for."""


def _flatten(tree) -> tuple[dict[str, Any], list[str]]:
    leaves_with_path, _ = jax.tree_util.tree_flatten_with_path(tree)
    flat = {f"leaf_{i:05d}": leaf for i, (_, leaf) in enumerate(leaves_with_path)}
    paths = [jax.tree_util.keystr(p) for p, _ in leaves_with_path]
    return flat, paths


def _unflatten(abstract, flat: dict[str, Any]):
    treedef = jax.tree.structure(abstract)
    return jax.tree.unflatten(treedef, [flat[f"leaf_{i:05d}"] for i in range(len(flat))])


def _abstract_like(tree):
    def one(x):
        sharding = getattr(x, "sharding", None)
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding)

    return jax.tree.map(one, tree)


@dataclasses.dataclass
class Restored:
    step: int
    train_state: Any
    data_state: dict | None
    config: dict | None


class Checkpointer:
    """Wraps `ocp.CheckpointManager` with cfjax's items, retention and resume rules."""

    def __init__(self, directory: str | pathlib.Path, keep: int = 3):
        self.directory = pathlib.Path(directory).absolute()
        policy = cm.AnyPreservationPolicy(
            [
                cm.LatestN(n=keep),
                cm.BestN(get_metric_fn=lambda m: m[BEST_METRIC], n=1),
            ]
        )
        options = ocp.CheckpointManagerOptions(
            preservation_policy=policy,
            enable_async_checkpointing=False,
            create=True,
        )
        self.manager = ocp.CheckpointManager(
            self.directory,
            options=options,
            item_names=("train_state", "params", "data", "config", "layout"),
        )

    def steps(self) -> list[int]:
        return sorted(self.manager.all_steps())

    def save(
        self,
        step: int,
        train_state: Any,
        params: Any,
        data_state: dict | None,
        config: dict,
        metrics: dict[str, float] | None = None,
    ) -> None:
        flat_state, state_paths = _flatten(train_state)
        flat_params, param_paths = _flatten(params)
        self.manager.save(
            step,
            args=ocp.args.Composite(
                train_state=ocp.args.StandardSave(flat_state),
                params=ocp.args.StandardSave(flat_params),
                data=ocp.args.JsonSave(data_state or {}),
                config=ocp.args.JsonSave(config),
                layout=ocp.args.JsonSave({"train_state": state_paths, "params": param_paths}),
            ),
            metrics=dict(metrics) if metrics else None,
            force=True,
        )
        self.manager.wait_until_finished()

    def _restore_step(self, step: int, abstract_state: Any) -> Restored:
        layout = self.manager.restore(step, args=ocp.args.Composite(layout=ocp.args.JsonRestore()))
        on_disk = layout["layout"]["train_state"]
        flat_abstract, expected = _flatten(_abstract_like(abstract_state))
        if on_disk != expected:
            first = next(
                (f"{a!r} vs {b!r}" for a, b in zip(on_disk, expected) if a != b),
                f"{len(on_disk)} leaves on disk vs {len(expected)} expected",
            )
            raise ValueError(f"train_state layout differs from the model's: {first}")
        out = self.manager.restore(
            step,
            args=ocp.args.Composite(
                train_state=ocp.args.StandardRestore(flat_abstract),
                data=ocp.args.JsonRestore(),
                config=ocp.args.JsonRestore(),
            ),
        )
        return Restored(
            step, _unflatten(abstract_state, out["train_state"]), out["data"], out["config"]
        )

    def restore_latest(self, abstract_state: Any) -> Restored | None:
        """Restore the newest readable step; warn about and skip unreadable ones."""
        for step in reversed(self.steps()):
            try:
                return self._restore_step(step, abstract_state)
            except Exception as err:  # noqa: BLE001 - any failure means "unreadable"
                warnings.warn(
                    f"checkpoint {self.directory / str(step)} is unreadable "
                    f"({type(err).__name__}: {str(err)[:200]}); trying the previous one",
                    stacklevel=2,
                )
        return None

    def restore_params(self, step: int | None, abstract_params: Any) -> Any:
        """Inference parameters of `step` (default: the best by val PDMS, else the latest)."""
        if step is None:
            step = self.manager.best_step() or self.manager.latest_step()
        if step is None:
            raise FileNotFoundError(f"no checkpoint in {self.directory}")
        flat_abstract, _ = _flatten(_abstract_like(abstract_params))
        out = self.manager.restore(
            step, args=ocp.args.Composite(params=ocp.args.StandardRestore(flat_abstract))
        )
        return _unflatten(abstract_params, out["params"])

    def close(self) -> None:
        self.manager.close()


def prepare_run_folder(workdir: str | pathlib.Path, resume: bool, overwrite: bool) -> pathlib.Path:
    """Apply the explicit --resume / --overwrite rules to a run folder.

    A folder with checkpoints needs exactly one of the two flags: --resume continues from the
    newest readable step, --overwrite deletes the folder first. An empty or missing folder is
    created.
    """
    workdir = pathlib.Path(workdir)
    if resume and overwrite:
        raise ValueError("--resume and --overwrite exclude each other")
    # Checkpoints may sit in stage sub-folders (stage1/checkpoints, stage2/checkpoints).
    found = {
        str(c.relative_to(workdir)): sorted(int(p.name) for p in c.iterdir() if p.name.isdigit())
        for c in (workdir.rglob("checkpoints") if workdir.is_dir() else [])
        if c.is_dir()
    }
    found = {k: v for k, v in found.items() if v}
    if found and overwrite:
        shutil.rmtree(workdir)
    elif found and not resume:
        where = "; ".join(f"{k}: steps {v}" for k, v in sorted(found.items()))
        raise RunFolderExistsError(
            f"{workdir} already has checkpoints ({where}); pass --resume to continue from the "
            "newest or --overwrite to start over"
        )
    workdir.mkdir(parents=True, exist_ok=True)
    return workdir


def save_json(path: pathlib.Path, obj: Any) -> None:
    path.write_text(json.dumps(obj, indent=2, default=lambda o: np.asarray(o).tolist()))
