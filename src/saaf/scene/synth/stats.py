"""What a written scene looks like from its cameras: object sizes in pixels and occlusion between objects.

Read from the scene's own instance and depth maps (any scene in the docs/SCENE_FORMAT layout with them), so a
benchmark or a test can state how small and how cluttered the scenes it ran on were.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from saaf.errors import SaafError
from saaf.io import read_json

# An object counts as hidden behind another in a view when this many of its outline pixels touch a
# nearer object (depth smaller by more than OCCLUSION_DEPTH_M): a few pixels are anti-aliasing-free
# contact lines between touching objects, more is a real overlap in the image.
OCCLUSION_PIXELS = 5
OCCLUSION_DEPTH_M = 0.005


def _occluded_pixels(ids: np.ndarray, depth: np.ndarray, k: int, objects: np.ndarray) -> int:
    """Pixels of object ``k`` that have a 4-neighbour on another, nearer object."""
    mine = ids == k
    hit = np.zeros_like(mine)
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        nb_ids = np.roll(ids, (dy, dx), axis=(0, 1))
        nb_depth = np.roll(depth, (dy, dx), axis=(0, 1))
        other = np.isin(nb_ids, objects) & (nb_ids != k) & (nb_depth > 0)
        hit |= mine & other & (nb_depth < depth - OCCLUSION_DEPTH_M)
    # np.roll wraps around: the outermost rows and columns have no real neighbour on that side.
    hit[[0, -1], :] = False
    hit[:, [0, -1]] = False
    return int(hit.sum())


def scene_stats(root: str | Path) -> dict[str, Any]:
    """Per object: pixels in its best view, views it is seen in, views where another object hides part
    of it; and the scene's smallest best view and share of (object, view) pairs with occlusion."""
    from saaf.scene.load import load_scene

    scene = load_scene(root)
    if not scene.has_instances or not scene.has_depth:
        raise SaafError(root, "scene statistics need instance and depth maps")
    # Catalogue names where scene.json has them (synthetic scenes), else the labels.
    names = {i.get("id"): i.get("name") for i in read_json(Path(root) / "scene.json").get("instances", [])}
    objects = {i.id: names.get(i.id) or i.label for i in scene.instances if i.kind == "object"}
    ids_arr = np.array(sorted(objects))
    best = dict.fromkeys(objects, 0)
    seen = dict.fromkeys(objects, 0)
    hidden = dict.fromkeys(objects, 0)
    for v in range(len(scene.frames)):
        ids = scene.load_instance(v).astype(np.int64)
        depth = scene.load_depth(v)
        counts = np.bincount(ids.ravel(), minlength=int(ids_arr.max(initial=0)) + 1)
        for k in objects:
            n = int(counts[k]) if k < len(counts) else 0
            if n == 0:
                continue
            best[k] = max(best[k], n)
            seen[k] += 1
            hidden[k] += _occluded_pixels(ids, depth, k, ids_arr) >= OCCLUSION_PIXELS
    per_object = {
        objects[k]: {"best_view_px": best[k], "views_seen": seen[k], "views_occluded": int(hidden[k])}
        for k in objects
    }
    pairs = sum(seen.values())
    return {
        "objects": len(objects),
        "smallest_best_view_px": min(best.values(), default=0),
        "occluded_view_fraction": float(sum(hidden.values()) / pairs) if pairs else 0.0,
        "objects_occluded_somewhere": int(sum(h > 0 for h in hidden.values())),
        "per_object": per_object,
    }
