"""Background surfaces from geometry alone (never ground truth): tracks whose fused points lie on one
plane (table top, floor, walls) or beneath one (a table's legs) are marked ``kind: "background"``
(``mark_background``), regrouped one track per plane, and objects get back the pixels their surface took
in the frames they are missing from (``reclaim_hidden``)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from saaf.tracks.base import FrameData
from saaf.tracks.config import TracksConfig
from saaf.tracks.geometry import FLAT_TOL, camera_scale, track_points, view_distance
from saaf.tracks.offline import fit_plane
from saaf.tracks.trackset import renumber, track_areas


def _surface_planes(points: np.ndarray, tol: np.ndarray, planar: float) -> list[tuple[np.ndarray, float]]:
    """The planes (normal, offset) of a surface track: one holding ``planar`` of its points, or two
    (a track that went round a room's corner: two walls, wall and floor) holding that much together,
    each at least a tenth; [] when the points are not that flat."""
    n, d, on_plane, _ = fit_plane(points, tol)
    if on_plane >= planar:
        return [(n, d)]
    off = np.abs(points @ n + d) >= tol
    if on_plane < 0.1 or off.sum() < 0.1 * len(points):
        return []
    n2, d2, on2, _ = fit_plane(points[off], tol[off], rounds=3)
    if on2 * off.mean() < 0.1 or on_plane + on2 * off.mean() < planar:
        return []
    return [(n, d), (n2, d2)]


def _under_a_surface(
    points: np.ndarray,
    tol: np.ndarray,
    surfaces: dict[int, list[tuple[np.ndarray, float]]],
    surface_points: dict[int, np.ndarray],
    centres: dict[int, np.ndarray],
    frac: float,
    surface_tol: dict[int, np.ndarray],
    up: np.ndarray | None,
) -> int | None:
    """The surface (its track id) ``frac`` of [N, 3] points lie beneath: on the far side of its plane
    from the cameras and inside its extent (a table's legs, under its top); None when there is none. No
    camera can see an object standing on that surface there, and what holds a surface up is part of the
    background. ``centres``: per surface, the centres of the cameras that see it; ``surface_tol``: each
    surface point's flatness tolerance; ``up``: the cameras' mean up
    direction (None: not known)."""
    for s, planes in surfaces.items():
        for n, d in planes:
            # The side of the cameras that see this surface: in a room most cameras are below a table
            # top (those looking at the floor and the shelf), and taking all of them put everything
            # standing on the table "beneath" it (the 30-object room, seed 0: 8 objects lost).
            side = np.sign(np.median(centres[s] @ n + d))
            # Only a surface the cameras look down on (its normal along the cameras' up): beyond a
            # counter's front face, seen head-on, stand the objects on its top (the 30-object room).
            if side == 0 or (up is not None and abs(float(n @ up)) < np.cos(np.deg2rad(30.0))):
                continue
            below = side * (points @ n + d) < -tol
            if below.mean() < frac:
                continue
            # The surface's extent in its plane: its own points on that plane (not what its track took
            # in elsewhere: a table's track reaching the floor had floor objects "beneath" it), each
            # point beneath one of them within 5 % of the extent's size, so that the rim is inside.
            u = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
            u /= np.linalg.norm(u)
            axes = np.stack([u, np.cross(n, u)], 1)  # [3, 2]
            sp = surface_points[s]
            on = sp[np.abs(sp @ n + d) < surface_tol[s]]
            if len(on) < 10:
                continue
            q_s = on @ axes
            lo, hi = np.percentile(q_s, [1, 99], axis=0)
            radius = 0.05 * float(np.linalg.norm(hi - lo))
            dist, _ = cKDTree(q_s).query(points @ axes, distance_upper_bound=max(radius, 1e-9))
            inside = np.isfinite(dist)
            if np.mean(below & inside) >= frac:
                return s
    return None


def _span(m: np.ndarray, t: int) -> float:
    """The larger of the height and width fractions of the frame that track ``t``'s mask in the id map
    ``m`` spans (0 when it is not there)."""
    rows = np.flatnonzero((m == t).any(1))
    if not len(rows):
        return 0.0
    cols = np.flatnonzero((m == t).any(0))
    h, w = m.shape
    return max((rows[-1] - rows[0] + 1) / h, (cols[-1] - cols[0] + 1) / w)


def mark_background(
    maps: dict[int, np.ndarray], frames: FrameData, order: list[int], cfg: TracksConfig
) -> tuple[dict[int, np.ndarray], dict[int, str], dict[str, int]]:
    """Find the background surfaces among the tracks of ``maps`` (see ``TracksConfig.background``).

    Returns the maps (renumbered when a track lying on a surface joined it), {track id: kind} and
    counts. Reads depth and cameras only, never ground truth.
    """
    sampled = track_points(maps, frames)
    if sampled is None or not cfg.background:
        return maps, {}, {"surfaces": 0, "joined_surface": 0, "background": 0}
    pts, zs, _ = sampled
    h, w = next(iter(maps.values())).shape
    areas = track_areas(maps)
    border: dict[int, int] = {}
    for m in maps.values():
        for t in np.unique(np.concatenate([m[0], m[-1], m[:, 0], m[:, -1]])):
            border[int(t)] = border.get(int(t), 0) + 1
    surfaces: dict[int, list[tuple[np.ndarray, float]]] = {}
    for t, a in areas.items():
        if t not in pts or len(pts[t]) < 50:
            continue
        best = max(a, key=lambda f: (a[f], -f))
        if border.get(t, 0) < cfg.surface_border * len(a) or _span(maps[best], t) < cfg.surface_span:
            continue
        # A surface spans much of most views that see it; a flat object (a book on the floor) only of
        # the close-ups it fills (TracksConfig.surface_span_frames).
        wide = sum(_span(maps[f], t) >= cfg.surface_span for f in a)
        if wide < cfg.surface_span_frames * len(a):
            continue
        planes = _surface_planes(pts[t], FLAT_TOL * zs[t], cfg.surface_planar)
        if planes:
            surfaces[t] = planes
    kinds = {t: "background" for t in surfaces}
    under: dict[int, int] = {}  # background track -> the surface it lies beneath
    centres = {s: np.array([frames.camera(f).center for f in areas[s]]) for s in surfaces}
    surface_tol = {s: FLAT_TOL * zs[s] for s in surfaces}
    # OpenCV axes: a camera's up is minus its y axis; the cameras' mean up is the scene's up when they
    # are held upright (a capture walked through a room), and says nothing when they point every way.
    ups = np.array([-frames.camera(f).c2w[:3, 1] for f in maps])
    mean_up = ups.mean(0)
    up = mean_up / np.linalg.norm(mean_up) if np.linalg.norm(mean_up) > 0.5 else None
    target: dict[int, int] = {}
    for t in areas:
        if t in surfaces or t not in pts or not surfaces:
            continue
        tol = FLAT_TOL * zs[t]
        on = {s: np.any([np.abs(pts[t] @ n + d) < tol for n, d in ps], 0) for s, ps in surfaces.items()}
        s_best = max(on, key=lambda s: (on[s].mean(), -s))
        if on[s_best].mean() >= cfg.surface_planar:
            target[t] = s_best  # a piece of that surface tracked apart (a strip of floor between objects)
        elif np.mean(np.any(np.stack(list(on.values())), 0)) >= cfg.surface_planar:
            kinds[t] = "background"  # on several surfaces at once: a room corner, a table edge on the floor
        elif (
            below := _under_a_surface(
                pts[t], tol, surfaces, pts, centres, cfg.surface_planar, surface_tol, up
            )
        ) is not None:
            kinds[t] = "background"  # beneath a surface the cameras look down on: the table's legs
            under[t] = below
    planes_found = 0
    if target or (cfg.per_surface and surfaces):
        lut = np.arange(max(areas) + 1, dtype=np.int32)
        for t, s in target.items():
            lut[t] = s
        maps = {f: lut[m] for f, m in maps.items()}
        if cfg.per_surface and surfaces:
            maps, kinds, planes_found = _one_track_per_plane(maps, kinds, frames, surfaces, pts, zs, under)
        areas = track_areas(maps)
        maps, new_ids = renumber(maps, areas, list(areas), order)
        kinds = {new_ids[t]: k for t, k in kinds.items() if t in new_ids}
    stats = {
        "surfaces": len(surfaces),
        "surface_planes": planes_found,
        "joined_surface": len(target),
        "background": sum(1 for k in kinds.values() if k == "background"),
    }
    return maps, kinds, stats


def reclaim_hidden(
    maps: dict[int, np.ndarray], frames: FrameData, kinds: dict[int, str], cfg: TracksConfig
) -> tuple[dict[int, np.ndarray], dict[str, int]]:
    """Give each object track its pixels back in the frames it is missing from (see ``TracksConfig.reclaim``).

    The loop is greedy in camera order: an object first seen touching another (a tennis ball against a
    loaf) is covered by the other's proposal, and a track of its own starts only in a later view where a
    proposal cuts it apart; the frames tracked before stay the other's. Measured on the suite's clutter15
    seed 11: the ball sat whole in the loaf's track in 8 of its 20 train frames (0.64 of its pixels in its
    own track, held-out IoU 0.25); kitchen_clutter_styled seed 11: a green apple, 0.19 of it in the loaf's
    track. Propagation in the loop cannot fix it: a propagated track that a proposal covers is absorbed.

    Here, for every object track B, the frames it is missing from are visited nearest first (to the frames
    that show it); B is reprojected into each (``OfflinePropagator``: depth and the occlusion test) from
    the ``num_sources`` nearest frames that show it by then, reclaimed ones included, so that B's surface
    reaches views far from where it was cut apart step by step, as in the loop. The pixels a majority of
    those sources put on B go to B, from each other track A only when they are at most ``absorb_frac`` of
    A's pixels in that frame (B was a part of A's mask; where B's surface is most of A, the two are one
    thing there, left to the merge), and only when B gets at least ``min_area`` of the image. Geometry
    only, never ground truth; needs depth. Returns new maps (ids unchanged) and counts.
    """
    from saaf.tracks.offline import OfflinePropagator

    stats = {"reclaimed": 0, "reclaimed_px": 0}
    if not maps:
        return maps, stats
    propagator = OfflinePropagator(frames, cfg.offline_propagation)
    out = {f: m.copy() for f, m in maps.items()}
    areas = track_areas(out)
    scale = camera_scale(frames, list(out))
    h, w = next(iter(out.values())).shape
    min_px = cfg.min_area * h * w
    for t in sorted(t for t in areas if kinds.get(t, "object") == "object"):
        shown = set(areas[t])

        def gap(f: int, shown: set[int] = shown) -> float:
            return min(view_distance(frames, s, f, scale) for s in shown)

        for f in sorted((f for f in out if f not in shown), key=lambda f: (gap(f), f)):
            near = sorted(shown, key=lambda s: (view_distance(frames, s, f, scale), s))[: cfg.num_sources]
            # Each source apart, then a majority of them: the union of all sources bled onto the loaf at
            # the contact (clutter15 seed 11: 0.865 of the pixels it gave the ball were the ball's, a
            # majority 1.0, coverage 0.96 / 0.90).
            votes = np.zeros((h, w), np.int32)
            for s in near:
                votes += propagator.propagate({s: {t: out[s] == t}}, f).get(t, False)
            got = votes > len(near) / 2
            if not got.any():
                continue
            m = out[f]
            owners, counts = np.unique(m[got], return_counts=True)
            area = dict(zip(*np.unique(m, return_counts=True), strict=True))
            ok = [a for a, n in zip(owners, counts, strict=True) if a == 0 or n <= cfg.absorb_frac * area[a]]
            take = got & np.isin(m, ok)
            if take.sum() >= min_px:
                m[take] = t
                shown.add(f)
                stats["reclaimed"] += 1
                stats["reclaimed_px"] += int(take.sum())
    return out, stats


def _plane_clusters(
    surfaces: dict[int, list[tuple[np.ndarray, float]]],
    pts: dict[int, np.ndarray],
    zs: dict[int, np.ndarray],
    max_deg: float = 10.0,
) -> tuple[list[tuple[np.ndarray, float]], dict[int, int]]:
    """The distinct planes of the surface tracks: planes of different tracks (or of one track's two)
    that are coplanar (normals within ``max_deg``, and each one's points within the flatness tolerance
    of the other's plane in the median) are one; each is refitted on all their points. Returns the
    planes and {surface track: index of its largest plane}."""
    items = []  # (surface track, normal, offset, its points on that plane, their tolerances)
    for s, planes in surfaces.items():
        tol = FLAT_TOL * zs[s]
        for n, d in planes:
            on = np.abs(pts[s] @ n + d) < tol
            if on.sum() >= 3:
                items.append((s, n, d, pts[s][on], tol[on]))
    parent = list(range(len(items)))

    def root(i: int) -> int:
        while parent[i] != i:
            i = parent[i]
        return i

    cos_tol = np.cos(np.deg2rad(max_deg))
    for i, (_, ni, di, pi, ti) in enumerate(items):
        for j in range(i + 1, len(items)):
            _, nj, dj, pj, tj = items[j]
            if (
                abs(ni @ nj) > cos_tol
                and np.median(np.abs(pi @ nj + dj) / ti) < 1.0
                and np.median(np.abs(pj @ ni + di) / tj) < 1.0
            ):
                parent[root(j)] = root(i)
    roots = sorted({root(i) for i in range(len(items))})
    planes = []
    for r in roots:
        members = [k for k in range(len(items)) if root(k) == r]
        p = np.concatenate([items[k][3] for k in members])
        t = np.concatenate([items[k][4] for k in members])
        n, d, _, _ = fit_plane(p, t)
        planes.append((n, d))
    largest: dict[int, int] = {}
    for s in surfaces:
        mine = [k for k in range(len(items)) if items[k][0] == s]
        if mine:
            k = max(mine, key=lambda k: len(items[k][3]))
            largest[s] = roots.index(root(k))
    return planes, largest


def _one_track_per_plane(
    maps: dict[int, np.ndarray],
    kinds: dict[int, str],
    frames: FrameData,
    surfaces: dict[int, list[tuple[np.ndarray, float]]],
    pts: dict[int, np.ndarray],
    zs: dict[int, np.ndarray],
    under: dict[int, int],
) -> tuple[dict[int, np.ndarray], dict[int, str], int]:
    """Regroup the pixels of the background tracks into one track per surface plane (table top, floor,
    each wall). Returns new maps, kinds and the number of planes.

    Tracking follows the proposals, and a proposal at a room's corner or a far, grazing strip of floor
    often spans two surfaces, or a surface is picked up again in a later view as a new track: measured
    on the suite's instance-background scenes, a floor in two or three tracks, each also holding a
    third of a wall. Geometry decides instead: every background pixel goes to the nearest distinct plane
    of the surface tracks (``_plane_clusters``) whose flatness tolerance it is within (1 % of its depth);
    a pixel on none of them (a table's edge face, a leg) goes to the plane most of its own track's
    pixels went to, or, for a track with none on a plane, the plane of the surface it lies beneath.
    A background track with neither keeps its own id. Object tracks are never touched.
    """
    planes, largest = _plane_clusters(surfaces, pts, zs)
    bg = np.array(sorted(t for t, k in kinds.items() if k == "background"), np.int32)
    if not planes or not bg.size:
        return maps, kinds, 0
    normals = np.stack([n for n, _ in planes])  # [C, 3]
    offsets = np.array([d for _, d in planes])

    def nearest(f: int, sel: np.ndarray) -> np.ndarray:
        """Index of the plane each selected pixel of frame ``f`` lies on, -1 where none."""
        depth = frames.require_depth(f)
        world = frames.camera(f).unproject(depth)[sel]
        z = depth[sel]
        r = np.abs(world @ normals.T + offsets) / np.maximum(FLAT_TOL * z, 1e-9)[:, None]
        best = np.argmin(r, 1)
        best[(r[np.arange(len(r)), best] >= 1.0) | (z <= 0)] = -1
        return best

    votes = {int(t): np.zeros(len(planes), np.int64) for t in bg}
    on_plane: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for f, m in maps.items():
        sel = np.isin(m, bg)
        best = nearest(f, sel)
        on_plane[f] = (sel, best)
        ids = m[sel]
        for t in np.unique(ids):
            b = best[ids == t]
            votes[int(t)] += np.bincount(b[b >= 0], minlength=len(planes))
    fallback: dict[int, int] = {}
    for t in bg:
        t = int(t)
        if votes[t].sum():
            fallback[t] = int(np.argmax(votes[t]))
        elif t in under and under[t] in largest:
            fallback[t] = largest[under[t]]
    base = max(int(m.max()) for m in maps.values()) + 1
    out = {}
    for f, m in maps.items():
        sel, best = on_plane[f]
        ids = m[sel]
        fb = np.array([fallback.get(int(t), -1) for t in ids], np.int64) if ids.size else ids
        plane = np.where(best >= 0, best, fb)
        new = m.copy()
        new[sel] = np.where(plane >= 0, base + plane, ids)
        out[f] = new
    new_kinds = {t: k for t, k in kinds.items() if k != "background"}
    present = set(np.unique(np.concatenate([np.unique(m) for m in out.values()])).tolist())
    for t in present:
        if t >= base or t in kinds and kinds[t] == "background":
            new_kinds[int(t)] = "background"
    return out, new_kinds, len(planes)
