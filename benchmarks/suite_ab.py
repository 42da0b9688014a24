"""A/B of the query-side decision on fitted suite runs, without refitting (results/suite_bench_fast_ab.json).

Run: .venv/bin/python benchmarks/suite_ab.py --work /tmp/x/suite [--preset full] [--scenes KEY ...]

``benchmarks/suite_bench.py`` fits and evaluates; this script takes the run folders it left in ``--work``
(``runs/<scene>_fast``, with ``queries/<scene>.json`` the paraphrases it resolved) and answers every query
of both query sets under each ``LanguageField`` setting of ``VARIANTS`` on the same fit: ambiguity AUROC (of
the score each answer carries) and accuracy, precision and recall of the ambiguous verdict, clarification
recall and precision (the true objects among an ambiguous query's candidates), and the SaaF mIoU of specific
queries on the held-out views, through the evaluation protocol (``saaf.eval.protocol``: views, per-view IoU,
view mean). Only the query side differs between variants, so a difference is the decision's, never the
fit's. The offline preset SIMULATES the image encoder.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from saaf.autoencoder.calibrate import auroc
from saaf.eval.protocol import (
    load_queries,
    retrieval_codes,
    saaf_view,
    score_views,
    select_views,
    specific_indices,
    track_to_gt,
    view_mean,
)
from saaf.io import write_json
from saaf.pipeline import Run
from saaf.query import LanguageField
from saaf.tracks import TrackSet

ROOT = Path(__file__).resolve().parent
# name -> LanguageField settings. "paper": the paper's reading of a specific answer (the query's own code)
# and its verdict (the space's scorer alone, kept when the labels offer one object), candidates from the
# label bank; "paper_codes": also the paper's candidates (prototypes along the query's code); "saaf_scorer":
# saaf's retrieval and one-candidate rule with the scorer alone; "saaf_candidates": a surface answered with
# every candidate when all are surfaces (the rule before LabelBank.tied_surfaces); "saaf": the defaults,
# the fused decision (saaf.calibration.decision).
VARIANTS: dict[str, dict[str, Any]] = {
    "paper": {"retrieve_with": "query", "ask_one": True, "decision": "scorer"},
    "paper_codes": {
        "retrieve_with": "query",
        "ask_one": True,
        "decision": "scorer",
        "candidate_source": "codes",
    },
    "saaf_scorer": {"retrieve_with": "target", "ask_one": False, "decision": "scorer"},
    "saaf_candidates": {
        "retrieve_with": "target",
        "ask_one": False,
        "decision": "fused",
        "surfaces": "candidates",
    },
    "saaf": {"retrieve_with": "target", "ask_one": False, "decision": "fused", "surfaces": "tied"},
}
METRICS = (
    "saaf_miou",
    "auroc",
    "ambiguity_accuracy",
    "flag_precision",
    "flag_recall",
    "clarification_recall",
    "clarification_precision",
    "specific_at_iou0",
)


def _mean(values: list[float]) -> float:
    return float(np.mean(values)) if values else float("nan")


def score_set(lf: LanguageField, scene, queries, views: list[int], gt_of: dict[int, int]) -> dict[str, Any]:
    """Every variant's figures on one query set (answers computed once per variant, masks per view)."""
    feats = np.asarray(lf.encoder.encode_texts([q.text for q in queries]), np.float32)
    codes = np.asarray(lf.space.encode(feats), np.float32)
    specific = specific_indices(queries)
    out: dict[str, Any] = {}
    base = lf
    for name, setting in VARIANTS.items():
        lf = base.with_config(replace(base.config, **setting))  # each variant from the field's defaults
        answers = [
            lf.query_code(c, None, text=q.text, feature=f)
            for c, q, f in zip(codes, queries, feats, strict=True)
        ]
        rcodes = retrieval_codes(answers, codes, specific)  # per query [k, d]: the mask's union

        def predict(v: int, rcodes=rcodes, lf=lf) -> tuple[np.ndarray, np.ndarray]:
            return saaf_view(lf, rcodes, v)

        iou, _, _ = score_views(scene, views, queries, specific, predict, 20)
        pairs = list(zip(answers, queries, strict=True))
        offered = [
            ({gt_of.get(c.track_id, 0) for c in a.candidates}, set(q.ids)) for a, q in pairs if q.ambiguous
        ]
        truth = np.asarray([q.ambiguous for q in queries])
        flagged = np.asarray([a.ambiguous for a in answers])
        per_query = {t: float(np.mean(list(d.values()))) for t, d in iou.items()}
        out[name] = {
            "saaf_miou": view_mean(iou, views),
            "auroc": auroc(np.asarray([a.score for a in answers]), truth),
            "ambiguity_accuracy": float(np.mean(flagged == truth)),
            "flag_precision": float(truth[flagged].mean()) if flagged.any() else float("nan"),
            "flag_recall": float(flagged[truth].mean()) if truth.any() else float("nan"),
            "clarification_recall": _mean([len(c & t) / len(t) for c, t in offered]),
            "clarification_precision": _mean([len(c & t) / max(len(c), 1) for c, t in offered]),
            "specific_at_iou0": sum(v <= 1e-6 for v in per_query.values()),
            "per_query_iou": {t: round(v, 4) for t, v in per_query.items()},
            "flagged": [q.text for a, q in pairs if a.ambiguous],
            "reasons": {
                r: sum(a.reason == r for a in answers) for r in ("scorer", "one candidate", "surfaces")
            },
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True, help="suite_bench.py's --work folder")
    ap.add_argument("--scenes", nargs="+", default=None, help="scene keys (default: every runs/*_<preset>)")
    ap.add_argument("--preset", choices=("fast", "full"), default="fast", help="which fits to score")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "suite_bench_fast_ab.json")
    args = ap.parse_args()
    suffix = f"_{args.preset}"
    keys = args.scenes or sorted(p.name[: -len(suffix)] for p in (args.work / "runs").glob(f"*{suffix}"))
    load_start = os.getloadavg()
    scenes: dict[str, Any] = {}
    for key in keys:
        t0 = time.perf_counter()
        run = Run.open(args.work / "runs" / f"{key}{suffix}")
        lf = LanguageField.load(run)
        scene = lf.scene
        views = select_views(scene, "test")
        gt_of = track_to_gt(scene, TrackSet.load(run.require("tracks")))
        sets = {
            "own": list(scene.queries),
            "paraphrases": load_queries(args.work / "queries" / f"{key}.json"),
        }
        scenes[key] = {qs: score_set(lf, scene, q, views, gt_of) for qs, q in sets.items()}
        p = scenes[key]["paraphrases"]
        print(
            f"{key}: {time.perf_counter() - t0:.0f} s, paraphrase mIoU / AUROC / accuracy / recall "
            + " ".join(
                f"{n} {p[n]['saaf_miou']:.3f}/{p[n]['auroc']:.3f}/{p[n]['ambiguity_accuracy']:.2f}"
                f"/{p[n]['clarification_recall']:.2f}"
                for n in VARIANTS
            ),
            flush=True,
        )
    mean = {
        qs: {
            n: {k: float(np.nanmean([s[qs][n][k] for s in scenes.values()])) for k in METRICS}
            for n in VARIANTS
        }
        for qs in ("own", "paraphrases")
    }
    write_json(
        args.out,
        {
            "benchmark": "suite_ab",
            "preset": f"offline (SIMULATED image encoder) {args.preset}, fits of benchmarks/suite_bench.py",
            "views": "held-out (every 8th)",
            "variants": VARIANTS,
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
        print(qs, {n: {k: round(v, 3) for k, v in m.items()} for n, m in mean[qs].items()})


if __name__ == "__main__":
    main()
