"""Helpers both layouts share: box corners, camera framing, a scene.json instance entry.

Kept apart from generate.py so that the room layout (room.py) and the table-top generator import them
without importing each other.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from saaf.scene.camera import Camera, look_at_gl

FOV_Y_DEG = 50.0


def _box_corners(v: np.ndarray) -> np.ndarray:
    """[8, 3] corners of the axis-aligned box of points [N, 3]."""
    lo, hi = v.min(0), v.max(0)
    return np.array(
        [[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)]
    )


def _fit_distance(
    direction: np.ndarray,
    target: np.ndarray,
    points: np.ndarray,
    K: np.ndarray,
    size: tuple[int, int],
    margin: float = 0.06,
) -> float:
    """Smallest distance along ``direction`` from ``target`` at which all ``points`` [P, 3] project
    inside the image with ``margin`` (fraction of the size) to spare (bisection on the distance)."""
    w, h = size
    lo, hi = 0.1, 5.0
    for _ in range(30):
        d = (lo + hi) / 2
        cam = Camera.from_c2w_gl(look_at_gl(target + d * direction, target), K, w, h)
        uv, z = cam.project(points)
        inside = (
            np.all(z > 0.05)
            and np.all((uv[:, 0] > margin * w) & (uv[:, 0] < (1 - margin) * w))
            and np.all((uv[:, 1] > margin * h) & (uv[:, 1] < (1 - margin) * h))
        )
        lo, hi = (lo, d) if inside else (d, hi)
    return hi


def _entry(id_: int, name: str, kind: str, text: dict[str, Any], v: np.ndarray, T: np.ndarray) -> dict:
    """One scene.json instance; ``v`` [N, 3] are its world-space vertices, ``T`` [4, 4] its pose."""
    return {
        "id": id_,
        "name": name,
        **text,
        "aabb_world": [v.min(0).round(5).tolist(), v.max(0).round(5).tolist()],
        "pose_world": T.round(6).tolist(),
        "kind": kind,
    }


def _background_entry(id_: int, name: str, bg_text: tuple, v: np.ndarray) -> dict:
    """The scene.json instance of a background surface (table, floor, wall) written as an instance:
    ``bg_text`` is (label, supercategories, colour, description); its category is its label."""
    label, sup, color, desc = bg_text
    text = {"label": label, "category": label, "supercategories": sup, "color": color, "description": desc}
    return _entry(id_, name, "background", text, v, np.eye(4))


def _object_entry(id_: int, spec: Any, v: np.ndarray, T: np.ndarray, source: str) -> dict:
    """The scene.json instance of a placed catalogue object ``spec`` (its names and colour from the
    catalogue), with the mesh ``source`` it was built from."""
    text = {
        "label": spec.label,
        "category": spec.category,
        "supercategories": list(spec.supercategories),
        "color": spec.color,
        "description": spec.description,
    }
    return {**_entry(id_, spec.name, "object", text, v, T), "source": source}
