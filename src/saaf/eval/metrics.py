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


def mean(values: Iterable[float]) -> float:
    """Mean ignoring NaN; NaN when nothing is left."""
    v = np.asarray([x for x in values if x is not None], np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else float("nan")
