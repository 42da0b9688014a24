"""The VLM's input: a collage of several of an instance's largest-area views, background blacked out."""

from __future__ import annotations

import base64
import io
import math

import numpy as np
from PIL import Image

from saaf.labels.base import TrackViews
from saaf.labels.crops import square_crop


def pick_frames(views: TrackViews, num: int = 4, pool: int = 8, seed: int = 0) -> list[int]:
    """``num`` frames drawn at random (seeded per track) among the ``pool`` largest-area ones.

    The paper draws at random among the top frames so that the views are not all adjacent ones.
    Returned largest-area first.
    """
    ranked = views.frames_by_area()
    top = ranked[: max(pool, num)]
    if len(top) <= num:
        return top
    rng = np.random.default_rng([seed, views.track_id])
    chosen = set(rng.choice(len(top), size=num, replace=False).tolist())
    return [f for k, f in enumerate(top) if k in chosen]


def make_collage(views: TrackViews, frames: list[int], tile: int = 256) -> np.ndarray:
    """[rows*tile, cols*tile, 3] uint8 grid of the masked square crops of ``frames`` (black elsewhere)."""
    cols = max(1, math.ceil(math.sqrt(len(frames))))
    rows = max(1, math.ceil(len(frames) / cols))
    out = np.zeros((rows * tile, cols * tile, 3), np.uint8)
    for k, f in enumerate(frames):
        r, c = divmod(k, cols)
        out[r * tile : (r + 1) * tile, c * tile : (c + 1) * tile] = square_crop(
            views.image(f), views.mask(f), tile
        )
    return out


def png_data_url(image: np.ndarray) -> str:
    """A ``data:image/png;base64,...`` URL of a [H, W, 3] uint8 image."""
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")
