"""Which ground-truth object a track shows: the vote that the offline labeller and the evaluation share
(ground truth from scene.json and instance/, which only the offline preset's simulators and the evaluation
read)."""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np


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
