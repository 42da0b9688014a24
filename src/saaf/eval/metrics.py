"""Metric functions on plain arrays: mask IoU, accuracy, 3D box IoU, track-to-GT map (AUROC: saaf.space)."""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np


def mask_iou(pred: np.ndarray, gt: np.ndarray) -> float:
    """IoU of two [H, W] bool masks; 1.0 when both are empty (nothing to find, nothing found)."""
    pred, gt = np.asarray(pred, bool), np.asarray(gt, bool)
    union = np.logical_or(pred, gt).sum()
    if union == 0:
        return 1.0
    return float(np.logical_and(pred, gt).sum() / union)


def accuracy(predicted: Iterable[bool], truth: Iterable[bool]) -> float:
    """Fraction of equal booleans; NaN for empty input."""
    p = np.asarray(list(predicted), bool)
    t = np.asarray(list(truth), bool)
    return float((p == t).mean()) if p.size else float("nan")


def box_iou_3d(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two axis-aligned boxes given as [2, 3] (min corner, max corner)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    inter = np.clip(np.minimum(a[1], b[1]) - np.maximum(a[0], b[0]), 0.0, None).prod()
    vol_a = np.clip(a[1] - a[0], 0.0, None).prod()
    vol_b = np.clip(b[1] - b[0], 0.0, None).prod()
    union = vol_a + vol_b - inter
    return float(inter / union) if union > 0 else 0.0


def box_center(box: np.ndarray) -> np.ndarray:
    """[3] centre of a [2, 3] box."""
    box = np.asarray(box, np.float64)
    return (box[0] + box[1]) / 2.0


def object_ids(scene) -> set[int]:
    """Ids of the scene's ``kind: "object"`` instances. Everything else is background: ``background_id``,
    ids with no scene.json entry (other tools write table, floor and walls as 0 with no entry) and
    instances of kind "background"."""
    return {int(i.id) for i in scene.instances if i.kind != "background"}


def dominant_id(counts: Mapping[int, int], objects: set[int]) -> tuple[int, float]:
    """(id, share) of the pixel counts ``{gt id: pixels}`` of one track or crop, background counted.

    Background pixels (every id not in ``objects``) are pooled into one class, id 0, that competes with
    each object: a track is an object's only when that object holds more of its pixels than any other
    object and than the background together. A table track with a lemon on it is background (0), not
    "lemon". Ties go to the background; no pixels gives (0, 0.0).
    """
    total = sum(counts.values())
    if total <= 0:
        return 0, 0.0
    obj = {int(i): int(n) for i, n in counts.items() if int(i) in objects and n > 0}
    bg = total - sum(obj.values())
    if obj:
        best = max(obj, key=lambda i: (obj[i], -i))
        if obj[best] > bg:
            return best, obj[best] / total
    return 0, bg / total


def majority_map(pairs: Iterable[tuple[np.ndarray, np.ndarray]], objects: set[int]) -> dict[int, int]:
    """Track id -> ground-truth object id by :func:`dominant_id` over the pixels summed over frames.

    ``pairs`` yields ([H, W] track-id map, [H, W] GT instance map) per frame (0 = no track / nothing);
    ``objects`` from :func:`object_ids`. A track that lies mostly on background maps to 0.
    """
    counts: dict[int, dict[int, int]] = {}
    for tracks, gt in pairs:
        sel = tracks > 0
        if not sel.any():
            continue
        t = tracks[sel].astype(np.int64)
        g = gt[sel].astype(np.int64)
        keys, n = np.unique(np.stack([t, g], axis=1), axis=0, return_counts=True)
        for (ti, gi), c in zip(keys.tolist(), n.tolist(), strict=True):
            per = counts.setdefault(ti, {})
            per[gi] = per.get(gi, 0) + c
    return {ti: dominant_id(per, objects)[0] for ti, per in sorted(counts.items())}


def mean(values: Iterable[float]) -> float:
    """Mean ignoring NaN; NaN when nothing is left."""
    v = np.asarray([x for x in values if x is not None], np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else float("nan")
