"""World diagnostic: can the PDM score see the semantic facts, and can only the VLM tell them?

    python benchmarks/world_semantics.py            # 2,000 train, 1,000 test, 200 twin pairs
    python benchmarks/world_semantics.py --train 400 --test 200 --twin 40   # quick look

Per semantic fact (`cfjax.world.scenes.FACTS`) and split (test, twin), among the scenes the
fact is drawn in (`cfjax.world.semantics.applicable`):

- share: fraction of those scenes with the fact on;
- BEV AUC: a ridge probe on the pooled BEV raster (8 x 8 average pools per channel) plus the
  ego status, fitted on train, ROC AUC on the split;
- VLM AUC: the same probe on the mean-pooled VLM stand-in states;
- blind loss: mean PDMS (x 100) of the expert minus that of the semantics-blind expert (the
  expert of the same scene with every fact off) over the scenes with the fact on, +- SE;
- oracle gain (twin split): per pair, the semantic oracle (each twin's own expert) minus the
  best single plan for both twins (a BEV-only oracle: it must plan the same for both), mean
  +- paired SE over pairs.

Last line: `world semantics: blind-expert PDMS loss X ± SE, max BEV probe AUC Y, min VLM probe
AUC Z` over the main test split (loss over all its scenes). Goals: X >= 10, Y <= 0.60,
Z >= 0.95. Writes benchmarks/results/world_semantics.json.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np
import tyro

sys.path.insert(0, os.path.dirname(__file__))
from common import environment, matmul_reference, write_json  # noqa: E402

from cfjax.data import PadConfig, ShardReader, pad_scene, shard_paths, to_pdm_scene  # noqa: E402
from cfjax.metrics import PDMScene, pdm_score  # noqa: E402
from cfjax.world import FACTS  # noqa: E402
from cfjax.world import semantics as sem  # noqa: E402
from cfjax.world.generate import GenerateArgs, generate_dataset  # noqa: E402


@dataclasses.dataclass
class Args:
    train: int = 2000
    test: int = 1000
    twin: int = 200  # pairs
    seed: int = 0
    workers: int = 2
    batch_size: int = 50
    ridge: float = 10.0
    cache: str = ""  # .npz of the generated splits and scores: reused when it exists
    out: str = "benchmarks/results/world_semantics.json"


def auc(score: np.ndarray, label: np.ndarray) -> float:
    """ROC AUC by ranks (ties count half); NaN with one class only."""
    label = label.astype(bool)
    n1, n0 = int(label.sum()), int((~label).sum())
    if n1 == 0 or n0 == 0:
        return float("nan")
    order = np.argsort(score, kind="mergesort")
    ranks = np.empty(len(score))
    s = score[order]
    i = 0
    while i < len(s):  # average ranks over ties
        j = i
        while j + 1 < len(s) and s[j + 1] == s[i]:
            j += 1
        ranks[order[i : j + 1]] = 0.5 * (i + j) + 1.0
        i = j + 1
    return float((ranks[label].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def bev_features(batch) -> np.ndarray:
    bev = np.asarray(batch["bev"], np.float32)  # (B, C, H, W)
    b, c, h, w = bev.shape
    pooled = bev.reshape(b, c, 8, h // 8, 8, w // 8).mean((3, 5)).reshape(b, -1)
    return np.concatenate([pooled, np.asarray(batch["ego_status"], np.float32)], -1)


def vlm_features(batch) -> np.ndarray:
    h = np.asarray(batch["vlm_hidden"], np.float32)
    m = np.asarray(batch["vlm_mask"], np.float32)[..., None]
    return (h * m).sum(1) / np.maximum(m.sum(1), 1.0)


def ridge_probe(x_tr, y_tr, x_te, lam):
    mu, sd = x_tr.mean(0), x_tr.std(0) + 1e-6
    a, b = (x_tr - mu) / sd, (x_te - mu) / sd
    a = np.concatenate([a, np.ones((len(a), 1))], 1)
    b = np.concatenate([b, np.ones((len(b), 1))], 1)
    w = np.linalg.solve(a.T @ a + lam * np.eye(a.shape[1]), a.T @ (y_tr.astype(float) - 0.5))
    return b @ w


def load(path: str) -> dict:
    padded = []
    for f in shard_paths(path):
        r = ShardReader(f)
        padded += [pad_scene(r.read(i), PadConfig(), 64) for i in range(len(r))]
    return {k: np.stack([p[k] for p in padded]) for k in padded[0]}


_PDM = jax.jit(pdm_score, static_argnames=("check",))
_SCENE_FIELDS = [f.name for f in dataclasses.fields(PDMScene)]


def score(batch, cands: np.ndarray, bs: int) -> np.ndarray:
    """PDMS (B, K) of candidates (B, K, 8, 3), in fixed-size chunks (one compilation)."""
    n = len(cands)
    out = []
    for lo in range(0, n, bs):
        idx = np.arange(lo, lo + bs) % n
        part = {k: jnp.asarray(batch[k][idx]) for k in _SCENE_FIELDS if k in batch}
        res = _PDM(to_pdm_scene(part, check=False), jnp.asarray(cands[idx]), check=False)
        out.append(np.asarray(res.pdms)[: min(bs, n - lo)])
    return np.concatenate(out)


def mean_se(x: np.ndarray) -> tuple[float, float]:
    if len(x) == 0:
        return float("nan"), float("nan")
    return float(x.mean()), float(x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else 0.0


def main(args: Args) -> dict:
    ref = matmul_reference()
    result: dict = {"args": dataclasses.asdict(args), "matmul_reference": ref}
    if args.cache and os.path.exists(args.cache):
        with np.load(args.cache) as z:
            splits = {s: {k.split("/", 1)[1]: z[k] for k in z.files if k.startswith(s + "/")}
                      for s in ("train", "test", "twin")}  # fmt: skip
            result["generation"] = json.loads(str(z["generation"]))
    else:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            load0 = os.getloadavg()[0]
            gen = GenerateArgs(out=tmp, train=args.train, test=args.test, twin=args.twin,
                               seed=args.seed, workers=args.workers, overwrite=True)  # fmt: skip
            generate_dataset(gen)
            gen_s = time.perf_counter() - t0
            n_total = args.train + args.test + 2 * args.twin
            result["generation"] = {
                "scenes": n_total,
                "seconds": gen_s,
                "scenes_per_s": n_total / gen_s,
                "load_average_before": load0,
            }
            splits = {s: load(os.path.join(tmp, s)) for s in ("train", "test", "twin")}
        if args.cache:
            flat = {f"{s}/{k}": v for s, b in splits.items() for k, v in b.items()}
            flat = {k: (v.astype(np.float32) if v.dtype.name == "bfloat16" else v)
                    for k, v in flat.items()}  # fmt: skip
            flat = {k: (v.astype(np.uint8) if k.endswith("/bev") else v) for k, v in flat.items()}
            np.savez(args.cache, generation=json.dumps(result["generation"]), **flat)
    score_path = args.cache + ".scores.npz" if args.cache else ""
    scores = dict(np.load(score_path)) if score_path and os.path.exists(score_path) else {}

    def cached_score(key, b, cands):
        if key not in scores:
            scores[key] = score(b, cands, args.batch_size)
            if score_path:
                np.savez(score_path, **scores)
        return scores[key]

    train = splits["train"]
    bev_tr, vlm_tr = bev_features(train), vlm_features(train)
    rows, summary = [], {}
    for split in ("test", "twin"):
        b = splits[split]
        expert, blind = b["expert"], b["expert_blind"]
        pdms = cached_score(f"{split}/blind", b, np.stack([expert, blind], 1)) * 100.0
        labels, appl = sem.fact_labels(b), sem.applicable(b)
        tr_labels, tr_appl = sem.fact_labels(train), sem.applicable(train)
        gain = {}
        if split == "twin":
            # Each scene scored with its own expert and its twin's expert.
            other = expert.reshape(-1, 2, 8, 3)[:, ::-1].reshape(expert.shape)
            both = cached_score(f"{split}/twin", b, np.stack([expert, other], 1)) * 100.0
            on, off = both[0::2], both[1::2]  # rows: (own, twin's) expert
            semantic = 0.5 * (on[:, 0] + off[:, 0])
            plan_on = 0.5 * (on[:, 0] + off[:, 1])  # the fact-on expert's plan on both
            plan_off = 0.5 * (on[:, 1] + off[:, 0])
            g = semantic - np.maximum(plan_on, plan_off)
            fact_of_pair = b["twin_fact"][0::2]
            for i, fact in enumerate(FACTS):
                gain[fact] = mean_se(g[fact_of_pair == i])
            gain["all"] = mean_se(g)
            acc = sem.decision_accuracy(expert, b)
        for fact in FACTS:
            m = appl[fact] if split != "twin" else b["twin_fact"] == FACTS.index(fact)
            mt = tr_appl[fact]
            bev_auc = vlm_auc = float("nan")
            if m.sum() > 1 and mt.sum() > 1:
                y, y_tr = labels[fact][m], tr_labels[fact][mt]
                sub = {k: v[m] for k, v in b.items()}
                s_bev = ridge_probe(bev_tr[mt], y_tr, bev_features(sub), args.ridge)
                s_vlm = ridge_probe(vlm_tr[mt], y_tr, vlm_features(sub), args.ridge)
                bev_auc, vlm_auc = auc(s_bev, y), auc(s_vlm, y)
            fon = m & labels[fact]
            loss = mean_se(pdms[fon, 0] - pdms[fon, 1])
            row = {"split": split, "fact": fact, "scenes": int(m.sum()),
                   "share": float(labels[fact][m].mean()) if m.any() else float("nan"),
                   "bev_auc": bev_auc, "vlm_auc": vlm_auc, "blind_loss": loss,
                   "oracle_gain": gain.get(fact, (float("nan"), float("nan")))}  # fmt: skip
            if split == "twin":
                row["expert_decision_accuracy"] = acc[fact]
            rows.append(row)
        loss_all = mean_se(pdms[:, 0] - pdms[:, 1])
        summary[split] = {"expert_pdms": float(pdms[:, 0].mean()),
                          "blind_pdms": float(pdms[:, 1].mean()), "blind_loss_all": loss_all,
                          "oracle_gain_all": gain.get("all")}  # fmt: skip
    print(f"{'split':<6}{'fact':<14}{'scenes':>7}{'share':>7}{'BEV AUC':>9}{'VLM AUC':>9}"
          f"{'blind loss':>16}{'oracle gain':>16}")  # fmt: skip
    for r in rows:
        loss, g = r["blind_loss"], r["oracle_gain"]
        print(f"{r['split']:<6}{r['fact']:<14}{r['scenes']:>7}{r['share']:>7.2f}"
              f"{r['bev_auc']:>9.3f}{r['vlm_auc']:>9.3f}{loss[0]:>9.1f} ± {loss[1]:<4.1f}"
              f"{g[0]:>9.1f} ± {g[1]:<4.1f}")  # fmt: skip
    for split, s in summary.items():
        print(
            f"{split}: expert PDMS {s['expert_pdms']:.1f}, blind expert {s['blind_pdms']:.1f}, "
            f"loss over all scenes {s['blind_loss_all'][0]:.1f} ± {s['blind_loss_all'][1]:.1f}"
        )
    test_rows = [r for r in rows if r["split"] == "test"]
    x, se = summary["test"]["blind_loss_all"]
    y = max(r["bev_auc"] for r in test_rows)
    z = min(r["vlm_auc"] for r in test_rows)
    result.update(rows=rows, summary=summary, generation=result["generation"])
    result["headline"] = {"blind_loss": x, "blind_loss_se": se, "max_bev_auc": y,
                          "min_vlm_auc": z}  # fmt: skip
    write_json("world_semantics", result, args.out)
    print(f"environment: {environment()['load_average']} load average; matmul "
          f"{ref['gflops']:.0f} GFLOP/s; generation {result['generation']['scenes_per_s']:.1f} "
          "scenes/s")  # fmt: skip
    print(
        f"world semantics: blind-expert PDMS loss {x:.1f} ± {se:.1f}, max BEV probe AUC "
        f"{y:.2f}, min VLM probe AUC {z:.2f}"
    )
    return result


if __name__ == "__main__":
    main(tyro.cli(Args))
