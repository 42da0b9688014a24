"""Ambiguity decisions on fitted suite runs, each calibrated only on the label bank's left-out label texts
(results/decision_ab_<preset>.json).

Run: .venv/bin/python benchmarks/decision_ab.py --work /tmp/x/suite [--preset full] [--scenes KEY ...]

Per answer, the two witnesses of saaf.calibration.decision in their standardised units: the space's scorer
``code`` ((score - cut) / spread on the bank's texts) and the label bank's witness ``label`` ((witness -
cut) / spread on the left-out texts), with the best instance's lead, the bank's margin and the number of
objects the bank offers (surfaces as one). Each rule below turns them into a verdict; the override of
``LanguageField.query_code`` follows (a flagged query with at most one object candidate is answered), and
a flagged specific query is scored with its own code's mask, as ``saaf eval`` scores it. Rules:

- ``fused`` (saaf's default): code + label > 0. ``scorer``: code > 0 (the paper's). ``labels``: label > 0.
- ``count``: the bank offers two or more objects (the candidates' count as the label witness itself).
- ``fitted``: a class-balanced logistic regression on (code, label) over the left-out label texts. The
  space's scorer is in-sample on those texts (the autoencoder was trained on them), so this measures
  whether that bias spoils a learned weighting.
- ``margin_lead``: code + (witness + margin) / margin: the lead measured relative to the bank's margin.
- ``margin_cut``: code + (witness + margin) / spread: the witness cut at the margin (lead <= margin: the
  bank offers several), not at the balanced-accuracy cut, which lands halfway between exact ties (lead 0:
  ~90 % of the shared left-out texts) and the nearest lead above 0, so that a tie's evidence differs by
  scene.

mIoU, AUROC and accuracy as ``benchmarks/suite_ab.py`` measures them (held-out views, the evaluation
protocol). The offline preset SIMULATES the image encoder.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import minimize

from saaf.autoencoder.calibrate import auroc
from saaf.eval.protocol import (
    load_queries,
    saaf_view,
    score_views,
    select_views,
    specific_indices,
    view_mean,
)
from saaf.io import write_json
from saaf.pipeline import Run
from saaf.query import LanguageField

ROOT = Path(__file__).resolve().parent
RULES = ("fused", "scorer", "labels", "count", "fitted", "margin_lead", "margin_cut")


def _logistic(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Class-balanced logistic regression [w..., b] of ``y`` on ``x`` [N, k] (a tiny L2 keeps separable data
    finite); scipy's optimiser, no model library needed for three parameters."""
    xb = np.c_[x, np.ones(len(x))]
    sw = np.where(y, 0.5 / max(y.mean(), 1e-9), 0.5 / max(1 - y.mean(), 1e-9))

    def loss(b: np.ndarray) -> float:
        z = xb @ b
        return float(np.sum(sw * (np.logaddexp(0, z) - y * z)) + 1e-3 * np.sum(b[:-1] ** 2))

    return minimize(loss, np.zeros(xb.shape[1]), method="BFGS").x


def _objects(bank, scores: np.ndarray) -> int:
    """Distinct objects LabelBank.select offers for instance ``scores`` (every surface counting as one)."""
    bg = bank.background if bank.background is not None else np.zeros(len(bank.track_ids), bool)
    return len({-1 if bg[k] else int(k) for k in bank.select(scores)})


def scene_rules(lf: LanguageField) -> tuple[dict[str, Callable[[dict], float]], dict[str, Any]]:
    """The rules of one run, from its label bank and its space only (no query is seen)."""
    bank, cw = lf.label_bank, lf.decision.code_witness
    wt, ws, m = lf.decision.label_witness.threshold, lf.decision.label_witness.scale, lf.decision.margin
    bg = bank.background if bank.background is not None else np.zeros(len(bank.track_ids), bool)
    w, code, y = [], [], []
    for text, true, s in bank.left_out():
        i = int(np.flatnonzero(bank.texts == text)[0])
        z = np.asarray(lf.space.encode(bank.feats[i][None]), np.float32)
        code.append(float(cw.standardised(lf.space.ambiguity(z)[0])))
        w.append((bank.witness(s) - wt) / ws)
        y.append(len({-1 if bg[k] else k for k in true}) > 1)
    x, yy = np.c_[code, w], np.asarray(y, bool)
    b = _logistic(x, yy)
    rules: dict[str, Callable[[dict], float]] = {
        "fused": lambda a: a["code"] + a["label"],
        "scorer": lambda a: a["code"],
        "labels": lambda a: a["label"],
        "count": lambda a: (1.0 if a["objects"] >= 2 else -1.0) + 1e-3 * a["label"],
        "fitted": lambda a: b[0] * a["code"] + b[1] * a["label"] + b[2],
        "margin_lead": lambda a: a["code"] + (m - a["lead"]) / m,
        "margin_cut": lambda a: a["code"] + (m - a["lead"]) / ws,
    }
    calib = {
        "texts": len(yy),
        "shared": int(yy.sum()),
        "auroc_code_in_sample": auroc(x[:, 0], yy),
        "auroc_label_left_out": auroc(x[:, 1], yy),
        "ties_shared": float(np.mean(np.abs(np.asarray(w)[yy] * ws + wt) < 1e-6)),
        "ties_single": float(np.mean(np.abs(np.asarray(w)[~yy] * ws + wt) < 1e-6)),
        "fitted_weights": [round(float(v), 3) for v in b],
        "margin": m,
    }
    return rules, calib


def score_set(lf: LanguageField, queries, views: list[int], rules) -> dict[str, Any]:
    """Every rule's figures on one query set, with each answer's witness terms."""
    feats = np.asarray(lf.encoder.encode_texts([q.text for q in queries]), np.float32)
    codes = np.asarray(lf.space.encode(feats), np.float32)
    bank, cw, lw = lf.label_bank, lf.decision.code_witness, lf.decision.label_witness
    answers = []
    for q, f, c in zip(queries, feats, codes, strict=True):
        s = bank.scores(f)
        res = lf.query_code(c, None, text=q.text, feature=f)
        top = np.sort(s)[::-1]
        answers.append(
            {
                "text": q.text,
                "ambiguous": q.ambiguous,
                "code": float(cw.standardised(lf.space.ambiguity(c[None])[0])),
                "label": float(lw.standardised(bank.witness(s))),
                "lead": -bank.witness(s),
                "objects": _objects(bank, s),
                "object_candidates": sum(x.track_id not in lf.background_tracks for x in res.candidates),
                "best": round(float(top[0]), 4),
            }
        )
    # Every verdict specific: each query answered as a specific one (its target's mask).
    never = replace(lf.decision, rule="scorer", threshold=float("inf"))
    specific_lf = lf.with_config(replace(lf.config, decision="scorer"), decision=never)
    forced = [
        specific_lf.query_code(c, None, text=q.text, feature=f)
        for q, f, c in zip(queries, feats, codes, strict=True)
    ]
    specific = specific_indices(queries)

    def ious(code_sets: list[np.ndarray]) -> dict[str, dict[int, float]]:
        def predict(v: int) -> tuple[np.ndarray, np.ndarray]:
            return saaf_view(lf, code_sets, v)

        return score_views(lf.scene, views, queries, specific, predict, 20)[0]

    as_specific = ious([np.atleast_2d(forced[k].retrieval_codes) for k in specific])
    as_flagged = ious([codes[k][None] for k in specific])  # a flagged answer's mask: the query's code
    truth = np.asarray([q.ambiguous for q in queries])
    out: dict[str, Any] = {"answers": answers}
    for name, rule in rules.items():
        score = np.asarray([rule(a) for a in answers])
        flagged = (score > 0) & np.asarray([a["object_candidates"] > 1 for a in answers])
        iou = {
            q.text: (as_flagged if flagged[k] else as_specific).get(q.text, {}) for k, q in enumerate(queries)
        }
        iou = {t: d for t, d in iou.items() if d}
        out[name] = {
            "saaf_miou": view_mean(iou, views),
            "auroc": auroc(score, truth),
            "ambiguity_accuracy": float(np.mean(flagged == truth)),
            "flag_precision": float(truth[flagged].mean()) if flagged.any() else float("nan"),
            "flag_recall": float(flagged[truth].mean()) if truth.any() else float("nan"),
            "wrong": [q.text for k, q in enumerate(queries) if flagged[k] != truth[k]],
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True, help="suite_bench.py's --work folder")
    ap.add_argument("--scenes", nargs="+", default=None, help="scene keys (default: every runs/*_<preset>)")
    ap.add_argument("--preset", choices=("fast", "full"), default="full", help="which fits to score")
    ap.add_argument("--out", type=Path, default=None, help="default results/decision_ab_<preset>.json")
    args = ap.parse_args()
    out = args.out or ROOT / "results" / f"decision_ab_{args.preset}.json"
    suffix = f"_{args.preset}"
    keys = args.scenes or sorted(p.name[: -len(suffix)] for p in (args.work / "runs").glob(f"*{suffix}"))
    load_start = os.getloadavg()
    scenes: dict[str, Any] = {}
    for key in keys:
        t0 = time.perf_counter()
        lf = LanguageField.load(Run.open(args.work / "runs" / f"{key}{suffix}"))
        if lf.decision.label_witness is None:
            print(f"{key}: the label bank's witness is not calibrated; skipped", flush=True)
            continue
        rules, calib = scene_rules(lf)
        views = select_views(lf.scene, "test")
        sets = {
            "own": list(lf.scene.queries),
            "paraphrases": load_queries(args.work / "queries" / f"{key}.json"),
        }
        scenes[key] = {"calibration": calib, **{n: score_set(lf, q, views, rules) for n, q in sets.items()}}
        p = scenes[key]["paraphrases"]
        print(
            f"{key}: {time.perf_counter() - t0:.0f} s, paraphrase mIoU/AUROC/accuracy "
            + " ".join(
                f"{n} {p[n]['saaf_miou']:.3f}/{p[n]['auroc']:.3f}/{p[n]['ambiguity_accuracy']:.2f}"
                for n in RULES
            ),
            flush=True,
        )
    metrics = ("saaf_miou", "auroc", "ambiguity_accuracy", "flag_precision", "flag_recall")
    seeds = sorted({k.rsplit("_", 1)[-1] for k in scenes})
    mean = {
        qs: {
            group: {
                n: {
                    m: float(
                        np.nanmean(
                            [s[qs][n][m] for k, s in scenes.items() if group in ("all", k.rsplit("_", 1)[-1])]
                        )
                    )
                    for m in metrics
                }
                for n in RULES
            }
            for group in ("all", *seeds)
        }
        for qs in ("own", "paraphrases")
    }
    write_json(
        out,
        {
            "benchmark": "decision_ab",
            "preset": f"offline (SIMULATED image encoder) {args.preset}, fits of benchmarks/suite_bench.py",
            "views": "held-out (every 8th)",
            "rules": list(RULES),
            "machine": {
                "platform": platform.platform(),
                "nproc": os.cpu_count(),
                "load_at_start": list(load_start),
                "load_now": list(os.getloadavg()),
            },
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "scenes": scenes,
            "mean": mean,
        },
    )
    for qs in ("own", "paraphrases"):
        for group, by_rule in mean[qs].items():
            print(qs, group, {n: [round(v, 3) for v in m.values()] for n, m in by_rule.items()})


if __name__ == "__main__":
    main()
