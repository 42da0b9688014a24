"""From a query code to a 3D answer: select Gaussians by cosine, keep the dominant spatial cluster, box it."""

from __future__ import annotations

from dataclasses import dataclass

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
