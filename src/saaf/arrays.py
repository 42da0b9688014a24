"""Small array helpers every layer shares (the lowest layer that needs one is the home of it)."""

from __future__ import annotations

from typing import Any

import numpy as np


def l2_normalise(x: Any, eps: float = 1e-12, dtype: Any = np.float32) -> np.ndarray:
    """Rows of ``x`` [..., k] scaled to unit length (zero rows stay zero), as ``dtype``."""
    x = np.asarray(x, dtype=dtype)
    return (x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), eps)).astype(dtype, copy=False)
