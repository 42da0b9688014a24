"""Small array helpers every layer shares (the lowest layer that needs one is the home of it)."""

from __future__ import annotations

from typing import Any

import numpy as np


def l2_normalise(x: Any, eps: float = 1e-12, dtype: Any = np.float32) -> np.ndarray:
    """Rows of ``x`` [..., k] scaled to unit length (zero rows stay zero), as ``dtype``."""
    x = np.asarray(x, dtype=dtype)
    return (x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), eps)).astype(dtype, copy=False)


def box_iou(a: Any, b: Any) -> float:
    """IoU of two axis-aligned boxes given as [2, k] (min corner, max corner), any k (3 for world boxes)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    inter = np.clip(np.minimum(a[1], b[1]) - np.maximum(a[0], b[0]), 0.0, None).prod()
    union = np.clip(a[1] - a[0], 0.0, None).prod() + np.clip(b[1] - b[0], 0.0, None).prod() - inter
    return float(inter / union) if union > 0 else 0.0
