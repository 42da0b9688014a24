"""LangSplat-style crops: the mask's bounding box, background blacked out, padded square, resized (the
VLM collage and the image encoders share them)."""

from __future__ import annotations

import numpy as np
from PIL import Image

from saaf.errors import SaafError


def mask_bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    """(y0, x0, y1, x1) of a [H, W] bool mask, end-exclusive; raises on an empty mask."""
    ys = np.flatnonzero(mask.any(axis=1))
    xs = np.flatnonzero(mask.any(axis=0))
    if ys.size == 0:
        raise SaafError("mask", "empty mask: nothing to crop")
    return int(ys[0]), int(xs[0]), int(ys[-1]) + 1, int(xs[-1]) + 1


def square_crop(image: np.ndarray, mask: np.ndarray, size: int | None = None) -> np.ndarray:
    """Crop ``image`` [H, W, 3] uint8 to ``mask`` [H, W] bool as LangSplat does.

    Pixels outside the mask are black, the bounding box is padded with black to a square (content
    centred), and the square is resized to ``size`` x ``size`` (bicubic) when ``size`` is given.
    Returns [S, S, 3] uint8.
    """
    if image.shape[:2] != mask.shape:
        raise SaafError("crop", f"image {image.shape[:2]} and mask {mask.shape} differ in size")
    y0, x0, y1, x1 = mask_bbox(mask)
    patch = np.where(mask[y0:y1, x0:x1, None], image[y0:y1, x0:x1, :3], 0).astype(np.uint8)
    h, w = patch.shape[:2]
    side = max(h, w)
    out = np.zeros((side, side, 3), np.uint8)
    oy, ox = (side - h) // 2, (side - w) // 2
    out[oy : oy + h, ox : ox + w] = patch
    if size is not None and side != size:
        out = np.asarray(Image.fromarray(out).resize((size, size), Image.BICUBIC))
    return out
