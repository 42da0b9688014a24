"""Metric functions on plain arrays: mask IoU, accuracy, box centres, means. Elsewhere: box IoU in
saaf.arrays, AUROC in saaf.autoencoder.calibrate, the track-to-ground-truth vote in saaf.scene.truth."""

from __future__ import annotations

from collections.abc import Iterable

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


def box_center(box: np.ndarray) -> np.ndarray:
    """[3] centre of a [2, 3] box."""
    box = np.asarray(box, np.float64)
    return (box[0] + box[1]) / 2.0


# Object size classes by the largest side of the true box (metres): the synthetic catalogue's objects run
# from a 5 cm golf ball to 30 cm books; small things (balls, apples, cans seen from the side) sit below
# 10 cm, mugs, bowls, cans and boxes at 10-20 cm, bottles and books above.
SIZE_EDGES = (("small", 0.10), ("medium", 0.20))
SIZES = ("small", "medium", "large")


def size_class(box: np.ndarray) -> str:
    """ "small", "medium" or "large": the largest side of a [2, 3] box against SIZE_EDGES."""
    b = np.asarray(box, np.float64)
    side = float(np.max(b[1] - b[0]))
    for name, edge in SIZE_EDGES:
        if side < edge:
            return name
    return "large"


def by_size(rows: Iterable[tuple[str, float]]) -> dict[str, dict[str, float]]:
    """{size class: {"n", "mean"}} of (size class, value) pairs, every class of SIZES present (n 0, mean
    NaN when none)."""
    groups: dict[str, list[float]] = {k: [] for k in SIZES}
    for k, v in rows:
        groups.setdefault(k, []).append(v)
    return {k: {"n": len(v), "mean": mean(v)} for k, v in groups.items()}


def mean(values: Iterable[float]) -> float:
    """Mean ignoring NaN; NaN when nothing is left."""
    v = np.asarray([x for x in values if x is not None], np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else float("nan")
