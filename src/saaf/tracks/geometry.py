"""Camera and point geometry the tracking loop and the surface finder share: frames ordered by camera
proximity, tracks' fused world points, and the flat-patch test."""

from __future__ import annotations

import numpy as np

from saaf.tracks.base import FrameData
from saaf.tracks.offline import fit_plane


def camera_order(frames: FrameData, indices: list[int]) -> list[int]:
    """Greedy nearest-neighbour chain over camera centres and viewing directions, from ``indices[0]``.

    Distance: ``|c_i - c_j| / s + (1 - d_i . d_j)`` with s the median camera distance to the cameras'
    centroid, so position and direction weigh alike whatever the scene's scale.
    """
    if not indices:
        return []
    cams = [frames.camera(i) for i in indices]
    centres = np.array([c.center for c in cams])
    dirs = np.array([c.c2w[:3, 2] for c in cams])
    scale = camera_scale(frames, indices)
    dist = np.linalg.norm(centres[:, None] - centres[None], axis=-1) / scale + (1.0 - dirs @ dirs.T)
    order = [0]
    left = set(range(1, len(indices)))
    while left:
        cur = order[-1]
        nxt = min(left, key=lambda j: (dist[cur, j], j))
        order.append(nxt)
        left.remove(nxt)
    return [indices[k] for k in order]


def camera_scale(frames: FrameData, indices: list[int]) -> float:
    """Median distance of the cameras of ``indices`` to their centroid (the unit of ``_view_distance``)."""
    centres = np.array([frames.camera(i).center for i in indices])
    return max(float(np.median(np.linalg.norm(centres - centres.mean(0), axis=1))), 1e-9)


def view_distance(frames: FrameData, a: int, b: int, scale: float) -> float:
    ca, cb = frames.camera(a), frames.camera(b)
    return float(np.linalg.norm(ca.center - cb.center) / scale + 1.0 - ca.c2w[:3, 2] @ cb.c2w[:3, 2])


def track_points(
    maps: dict[int, np.ndarray], frames: FrameData
) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray], list[float]] | None:
    """World points [N, 3] and their depths [N] per track, fused over all frames on a grid of every
    other pixel, and each frame's median depth; None when a frame has no depth.

    A track may have no pixel on that grid (a one-pixel SAM2 mask): it then has no entry.
    """
    pts: dict[int, list[np.ndarray]] = {}
    zs: dict[int, list[np.ndarray]] = {}
    depths = []
    for f, m in maps.items():
        d = frames.depth(f)
        if d is None:
            return None
        depths.append(float(np.median(d[d > 0])) if (d > 0).any() else 0.0)
        world = frames.camera(f).unproject(d)
        sel = (m > 0) & (d > 0)
        sel[1::2] = False  # every other row and column is plenty for occupancy and plane tests
        sel[:, 1::2] = False
        ids = m[sel]
        w_sel, z_sel = world[sel], d[sel]
        for t in np.unique(ids):
            on = ids == t
            pts.setdefault(int(t), []).append(w_sel[on])
            zs.setdefault(int(t), []).append(z_sel[on])
    return (
        {t: np.concatenate(p) for t, p in pts.items()},
        {t: np.concatenate(z) for t, z in zs.items()},
        depths,
    )


# Depth noise grows with distance: flatness is judged at 1 % of each point's depth.
FLAT_TOL = 0.01


def plane_of(points: np.ndarray, tol: np.ndarray) -> tuple[np.ndarray, float] | None:
    """(normal, offset) when [N, 3] points form a large flat patch (floor, wall, table top: seen
    piecewise from different views they must still become one track), else None. ``tol`` [N] is the
    flatness tolerance per point."""
    if len(points) < 50:
        return None
    n, d, on_plane, spread = fit_plane(points, tol)
    # Robust to a few stray pixels (a track's mask leaking over an edge): most points must be on it.
    if on_plane < 0.8 or spread < 3 * np.median(tol):
        return None
    return n, d
