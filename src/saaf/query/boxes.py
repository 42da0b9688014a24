"""From a query code to a 3D answer: select Gaussians by cosine, keep the dominant spatial cluster, box it."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import ndimage

# A voxel grid larger than this many cells is coarsened so that clustering stays cheap.
_MAX_CELLS = 4_000_000


@dataclass
class Selection:
    """Gaussians chosen for a query.

    indices:  [M] int64 indices into the field's Gaussians (the dominant cluster only).
    weights:  [M] float32 opacity weights of those Gaussians.
    box:      [2, 3] world min and max corner, or None when nothing was selected.
    centroid: [3] world centre of the box, or None.
    """

    indices: np.ndarray
    weights: np.ndarray
    box: np.ndarray | None
    centroid: np.ndarray | None


def cosine_to(features: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Cosine of each row of ``features`` [N, d] with ``q`` [d]; rows of zero norm score 0. Returns [N]."""
    fn = np.linalg.norm(features, axis=1)
    qn = float(np.linalg.norm(q))
    if qn == 0.0:
        return np.zeros(len(features), np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (features @ q) / (fn * qn)
    return np.where(fn > 0, s, 0.0).astype(np.float32)


def select_gaussians(
    features: np.ndarray,
    opacities: np.ndarray,
    q: np.ndarray,
    tau: float,
    min_opacity: float = 0.1,
) -> tuple[np.ndarray, np.ndarray]:
    """Gaussians with ``cos(q, f_g) > tau`` and opacity above ``min_opacity``.

    features [N, d], opacities [N] (activated, in [0, 1]), q [d]. Returns (indices [M], weights [M]) where
    the weight is the opacity times the cosine: faint or half-matching Gaussians count less.
    """
    cos = cosine_to(features, q)
    keep = np.flatnonzero((cos > tau) & (opacities > min_opacity))
    return keep.astype(np.int64), (opacities[keep] * cos[keep]).astype(np.float32)


def dominant_cluster(points: np.ndarray, weights: np.ndarray, voxel: float) -> np.ndarray:
    """Mask [M] of the points in the spatial cluster of largest total weight.

    points [M, 3], weights [M]. Points are binned into cubes of side ``voxel`` and occupied cubes that touch
    (26-neighbourhood) form one cluster; scipy's connected-component labelling does the grouping.
    """
    if len(points) == 0:
        return np.zeros(0, bool)
    lo = points.min(axis=0)
    extent = points.max(axis=0) - lo
    # Coarsen the grid when the selection spans far more cells than clustering needs.
    cells = np.prod(np.floor(extent / voxel) + 1)
    if cells > _MAX_CELLS:
        voxel *= float((cells / _MAX_CELLS) ** (1.0 / 3.0))
    ijk = np.floor((points - lo) / voxel).astype(np.int64)
    shape = tuple(ijk.max(axis=0) + 1)
    grid = np.zeros(shape, bool)
    grid[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = True
    labels, n = ndimage.label(grid, structure=np.ones((3, 3, 3), bool))
    point_label = labels[ijk[:, 0], ijk[:, 1], ijk[:, 2]]
    mass = np.bincount(point_label, weights=weights, minlength=n + 1)
    mass[0] = -1.0
    return point_label == int(np.argmax(mass))


def robust_box(points: np.ndarray, weights: np.ndarray, trim: float = 0.01) -> np.ndarray:
    """[2, 3] box of ``points`` [M, 3] between the weighted ``trim`` and ``1 - trim`` quantiles per axis,
    so that a few stray Gaussians do not stretch it."""
    box = np.empty((2, 3), np.float64)
    w = np.maximum(weights.astype(np.float64), 1e-12)
    for a in range(3):
        order = np.argsort(points[:, a])
        cdf = np.cumsum(w[order]) / w.sum()
        box[0, a] = points[order[np.searchsorted(cdf, trim)], a]
        box[1, a] = points[order[min(np.searchsorted(cdf, 1.0 - trim), len(order) - 1)], a]
    return box


def axis_extents(quats: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """[N, 3] standard deviation of each Gaussian along the world axes: sqrt(diag(R S^2 R^T)) for unit
    quaternions ``quats`` [N, 4] (wxyz) and scales ``scales`` [N, 3] (metres, activated)."""
    import torch

    from saaf.splat.torch_ref import quat_to_rotmat

    r = quat_to_rotmat(torch.as_tensor(quats, dtype=torch.float64)).numpy()  # [N, 3, 3]
    return np.sqrt(np.einsum("nij,nj->ni", r * r, np.asarray(scales, np.float64) ** 2))


def default_voxel(means: np.ndarray) -> float:
    """Cluster voxel size for a scene: 1/100 of the robust diagonal of all Gaussian centres [N, 3]."""
    if len(means) == 0:
        return 1.0
    lo, hi = np.percentile(means, 2, axis=0), np.percentile(means, 98, axis=0)
    return max(float(np.linalg.norm(hi - lo)) / 100.0, 1e-6)


def locate(
    means: np.ndarray,
    features: np.ndarray,
    opacities: np.ndarray,
    q: np.ndarray,
    tau: float,
    voxel: float,
    min_opacity: float = 0.1,
    extents: np.ndarray | None = None,
    box_sigmas: float = 0.0,
) -> Selection:
    """Select the Gaussians that match ``q`` [d], keep the dominant cluster and return its box and centre.

    means [N, 3] world, features [N, d], opacities [N] activated. The centroid is the centre of the box of
    the Gaussians' centres: surface Gaussians cover the visible side of an object, so their mean is biased
    towards the cameras, while that box spans the object from its top to where it meets its support.
    With ``extents`` [N, 3] (:func:`axis_extents`) and ``box_sigmas`` k > 0 the box spans each Gaussian's
    centre +- k standard deviations: an object's outermost Gaussians sit inside its surface, so the box of
    their centres falls short (the suite's fast fits: ~0.73 of the true width; box IoU 0.50 at k = 0, 0.60
    / 0.70 / 0.61 at k = 1 / 2 / 2.5 on apples_mugs_s11 + small_s11, 25 objects, centroid error 0.5 cm).
    """
    idx, w = select_gaussians(features, opacities, q, tau, min_opacity)
    if len(idx) == 0:
        return Selection(idx, w, None, None)
    keep = dominant_cluster(means[idx], w, voxel)
    idx, w = idx[keep], w[keep]
    centres = robust_box(means[idx], w)
    box = centres
    if extents is not None and box_sigmas > 0:
        reach = box_sigmas * extents[idx]
        box = np.stack([robust_box(means[idx] - reach, w)[0], robust_box(means[idx] + reach, w)[1]])
    return Selection(idx, w, box, centres.mean(axis=0))


def locate_union(
    means: np.ndarray,
    features: np.ndarray,
    opacities: np.ndarray,
    codes: np.ndarray,
    tau: float,
    voxel: float,
    extents: np.ndarray | None = None,
    box_sigmas: float = 0.0,
) -> Selection:
    """:func:`locate` for each of ``codes`` [k, d] and their union: every selected Gaussian once, the box
    around all boxes (a query for a surface named alike on several planes, e.g. each wall). One code is
    exactly ``locate``."""
    sels = [
        locate(means, features, opacities, c, tau, voxel, extents=extents, box_sigmas=box_sigmas)
        for c in np.atleast_2d(codes)
    ]
    if len(sels) == 1:
        return sels[0]
    idx = np.concatenate([s.indices for s in sels])
    idx, first = np.unique(idx, return_index=True)
    w = np.concatenate([s.weights for s in sels])[first]
    boxes = [s.box for s in sels if s.box is not None]
    if not boxes:
        return Selection(idx.astype(np.int64), w, None, None)
    box = np.stack([np.min([b[0] for b in boxes], 0), np.max([b[1] for b in boxes], 0)])
    return Selection(idx.astype(np.int64), w, box, box.mean(axis=0))


# ---- boxes from geometry: a track's pixels back-projected with depth ------------------------------------
# Measured on the 30-object room (fast preset, 640x480, scene depth, offline tracks; 33 object queries) and
# on table-top scenes of other seeds (benchmarks/box_bench.py): the box of an object's own back-projected
# pixels reaches its visible surface, where the Gaussians' centres +- 2 std overshoot (room box IoU 0.39,
# table tops 0.59-0.71 with sides 1.15 x the true ones on average).
# Points are taken on every other pixel: the room's mean box IoU is the same at a stride of 1 and 2
# (0.808 / 0.807), at a quarter of the points.
GEOMETRY_STRIDE = 2
# Per-axis trim of the box of a track's points: 0.2 % a side (8 of the MAX_POINTS). The constants below were
# swept on the room and four table tops (seeds 11-14, fast preset, 24 views at 320x240; 77 object queries,
# the mean of the five scenes' box IoU; benchmarks/box_bench.py's answers): with the scene's depth, trim
# 0.2 / 0.5 / 1 % gave 0.947 / 0.938 / 0.913; with depth rendered from the splat 0.754 / 0.722 / 0.664.
GEOMETRY_TRIM = 0.002
# Multi-view consistency (a visual-hull test): a point is kept when it falls inside the track's mask in at
# least this share of the frames where the track is seen and the point is in view. A pixel of the mask
# that is not the object (background depth at its edge, a mask leaking onto a neighbour in some frames,
# depth rendered from a blurry splat that lands behind or below the object) lands outside the mask in
# the views that see it from elsewhere. Five scenes as above, share 0 (no test) / 0.5 / 0.7 / 0.8: scene
# depth 0.930 / 0.953 / 0.947 / 0.932; rendered depth 0.652 / 0.754 / 0.760 at 0.5 / 0.7 / 0.8 (the room
# alone without the test: 0.10); 0.7 serves both. Testing "in the mask or behind the frame's depth"
# instead keeps points hidden under the table (room, rendered depth: 0.39).
HULL_SHARE = 0.7
# Consistency is tested on at most this many of a track's points (seeded sample): projections cost
# points x frames.
MAX_POINTS = 4000
# The ring of pixels around a mask whose points may show the surface an object stands on (px).
RING_PX = 3
# The bottom of an object standing on a surface is hidden (a ball touches it at a point, a bowl's foot is
# under its rim): the box's bottom is lowered to the support height, the median height of the ring points
# within SUPPORT_BAND x the box's largest side below its bottom and as far around its footprint; at least
# SUPPORT_MIN_RING of them. Room, scene depth: the lowest visible point sat 0.3-1.9 cm above the surface
# (bowls 1.2-1.9 cm of 14-18 cm wide: 0.13 of the largest side; balls 0.9-1.7 cm of 7-10 cm: 0.17). Five
# scenes: 0.898 without, 0.947 with it (band 0.25 and 0.5 alike). Only on measured depth: rendered depth
# blurs the ring below the surface (0.754 without, 0.716 with), so track_boxes takes ``support``.
SUPPORT_BAND = 0.25
SUPPORT_MIN_RING = 20


def track_points(
    id_maps: Mapping[int, np.ndarray],
    cameras: Mapping[int, Any],
    depth_of: Callable[[int], np.ndarray | None],
    tracks: Iterable[int] | None = None,
    stride: int = GEOMETRY_STRIDE,
    ring_px: int = RING_PX,
    erode_px: int = 0,
) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray], dict[int, np.ndarray]]:
    """Back-project each track's pixels with depth, over every frame of ``id_maps`` {frame: [H, W] track
    ids} (``cameras`` {frame: Camera}, ``depth_of(frame)`` [H, W] z-depth in metres, 0 unknown, or None).

    Returns (points {track: [P, 3] world}, ring {track: [Q, 3] world points of the pixels within
    ``ring_px`` of its mask that are not its own}, views {frame: id map}, for :func:`consistent`). Only
    the ``tracks`` named (default: every id > 0) are kept; a frame without depth adds no points but still
    takes part in the consistency test. ``erode_px`` > 0 takes the points inside the mask eroded by that
    many pixels (full resolution), away from its edge: off by default, as the offline tracker's masks
    follow depth edges and the consistency test drops what leaks (room + four table tops, rendered depth:
    box IoU 0.754 / 0.749 / 0.720 at 0 / 1 / 2 px; the room with scene depth, before the test: 0.78 /
    0.74 / 0.72); masks from another segmenter may want it.
    """
    want = None if tracks is None else {int(t) for t in tracks}
    pts: dict[int, list[np.ndarray]] = {}
    ring: dict[int, list[np.ndarray]] = {}
    views: dict[int, np.ndarray] = {}
    for f in sorted(id_maps):
        m = np.asarray(id_maps[f])
        views[f] = m
        ms = m[::stride, ::stride]
        d = depth_of(f)
        if d is None:
            continue
        d = np.asarray(d, np.float32)
        world = cameras[f].unproject(d)[::stride, ::stride].astype(np.float32)
        ds = d[::stride, ::stride]
        known = ds > 0
        ids = [int(t) for t in np.unique(ms) if t > 0 and (want is None or int(t) in want)]
        for t in ids:
            own = ms == t
            around = ndimage.binary_dilation(own, iterations=max(1, round(ring_px / stride))) & ~own
            inner = own
            if erode_px > 0:
                full = m == t
                inner = ndimage.binary_erosion(full, iterations=erode_px)[::stride, ::stride]
            pts.setdefault(t, []).append(world[inner & known])
            ring.setdefault(t, []).append(world[around & known])
    out_p = {t: np.concatenate(v) for t, v in pts.items()}
    out_r = {t: np.concatenate(v) for t, v in ring.items()}
    return out_p, out_r, views


def consistent(
    points: np.ndarray,
    track: int,
    views: Mapping[int, np.ndarray],
    cameras: Mapping[int, Any],
    share: float = HULL_SHARE,
) -> np.ndarray:
    """[P] bool: the ``points`` [P, 3] that fall inside ``track``'s mask in at least ``share`` of the
    ``views`` {frame: [H, W] id map} where the track is seen and the point projects
    into the image (a visual-hull test, no depth needed). A point no such view sees is kept."""
    seen = np.zeros(len(points), np.int32)
    inside = np.zeros(len(points), np.int32)
    p = np.asarray(points, np.float64)
    for f, m in views.items():
        if not (m == track).any():
            continue
        uv, z = cameras[f].project(p)
        h, w = m.shape
        with np.errstate(invalid="ignore"):
            u = np.floor(uv[:, 0])
            v = np.floor(uv[:, 1])
        vis = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        k = np.flatnonzero(vis)
        seen[k] += 1
        inside[k] += m[v[k].astype(np.int64), u[k].astype(np.int64)] == track
    return (seen == 0) | (inside >= share * seen)


def support_height(box: np.ndarray, ring: np.ndarray, band: float = SUPPORT_BAND) -> float | None:
    """Height (world z) of the surface under ``box`` [2, 3]: the median z of the ``ring`` points [Q, 3]
    within ``band`` x the box's largest side below its bottom (and 2 % of it above) and as far around
    its footprint; None with fewer than SUPPORT_MIN_RING such points (nothing under it)."""
    lo, hi = np.asarray(box[0], np.float64), np.asarray(box[1], np.float64)
    reach = band * float(np.max(hi - lo))
    if len(ring) == 0 or reach <= 0:
        return None
    near = (
        np.all(ring[:, :2] >= lo[:2] - reach, axis=1)
        & np.all(ring[:, :2] <= hi[:2] + reach, axis=1)
        & (ring[:, 2] >= lo[2] - reach)
        & (ring[:, 2] <= lo[2] + 0.08 * reach)
    )
    if int(near.sum()) < SUPPORT_MIN_RING:
        return None
    return float(np.median(ring[near, 2]))


def geometry_box(
    points: np.ndarray,
    ring: np.ndarray | None = None,
    keep: np.ndarray | None = None,
    trim: float = GEOMETRY_TRIM,
) -> np.ndarray | None:
    """[2, 3] box of a track's back-projected ``points`` [P, 3] (those of ``keep`` [P] bool when given and
    not empty), trimmed by ``trim`` a side per axis, its bottom lowered to the support the ``ring`` points
    show (:func:`support_height`); None without points."""
    if keep is not None and keep.any():
        points = points[keep]
    if len(points) == 0:
        return None
    box = robust_box(points, np.ones(len(points), np.float32), trim)
    if ring is not None:
        z = support_height(box, ring)
        if z is not None and z < box[0, 2]:
            box[0, 2] = z
    return box


def track_boxes(
    id_maps: Mapping[int, np.ndarray],
    cameras: Mapping[int, Any],
    depth_of: Callable[[int], np.ndarray | None],
    tracks: Iterable[int] | None = None,
    voxel: float | None = None,
    support: bool = True,
    seed: int = 0,
) -> dict[int, np.ndarray]:
    """{track: [2, 3] world box} from the tracks' pixels back-projected with depth (:func:`track_points`),
    the points that the other views contradict dropped (:func:`consistent`, on a seeded sample of at most
    MAX_POINTS), with ``voxel`` only their dominant spatial cluster kept (:func:`dominant_cluster`, as
    for the Gaussians: a small object's few pixels leave strays that the trim does not reach; the room's
    lime, 4 cm, boxed 73 x 161 x 17 cm without it, 3 x 4 x 4 cm with it; five scenes 0.937 -> 0.947),
    boxed with a trim and, with ``support`` (measured depth), the bottom taken to the support
    (:func:`geometry_box`). Computed once when a query model loads; a query then reads its target's
    box."""
    pts, ring, views = track_points(id_maps, cameras, depth_of, tracks)
    rng = np.random.default_rng(seed)
    out: dict[int, np.ndarray] = {}
    for t, p in pts.items():
        if len(p) > MAX_POINTS:
            p = p[np.sort(rng.choice(len(p), MAX_POINTS, replace=False))]
        keep = consistent(p, t, views, cameras)
        if voxel is not None and keep.any():
            keep[keep] = dominant_cluster(p[keep], np.ones(int(keep.sum())), voxel)
        box = geometry_box(p, ring[t] if support else None, keep)
        if box is not None:
            out[t] = box
    return out


# ---- spatial relations between located instances (clarification that names where things are) ----------
# A support's Gaussians are looked for in a band this far below / above an object's lowest point, and this
# far around its footprint (the surface right under an object is hidden by it; its surroundings are not).
SUPPORT_BELOW = 0.08
SUPPORT_ABOVE = 0.03
SUPPORT_MARGIN = 0.05
# Fewer Gaussians than this in the band is no support.
SUPPORT_MIN_POINTS = 5


def box_volume(box: np.ndarray) -> float:
    """Volume of a [2, 3] min / max box (0 for a degenerate one)."""
    return float(np.prod(np.maximum(np.asarray(box[1]) - np.asarray(box[0]), 0.0)))


def support_of(box: np.ndarray, surfaces: dict[int, np.ndarray]) -> int | None:
    """The surface an object with ``box`` [2, 3] stands on: of ``surfaces`` {id: Gaussian centres [M, 3]},
    the one with the most centres in the band just below the box's bottom, within its footprint widened by
    SUPPORT_MARGIN; None when no surface has SUPPORT_MIN_POINTS there. A shelf's lower board is found even
    though its posts reach above the object, which a comparison of box tops would get wrong."""
    lo, hi = np.asarray(box[0], np.float64), np.asarray(box[1], np.float64)
    best, best_n = None, SUPPORT_MIN_POINTS - 1
    for sid, pts in surfaces.items():
        if len(pts) == 0:
            continue
        inside = (
            np.all(pts[:, :2] >= lo[:2] - SUPPORT_MARGIN, axis=1)
            & np.all(pts[:, :2] <= hi[:2] + SUPPORT_MARGIN, axis=1)
            & (pts[:, 2] >= lo[2] - SUPPORT_BELOW)
            & (pts[:, 2] <= lo[2] + SUPPORT_ABOVE)
        )
        n = int(inside.sum())
        if n > best_n:
            best, best_n = int(sid), n
    return best


def to_camera(w2c: np.ndarray, points: np.ndarray) -> np.ndarray:
    """World points [N, 3] in a camera's OpenCV frame (x right, y down, z forward): [N, 3]."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    return p @ np.asarray(w2c)[:3, :3].T + np.asarray(w2c)[:3, 3]


def nearest_other(centre: np.ndarray, others: dict[int, np.ndarray]) -> tuple[int | None, float]:
    """The id in ``others`` {id: centre [3]} nearest to ``centre`` [3] and its distance (None, inf: none)."""
    best, dist = None, float("inf")
    for oid, c in others.items():
        d = float(np.linalg.norm(np.asarray(c) - np.asarray(centre)))
        if d < dist:
            best, dist = int(oid), d
    return best, dist
