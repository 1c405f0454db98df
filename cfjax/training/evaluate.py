"""Evaluation: PDMS and every sub-score on a test split, as NAVSIM reports them.

NAVSIM's benchmark number is the mean over scenes of each scene's PDMS (and likewise for each
sub-score), with one submitted trajectory per scene. `score_trajectories` scores a batch of
chosen trajectories with the JAX PDM score; `summarize` averages over scenes;
`evaluate_model` plans and scores a test split; `paired_differences` compares the methods of
a table scene by scene; `write_report` writes `eval.json`, `eval_paired.json` and `eval.md`
into the run folder.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import pathlib
from collections.abc import Iterator, Mapping
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Array, Float
from tqdm.auto import tqdm

from cfjax.metrics.pdm import pdm_score
from cfjax.metrics.scene import PDMScene

if TYPE_CHECKING:
    from cfjax.data.loader import SceneInputs
    from cfjax.training.config import RunConfig

SUBSCORES = ("pdms", "nc", "dac", "ttc", "ep", "comfort", "ddc")
# The optional extended score's columns (`cfjax.metrics.extended`), beside the v1 PDMS, on
# data sets that carry the semantic facts (the synthetic world).
EXTENDED = ("tlc", "crc", "extended")
_EXTENDED_KEYS = ("traffic_light", "stop_distance", "closed_exit", "centerline", "centerline_mask")
_LABELS = {
    "pdms": "PDMS",
    "nc": "NC",
    "dac": "DAC",
    "ttc": "TTC",
    "ep": "EP",
    "comfort": "C",
    "ddc": "DDC",
    "tlc": "TLC",
    "crc": "CRC",
    "extended": "ext. PDMS",
}
WITHIN = 2.0  # a paired difference within this many standard errors is marked in tables


def constant_velocity(ego_status: Float[Array, "B 11"], dt: float = 0.5, num_poses: int = 8):
    """The constant-velocity baseline: keep speed |(vx, vy)| and heading for 4 s. (B, 8, 3)."""
    speed = jnp.linalg.norm(ego_status[:, 3:5], axis=-1)
    t = dt * jnp.arange(1, num_poses + 1, dtype=ego_status.dtype)
    x = speed[:, None] * t[None]
    return jnp.stack([x, jnp.zeros_like(x), jnp.zeros_like(x)], -1)


@jax.jit
def _score_one(
    scenes: PDMScene,
    trajectories: Float[Array, "B 8 3"],
    reference_states: Float[Array, "B 41 11"] | None = None,
) -> dict[str, Array]:
    result = pdm_score(scenes, trajectories[:, None], reference_states=reference_states)
    return {name: getattr(result, name)[:, 0] for name in SUBSCORES}


@jax.jit
def _extended_one(pdms: Float[Array, " B"], trajectories: Float[Array, "B 8 3"], facts: dict):
    from cfjax.metrics.extended import extended_scores

    out = extended_scores(pdms[:, None], trajectories[:, None], facts)
    return {k: out[k][:, 0] for k in EXTENDED}


def score_trajectories(
    scenes: PDMScene, trajectories: Float[Array, "B 8 3"], batch: Mapping | None = None
) -> dict[str, np.ndarray]:
    """Every sub-score (B,) of one chosen trajectory per scene; with a `batch` that carries
    the semantic facts (traffic_light, stop_distance, closed_exit, centerline,
    centerline_mask), also the extended score's TLC, CRC and extended PDMS (B,). A `batch`
    with PDM-Closed's 41 stored `reference_states` (a packed NAVSIM set) scores EP against
    them, as navsim does, instead of simulating the 8 reference poses."""
    ref = None if batch is None or "reference_states" not in batch else batch["reference_states"]
    # Through the host: a planner's output carries the mesh's sharding, a baseline's none,
    # and jit compiles the score once per argument sharding (7 s each on a 2-core host).
    trajectories = jnp.asarray(np.asarray(trajectories))
    out = _score_one(scenes, trajectories, None if ref is None else jnp.asarray(ref))
    if batch is not None and all(k in batch for k in _EXTENDED_KEYS):
        facts = {k: jnp.asarray(batch[k]) for k in _EXTENDED_KEYS}
        out = {**out, **_extended_one(out["pdms"], trajectories, facts)}
    return {k: np.asarray(v) for k, v in out.items()}


def summarize(per_scene: Mapping[str, np.ndarray]) -> dict[str, float]:
    """Mean over scenes of each sub-score (and of the extended columns and the twin
    split's decisions where present), plus the number of scenes."""
    out = {k: float(np.mean(per_scene[k])) for k in SUBSCORES}
    out.update({k: float(np.mean(per_scene[k])) for k in EXTENDED if k in per_scene})
    if "decision" in per_scene:
        out.update(decision_summary(per_scene["decision"], per_scene["twin_fact"]))
    out["num_scenes"] = int(len(per_scene["pdms"]))
    return out


def decision_summary(correct: np.ndarray, twin_fact: np.ndarray) -> dict[str, float]:
    """Twin split: "decision" (share of twin scenes whose plan makes the right decision) and
    "decision_<fact>" per fact family present (`cfjax.world.semantics`)."""
    from cfjax.world.scenes import FACTS

    correct, twin_fact = np.asarray(correct, bool), np.asarray(twin_fact)
    out = {"decision": float(correct.mean()) if correct.size else math.nan}
    for i, name in enumerate(FACTS):
        m = twin_fact == i
        if m.any():
            out[f"decision_{name}"] = float(correct[m].mean())
    return out


# --- Planning and scoring a test split -----------------------------------------------------


@dataclasses.dataclass
class Evaluation:
    """One method on the test split.

    summary: mean of each sub-score over the scenes, and `num_scenes` (what eval.json holds).
    per_scene: each sub-score, (N,) in scene order. scene_ids: (N,) the scenes' ids.
    examples: a few planned scenes to draw (`draw_examples`).
    """

    summary: dict[str, float]
    per_scene: dict[str, np.ndarray]
    scene_ids: np.ndarray
    examples: list[dict] = dataclasses.field(default_factory=list)


def eval_scene_count(num_scenes: int, batch_size: int, available: int) -> int:
    """Scenes `test_batches` yields: whole batches until `num_scenes` are covered, at most the
    whole batches of the `available` scenes."""
    return min(-(-num_scenes // batch_size), available // batch_size) * batch_size


def test_batches(
    config: RunConfig, num_scenes: int, split: str = "test", inputs: SceneInputs | None = None
) -> Iterator[dict]:
    """Unshuffled batches of a split (default test/) covering its first `num_scenes` scenes
    (last batch dropped if partial, so every batch has the static shape). inputs: the shard
    groups to read (VLM states, cameras); None: what `config.model` reads
    (`cfjax.training.pipeline.scene_inputs`)."""
    from cfjax.data.loader import make_iterator

    if inputs is None:
        from cfjax.training.pipeline import scene_inputs

        inputs = scene_inputs(config, config.model)
    path = pathlib.Path(config.data.path) / split
    it = make_iterator(
        str(path), config.eval.batch_size, shuffle=False, num_epochs=1, drop_remainder=True,
        on_bad_scene=config.data.on_bad_scene, withhold_vlm=config.data.withhold_vlm,
        inputs=inputs,
    )  # fmt: skip
    n = 0
    for batch in it:
        if n >= num_scenes:
            break
        n += len(batch["scene_id"])
        yield batch


VLM_PROBES = ("own", "shuffled", "withheld")
_VLM_KEYS = ("vlm_hidden", "vlm_mask", "vlm_length")


def probe_vlm_states(batches: list[dict], mode: str = "own", seed: int = 0) -> list[dict]:
    """The batches with each scene's VLM states (vlm_hidden, vlm_mask, vlm_length) replaced,
    to ask whether a VLM-reading planner uses what its own scene's states say:

    own       unchanged;
    shuffled  another scene's states: a random permutation over all scenes of `batches`
              (seeded), which moves every scene when there are two or more;
    withheld  none: zeros, every token masked, length 0 (as `--data.withhold-vlm`).

    A planner whose PDMS is the same with its own and with shuffled or withheld states does
    not use the scene-specific content of the states."""
    if mode not in VLM_PROBES:
        raise ValueError(f"--vlm-states: {mode!r}, wanted one of {VLM_PROBES}")
    if mode == "own" or not batches:
        return batches
    if mode == "withheld":
        return [{**b, **{k: np.zeros_like(np.asarray(b[k])) for k in _VLM_KEYS}}
                for b in batches]  # fmt: skip
    stacked = {k: np.concatenate([np.asarray(b[k]) for b in batches]) for k in _VLM_KEYS}
    n = len(stacked["vlm_length"])
    # A cyclic shift of a random order: a permutation with no fixed point (n >= 2).
    order = np.random.default_rng(seed).permutation(n)
    perm = np.empty(n, np.int64)
    perm[order] = np.roll(order, 1)
    out, lo = [], 0
    for b in batches:
        m = len(np.asarray(b["vlm_length"]))
        out.append({**b, **{k: v[perm[lo : lo + m]] for k, v in stacked.items()}})
        lo += m
    return out


@functools.partial(jax.jit, static_argnums=(0, 3))
def _plan_jit(graphdef, state, batch, num_steps):
    from cfjax.models import chainflow as cf

    return cf.plan(graphdef, state, batch, num_steps)


def _device_batch(batch: dict) -> dict:
    return {k: jnp.asarray(v) for k, v in batch.items()}


def _collect(scores: list[dict[str, np.ndarray]], ids: list[np.ndarray], examples) -> Evaluation:
    if not scores:
        raise ValueError("evaluation: no whole batch of scenes to score")
    per_scene = {k: np.concatenate([s[k] for s in scores]) for k in scores[0]}
    return Evaluation(summarize(per_scene), per_scene, np.concatenate(ids), examples)


def _is_twin_split(batch: Mapping) -> bool:
    return "twin_fact" in batch and bool(np.all(np.asarray(batch["twin_fact"]) >= 0))


def _planning_batch(batch: Mapping) -> dict:
    """The device batch `plan` reads. On the twin split both twins of a pair plan from the
    same DDIM start noise (seeded by the pair id, not the scene id): their model inputs then
    differ only in what carries the fact, so a plan blind to it is the same for both."""
    dev = _device_batch(batch)
    if _is_twin_split(batch):
        dev["scene_id"] = jnp.asarray(np.asarray(batch["twin_id"]), dev["scene_id"].dtype)
    return dev


def _scene_scores(dev: Mapping, batch: Mapping, trajectory) -> dict[str, np.ndarray]:
    """Sub-scores (and extended columns, and on the twin split the decisions) per scene."""
    from cfjax.data.loader import to_pdm_scene

    s = score_trajectories(to_pdm_scene(dev), trajectory, dev)
    if _is_twin_split(batch):
        from cfjax.world.semantics import decision_correct

        s["decision"] = decision_correct(np.asarray(trajectory), batch)
        s["twin_fact"] = np.asarray(batch["twin_fact"])
    return s


def evaluate_model(
    config: RunConfig,
    graphdef: nnx.GraphDef,
    state: nnx.State,
    num_scenes: int,
    num_steps: int | None = None,
    keep_examples: int = 0,
    desc: str = "eval",
    split: str = "test",
    vlm_states: str = "own",
    inputs: SceneInputs | None = None,
) -> Evaluation:
    """PDMS and sub-scores of `plan` (with `num_steps` DDIM steps, default
    `config.model.ddim_steps`) over the first `num_scenes` scenes of `split`, plus up to
    `keep_examples` planned scenes to draw. On a data set with the semantic facts the
    extended columns are scored too; on the twin split, each plan's decision
    (`cfjax.world.semantics.decision_correct`). vlm_states: "own", or the probes
    "shuffled" / "withheld" of `probe_vlm_states`. inputs: the shard groups to read
    (`test_batches`)."""
    num_steps = num_steps or config.model.ddim_steps
    scores, ids, examples = [], [], []
    batches = list(test_batches(config, num_scenes, split, inputs))
    batches = probe_vlm_states(batches, vlm_states)
    for batch in tqdm(batches, desc=desc, leave=False, disable=jax.process_index() != 0):
        dev = _planning_batch(batch)
        out = _plan_jit(graphdef, state, dev, num_steps)
        s = _scene_scores(dev, batch, out.trajectory)
        scores.append(s)
        ids.append(np.asarray(batch["scene_id"]))
        for i in range(min(len(batch["scene_id"]), keep_examples - len(examples))):
            examples.append({
                "scene": {k: np.asarray(v[i]) for k, v in batch.items()},
                "proposals": np.asarray(out.proposals[i]),
                "candidates": np.asarray(out.candidates[i]),
                "chosen": np.asarray(out.trajectory[i]),
                "pdms": float(s["pdms"][i]),
            })  # fmt: skip
    return _collect(scores, ids, examples)


def evaluate_constant_velocity(
    config: RunConfig, num_scenes: int, split: str = "test"
) -> Evaluation:
    """The constant-velocity baseline on the same scenes as `evaluate_model`."""
    scores, ids = [], []
    for batch in test_batches(config, num_scenes, split):
        dev = _device_batch(batch)
        scores.append(_scene_scores(dev, batch, constant_velocity(dev["ego_status"])))
        ids.append(np.asarray(batch["scene_id"]))
    return _collect(scores, ids, [])


def draw_examples(examples: list[dict], folder: pathlib.Path, tag: str) -> list[str]:
    """BEV pictures like the paper's figures: expert green, AR proposals grey, refined
    candidates cyan, chosen red. Drawn on `matplotlib.figure.Figure` objects (no pyplot, so
    a notebook's backend is left alone)."""
    from matplotlib.figure import Figure

    from cfjax.viz import draw_scene

    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, ex in enumerate(examples):
        fig = Figure(figsize=(4.5, 5.2))
        ax = fig.subplots()
        same = np.allclose(ex["candidates"], ex["proposals"])
        draw_scene(
            ax, ex["scene"], proposals=ex["proposals"],
            candidates=None if same else ex["candidates"], chosen=ex["chosen"],
        )  # fmt: skip
        ax.set_xlabel(f"{tag}: PDMS {100 * ex['pdms']:.1f}", fontsize=8)
        ax.legend(loc="lower right", fontsize=6)
        fig.tight_layout()
        path = folder / f"{tag}_{i:02d}.png"
        fig.savefig(path, dpi=110)
        paths.append(str(path))
    return paths


# --- Paired comparison of methods ----------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class PairedDifference:
    """PDMS of a method minus that of the row above it, paired scene by scene.

    d_i = pdms_i(method) - pdms_i(previous) over the N shared scenes;
    diff = mean(d); se = std(d, ddof=1) / sqrt(N) (NaN for N < 2);
    within = |diff| <= 2 se: the two rows are not told apart by these scenes.
    """

    versus: str
    diff: float
    se: float
    num_scenes: int

    @property
    def within(self) -> bool:
        return not math.isfinite(self.se) or abs(self.diff) <= WITHIN * self.se


def paired_difference(
    a: np.ndarray, b: np.ndarray, versus: str, ids_a=None, ids_b=None
) -> PairedDifference:
    """`a - b` paired per scene (`PairedDifference`); a and b are (N,) per-scene PDMS of the
    same scenes in the same order (checked on the scene ids when given)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"paired_difference: per-scene PDMS of shapes {a.shape} and {b.shape}")
    if ids_a is not None and ids_b is not None and not np.array_equal(ids_a, ids_b):
        raise ValueError(
            f"paired_difference against {versus!r}: the two methods were scored on different "
            "scenes (scene ids differ); evaluate both on the same test batches"
        )
    d = a - b
    n = len(d)
    se = float(np.std(d, ddof=1) / math.sqrt(n)) if n >= 2 else math.nan
    return PairedDifference(versus, float(np.mean(d)) if n else math.nan, se, n)


def paired_differences(evaluations: Mapping[str, Evaluation]) -> dict[str, PairedDifference]:
    """For each method after the first (in table order), its `PairedDifference` against the
    method of the row above."""
    names = list(evaluations)
    return {
        name: paired_difference(
            evaluations[name].per_scene["pdms"],
            evaluations[prev].per_scene["pdms"],
            prev,
            evaluations[name].scene_ids,
            evaluations[prev].scene_ids,
        )  # fmt: skip
        for prev, name in zip(names, names[1:])
    }


# --- Reports -------------------------------------------------------------------------------


def _columns(results: Mapping[str, Mapping[str, float]]) -> list[str]:
    """The sub-scores, then the extended columns and the twin split's decision accuracies
    that every row has."""
    rows = list(results.values())
    extra = [k for k in EXTENDED if rows and all(k in r for r in rows)]
    decisions = sorted({k for r in rows for k in r if k.startswith("decision")})
    decisions = [k for k in decisions if all(k in r for r in rows)]
    if "decision" in decisions:  # the overall accuracy first, then per fact
        decisions = ["decision"] + [k for k in decisions if k != "decision"]
    return [*SUBSCORES, *extra, *decisions]


def _label(key: str) -> str:
    if key == "decision":
        return "decision acc."
    if key.startswith("decision_"):
        return f"acc. {key.removeprefix('decision_').replace('_', ' ')}"
    return _LABELS[key]


def markdown_table(
    results: Mapping[str, Mapping[str, float]],
    paired: Mapping[str, PairedDifference] | None = None,
) -> str:
    """Methods as rows, PDMS and sub-scores (in %) as columns, then the extended columns
    (TLC, CRC, extended PDMS) and the twin split's decision accuracies where every row has
    them. With `paired`, a last column gives each row's PDMS minus the row above's, paired
    per scene, +- its standard error (in PDMS points), marked "(within 2 SE)" when
    |difference| <= 2 SE."""
    columns = _columns(results)
    head = "| method | " + " | ".join(_label(k) for k in columns) + " | scenes |"
    rule = "|---|" + "---:|" * (len(columns) + 1)
    if paired is not None:
        head += " ΔPDMS vs row above ± SE |"
        rule += "---:|"
    rows = []
    for name, r in results.items():
        row = (
            f"| {name} | "
            + " | ".join(f"{100 * r[k]:.2f}" for k in columns)
            + f" | {r.get('num_scenes', '')} |"
        )
        if paired is not None:
            p = paired.get(name)
            if p is None:
                row += " |"
            else:
                mark = f" (within {WITHIN:g} SE)" if p.within else ""
                row += f" {100 * p.diff:+.2f} ± {100 * p.se:.2f}{mark} |"
        rows.append(row)
    return "\n".join([head, rule, *rows])


def write_report(
    folder: str | pathlib.Path,
    results: Mapping[str, Mapping[str, float]],
    paired: Mapping[str, PairedDifference] | None = None,
    name: str = "eval",
) -> str:
    """Write <name>.json (the summaries), <name>_paired.json (with `paired`: each row's
    paired PDMS difference to the row above, its SE and whether it is within 2 SE) and
    <name>.md (the Markdown table); returns the table. `name` "eval" is the test split's
    report, "eval_twin" the twin split's."""
    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{name}.json").write_text(json.dumps(results, indent=2))
    if paired is not None:
        rows = {k: {**dataclasses.asdict(p), "within_2se": p.within} for k, p in paired.items()}
        (folder / f"{name}_paired.json").write_text(json.dumps(rows, indent=2))
    table = markdown_table(results, paired)
    (folder / f"{name}.md").write_text(table + "\n")
    return table
