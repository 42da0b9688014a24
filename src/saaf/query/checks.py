"""The query checks of a run against ground truth (scene instance maps, scene.json boxes, queries.json):
per specific query the mean mask IoU over views and the 3D centroid error, per ambiguous query whether it is
flagged and the recall of its true ids among the candidates, and one scripted dialogue.

Track ids map to ground-truth ids by majority overlap of the track masks with the instance maps, background
counted (``saaf.eval.metrics.dominant_id``); that mapping is used for scoring only. The full evaluation with
baselines is ``saaf eval``; this is the small, fast subset that the query tests and the field benchmark
assert and report.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from saaf.errors import SaafError
from saaf.eval.metrics import box_center, majority_map, mask_iou, object_ids
from saaf.query.dialogue import Dialogue
from saaf.query.field import LanguageField


def track_to_gt(lf: LanguageField, trackset: Any) -> dict[int, int]:
    """Track id -> ground-truth instance id (0 = background / nothing) by majority pixel overlap."""
    scene = lf.scene
    if not scene.has_instances:
        raise SaafError(scene.root, "has no instance maps; the query checks need ground truth")
    pairs = ((trackset.id_map(f), scene.load_instance(f)) for f in trackset.frames)
    return majority_map(pairs, object_ids(scene))


def query_checks(lf: LanguageField, trackset: Any, views: list[int], min_pixels: int = 50) -> dict[str, Any]:
    """Score every scene query on ``views``; see the module docstring. ``min_pixels``: ground-truth pixels
    an object needs in a view for that view to count in its IoU."""
    scene = lf.scene
    mapping = track_to_gt(lf, trackset)
    gts = {v: scene.load_instance(v) for v in views}
    specific, ambiguous = [], []
    timings: dict[str, list[float]] = {}
    for q in scene.queries:
        res = lf.query(q.text)
        for k, v in res.timings.items():
            timings.setdefault(k, []).append(v)
        cand_gt = sorted({mapping.get(c.track_id, 0) for c in res.candidates} - {0})
        if q.ambiguous:
            ambiguous.append(
                {
                    "text": q.text,
                    "flagged": bool(res.ambiguous),
                    "candidates": cand_gt,
                    "recall": len(set(cand_gt) & set(q.ids)) / len(q.ids),
                    "score": res.score,
                    "norm": res.norm,
                }
            )
            continue
        ious = {}
        for v in views:
            gt = np.isin(gts[v], q.ids)
            if gt.sum() < min_pixels:
                continue
            mask = lf.query_code(res.code, v).mask
            ious[v] = mask_iou(mask, gt)
        row: dict[str, Any] = {
            "text": q.text,
            "flagged": bool(res.ambiguous),
            "target_gt": mapping.get(res.track_id, 0) if res.track_id is not None else None,
            "ids": q.ids,
            "mean_iou": float(np.mean(list(ious.values()))) if ious else float("nan"),
            "views": len(ious),
            "score": res.score,
            "norm": res.norm,
        }
        box = scene.instance(q.ids[0]).aabb_world if len(q.ids) == 1 else None
        if res.centroid is not None and box is not None:
            row["centroid_error_m"] = float(np.linalg.norm(res.centroid - box_center(box)))
        specific.append(row)
    return {
        "track_to_gt": mapping,
        "specific": specific,
        "ambiguous": ambiguous,
        "timings_ms": {k: float(np.median(v)) for k, v in timings.items()},
    }


def scripted_dialogue(
    lf: LanguageField, trackset: Any, view: int, script: tuple[str, ...] = ("apple", "the green one")
) -> dict[str, Any]:
    """Play ``script`` in one dialogue; returns the transcript and the ground-truth id it ended on."""
    mapping = track_to_gt(lf, trackset)
    d = Dialogue(lf, view=view)
    lines, turn = [], None
    for utterance in script:
        turn = d.say(utterance)
        lines.append({"user": utterance, "saaf": turn.text, "kind": turn.kind})
    final = None if turn is None or turn.result is None else turn.result.track_id
    return {"transcript": lines, "final_track": final, "final_gt": mapping.get(final, 0) if final else None}
