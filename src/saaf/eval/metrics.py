"""Metric functions on plain arrays: mask IoU, accuracy, 3D box IoU, means (AUROC: saaf.space.calibrate;
the track-to-ground-truth vote: saaf.scene.truth)."""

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


def mean(values: Iterable[float]) -> float:
    """Mean ignoring NaN; NaN when nothing is left."""
    v = np.asarray([x for x in values if x is not None], np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else float("nan")
