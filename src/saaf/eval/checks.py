"""The query checks of a run against ground truth: per specific query the mean mask IoU over views and the
3D centroid error, per ambiguous query whether it is flagged and the recall of its true ids among the
candidates, and one scripted dialogue.

The small, fast subset of ``saaf eval`` that the query tests and the field benchmark assert and report,
scored by the same protocol (``saaf.eval.protocol``): the same specific queries, the same per-view IoU
and the same track-to-ground-truth vote.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from saaf.eval.metrics import box_center, mean
from saaf.eval.protocol import (
    candidate_recall,
    retrieval_codes,
    saaf_view,
    score_views,
    specific_indices,
    track_to_gt,
)
from saaf.query.dialogue import Dialogue
from saaf.query.field import LanguageField


def query_checks(lf: LanguageField, trackset: Any, views: list[int], min_pixels: int = 50) -> dict[str, Any]:
    """Score every scene query on ``views``; see the module docstring. ``min_pixels``: ground-truth pixels
    an object needs in a view for that view to count in its IoU."""
    scene = lf.scene
    mapping = track_to_gt(scene, trackset)
    queries = list(scene.queries)
    results = [lf.query(q.text) for q in queries]
    specific = specific_indices(queries)
    codes = retrieval_codes(results, np.stack([r.code for r in results]), specific)
    iou, _, _ = score_views(scene, views, queries, specific, lambda v: saaf_view(lf, codes, v), min_pixels)
    timings: dict[str, list[float]] = {}
    rows_specific, rows_ambiguous = [], []
    for q, res in zip(queries, results, strict=True):
        for k, v in res.timings.items():
            timings.setdefault(k, []).append(v)
        cand_gt = sorted({mapping.get(c.track_id, 0) for c in res.candidates} - {0})
        if q.ambiguous:
            rows_ambiguous.append(
                {
                    "text": q.text,
                    "flagged": bool(res.ambiguous),
                    "candidates": cand_gt,
                    "recall": candidate_recall(cand_gt, q.ids),
                    "score": res.score,
                    "norm": res.norm,
                }
            )
            continue
        if not q.specific:
            continue
        row: dict[str, Any] = {
            "text": q.text,
            "flagged": bool(res.ambiguous),
            "target_gt": mapping.get(res.track_id, 0) if res.track_id is not None else None,
            "ids": q.ids,
            "mean_iou": mean(iou.get(q.text, {}).values()),
            "views": len(iou.get(q.text, {})),
            "score": res.score,
            "norm": res.norm,
        }
        box = scene.instance(q.ids[0]).aabb_world
        if res.centroid is not None and box is not None:
            row["centroid_error_m"] = float(np.linalg.norm(res.centroid - box_center(box)))
        rows_specific.append(row)
    return {
        "track_to_gt": mapping,
        "specific": rows_specific,
        "ambiguous": rows_ambiguous,
        "timings_ms": {k: float(np.median(v)) for k, v in timings.items()},
    }


def scripted_dialogue(
    lf: LanguageField, trackset: Any, view: int, script: tuple[str, ...] = ("apple", "the green one")
) -> dict[str, Any]:
    """Play ``script`` in one dialogue; returns the transcript and the ground-truth id it ended on."""
    mapping = track_to_gt(lf.scene, trackset)
    d = Dialogue(lf, view=view)
    lines, turn = [], None
    for utterance in script:
        turn = d.say(utterance)
        lines.append({"user": utterance, "saaf": turn.text, "kind": turn.kind})
    final = None if turn is None or turn.result is None else turn.result.track_id
    return {"transcript": lines, "final_track": final, "final_gt": mapping.get(final, 0) if final else None}
