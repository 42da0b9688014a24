"""Relations between instances, resolved in 3D from their boxes and Gaussians, never from text.

Pure functions over arrays: a candidate's world box [2, 3] (min / max corner, z up as in
saaf.query.boxes.support_of), an anchor's box and, where known, its Gaussians' centres [M, 3], and for
view-relative words a camera (world-to-camera [4, 4], OpenCV axes: x right, y down, z forward).

:func:`rank` answers one relation for a set of candidates: which of them satisfy it and in which order
they do (best first). Proximity, view-relative superlatives ("leftmost") and size superlatives always
order every candidate; support, containment and the binary view words ("left of the lemon") are
predicates a candidate may fail, so "the mug on the shelf" can have no answer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from saaf.query.boxes import to_camera

# A support's Gaussians (or its box top) are looked for this far below / above an object's bottom, within
# the object's footprint widened by SUPPORT_MARGIN (metres; the surface under an object is hidden by it).
SUPPORT_BELOW = 0.08
SUPPORT_ABOVE = 0.04
SUPPORT_MARGIN = 0.05
SUPPORT_MIN_POINTS = 5
# Containment: this share of the candidate's box inside the anchor's box (grown by CONTAIN_MARGIN).
CONTAIN_SHARE = 0.5
CONTAIN_MARGIN = 0.02
# "Next to" for a plural or count ("all the mugs next to the lemon"): boxes at most this far apart, in
# units of the larger of the two boxes' diagonals (a singular "next to" takes the nearest, whatever the gap).
NEAR_GAP = 0.75


_VIEW = frozenset(
    {"left_of", "right_of", "in_front_of", "behind", "leftmost", "rightmost", "frontmost", "backmost"}
)


@dataclass(frozen=True)
class Ranked:
    """One relation over N candidates: ``satisfied`` [N] bool and ``order`` [N] indices, best first (the
    satisfied ones first)."""

    satisfied: np.ndarray
    order: np.ndarray

    def best(self) -> int | None:
        """The index of the best satisfying candidate, None when none satisfies."""
        return int(self.order[0]) if len(self.order) and self.satisfied[self.order[0]] else None

    def kept(self) -> list[int]:
        """The satisfying candidates' indices, best first."""
        return [int(k) for k in self.order if self.satisfied[k]]


def box_gap(a: np.ndarray, b: np.ndarray) -> float:
    """Euclidean distance between two boxes [2, 3] (0 when they touch or overlap)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    d = np.maximum(0.0, np.maximum(a[0] - b[1], b[0] - a[1]))
    return float(np.linalg.norm(d))


def centre(box: np.ndarray) -> np.ndarray:
    return np.asarray(box, np.float64).mean(axis=0)


def diagonal(box: np.ndarray) -> float:
    box = np.asarray(box, np.float64)
    return float(np.linalg.norm(np.maximum(box[1] - box[0], 0.0)))


def rests_on(box: np.ndarray, anchor_box: np.ndarray, anchor_points: np.ndarray | None = None) -> bool:
    """Whether an object with ``box`` stands on the anchor surface: with the anchor's Gaussian centres,
    at least SUPPORT_MIN_POINTS of them in the band just under the box's bottom within its footprint (a
    shelf's lower board is found although the shelf's box reaches above the object); with a box only, the
    anchor's top within that band and the object's centre over the anchor's footprint."""
    lo, hi = np.asarray(box[0], np.float64), np.asarray(box[1], np.float64)
    if anchor_points is not None and len(anchor_points):
        pts = np.asarray(anchor_points, np.float64)
        inside = (
            np.all(pts[:, :2] >= lo[:2] - SUPPORT_MARGIN, axis=1)
            & np.all(pts[:, :2] <= hi[:2] + SUPPORT_MARGIN, axis=1)
            & (pts[:, 2] >= lo[2] - SUPPORT_BELOW)
            & (pts[:, 2] <= lo[2] + SUPPORT_ABOVE)
        )
        return int(inside.sum()) >= SUPPORT_MIN_POINTS
    a = np.asarray(anchor_box, np.float64)
    c = (lo[:2] + hi[:2]) / 2.0
    over = bool(np.all(c >= a[0, :2] - SUPPORT_MARGIN) and np.all(c <= a[1, :2] + SUPPORT_MARGIN))
    return over and a[1, 2] - SUPPORT_ABOVE <= lo[2] <= a[1, 2] + SUPPORT_BELOW


def inside_share(box: np.ndarray, anchor_box: np.ndarray, margin: float = CONTAIN_MARGIN) -> float:
    """Share of ``box``'s volume inside ``anchor_box`` grown by ``margin`` (a thin box counts by area)."""
    b = np.asarray(box, np.float64)
    a = np.asarray(anchor_box, np.float64) + np.array([[-margin], [margin]])
    ext = np.maximum(b[1] - b[0], 1e-6)
    overlap = np.maximum(np.minimum(b[1], a[1]) - np.maximum(b[0], a[0]), 0.0)
    return float(np.prod(overlap / ext))


def view_coords(w2c: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per box, its centre's image-plane x (x / z: left is smaller) and its distance from the camera."""
    c = to_camera(w2c, np.asarray([centre(b) for b in boxes]).reshape(-1, 3))
    z = np.maximum(c[:, 2], 1e-6)
    return c[:, 0] / z, np.linalg.norm(c, axis=1)


def _order(values: np.ndarray, satisfied: np.ndarray, largest: bool) -> np.ndarray:
    """Satisfying candidates first, each group by ``values`` (largest or smallest first), stably."""
    v = -np.asarray(values, np.float64) if largest else np.asarray(values, np.float64)
    return np.lexsort((v, ~np.asarray(satisfied, bool)))


def rank(
    name: str,
    boxes: np.ndarray,
    anchor_box: np.ndarray | None = None,
    anchor_points: np.ndarray | None = None,
    w2c: np.ndarray | None = None,
) -> Ranked:
    """The relation ``name`` (saaf.query.parse.RELATIONS) over candidates with ``boxes`` [N, 2, 3]: which
    satisfy it, best first. Binary relations need ``anchor_box`` (and use ``anchor_points``, the anchor's
    Gaussian centres, for support); view-relative ones need the camera ``w2c``."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 2, 3)
    n = len(boxes)
    everyone = np.ones(n, bool)
    if name in ("near", "far", "on", "in", "left_of", "right_of", "in_front_of", "behind"):
        if anchor_box is None:
            raise ValueError(f"relation {name!r} needs an anchor box")
        anchor_box = np.asarray(anchor_box, np.float64)
    if name in _VIEW and w2c is None:
        raise ValueError(f"relation {name!r} needs a camera")
    if name in ("near", "far"):
        gaps = np.array([box_gap(b, anchor_box) for b in boxes])
        dist = np.array([np.linalg.norm(centre(b) - centre(anchor_box)) for b in boxes])
        key = gaps + 1e-3 * dist  # touching boxes (gap 0) by centre distance
        if name == "far":
            return Ranked(everyone, _order(key, everyone, largest=True))
        reach = NEAR_GAP * np.array([max(diagonal(b), diagonal(anchor_box)) for b in boxes])
        return Ranked(gaps <= reach, _order(key, gaps <= reach, largest=False))
    if name == "on":
        ok = np.array([rests_on(b, anchor_box, anchor_points) for b in boxes], bool)
        bottom_gap = np.abs(boxes[:, 0, 2] - anchor_box[1, 2])
        return Ranked(ok, _order(bottom_gap, ok, largest=False))
    if name == "in":
        share = np.array([inside_share(b, anchor_box) for b in boxes])
        ok = share >= CONTAIN_SHARE
        return Ranked(ok, _order(share, ok, largest=True))
    if name in ("left_of", "right_of", "in_front_of", "behind"):
        x, depth = view_coords(w2c, boxes)
        ax, adepth = view_coords(w2c, anchor_box[None])
        ok = {
            "left_of": x < ax[0],
            "right_of": x > ax[0],
            "in_front_of": depth < adepth[0],
            "behind": depth > adepth[0],
        }[name]
        # Among those on the named side, the one nearest the anchor.
        dist = np.array([box_gap(b, anchor_box) for b in boxes])
        return Ranked(ok, _order(dist, ok, largest=False))
    if name in ("leftmost", "rightmost", "frontmost", "backmost"):
        x, depth = view_coords(w2c, boxes)
        key, largest = {
            "leftmost": (x, False),
            "rightmost": (x, True),
            "frontmost": (depth, False),
            "backmost": (depth, True),
        }[name]
        return Ranked(everyone, _order(key, everyone, largest))
    size = boxes[:, 1] - boxes[:, 0]
    if name in ("biggest", "smallest"):
        return Ranked(everyone, _order(np.prod(np.maximum(size, 0.0), axis=1), everyone, name == "biggest"))
    if name in ("tallest", "shortest"):
        return Ranked(everyone, _order(size[:, 2], everyone, name == "tallest"))
    if name in ("highest", "lowest"):
        return Ranked(everyone, _order(boxes[:, :, 2].mean(axis=1), everyone, name == "highest"))
    raise ValueError(f"unknown relation {name!r}")


def negate(r: Ranked) -> Ranked:
    """ "not on the shelf": the candidates that fail the relation, in their order; for a superlative
    ("not the biggest") every candidate but the best."""
    if r.satisfied.all():
        ok = np.ones(len(r.order), bool)
        if len(r.order):
            ok[r.order[0]] = False
    else:
        ok = ~r.satisfied
    return Ranked(ok, np.concatenate([r.order[ok[r.order]], r.order[~ok[r.order]]]))


def union_box(boxes: list[np.ndarray]) -> np.ndarray:
    """The box [2, 3] around ``boxes`` (a surface made of several tracks, e.g. a table's top and edge)."""
    b = np.asarray(boxes, np.float64).reshape(-1, 2, 3)
    return np.stack([b[:, 0].min(axis=0), b[:, 1].max(axis=0)])
