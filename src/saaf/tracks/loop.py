"""The paper's multi-object tracking loop.

Loop (SaaF §III-A, with camera-aware propagation): order the train frames by camera proximity; segment
the first frame into tracks; for every next frame propagate the tracks from the nearest frames already
tracked, segment the frame, replace each propagated mask by the proposal that overlaps it well (masks
would otherwise degrade), and start a new track for each proposal whose IoU with every propagated track is
below ``new_track_iou``. At the end, tracks that cover the same 3-D region are merged, tracks seen in too
few frames or too small are dropped, and ids are renumbered 1..T in order of first appearance. With depth,
background surfaces (table top, floor, walls, what holds the table up) are then found from geometry alone
and marked ``kind: "background"`` (``mark_background``); every other track is an object.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import ndimage
from tqdm import tqdm

from saaf.arrays import box_iou
from saaf.errors import SaafError
from saaf.tracks.base import FrameData, Masks, Propagator, Segmenter
from saaf.tracks.config import TracksConfig
from saaf.tracks.geometry import FLAT_TOL, camera_scale, plane_of, track_points, view_distance
from saaf.tracks.trackset import renumber, track_areas


@dataclass
class FrameEvents:
    """What one frame says about pairs of tracks, for the end-of-loop merge.

    contained: (small, big) pairs where the small track lay inside the proposal that refined the big one
        (a handle split from its mug in an earlier view, a piece of floor).
    refined: tracks refined by proposals of their own in this frame (seen apart: evidence against
        merging any two of them).
    """

    contained: list[tuple[int, int]] = field(default_factory=list)
    refined: set[int] = field(default_factory=set)


def associate(
    propagated: Masks,
    proposals: list[np.ndarray],
    next_id: int,
    cfg: TracksConfig,
    off_surface: Callable[[int, int], bool] | None = None,
    behind: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
) -> tuple[np.ndarray | None, int, dict[str, int], FrameEvents]:
    """One frame of the loop: combine propagated tracks and new proposals into an id map.

    ``off_surface(k, r)``: whether proposal ``k`` stands off the plane of proposal ``r`` when ``r`` is
    a flat surface (geometry; ``track_frames`` gives it from depth), or None: sizes alone decide.
    ``behind(proposal, track)``: the pixels of a proposal that takes over a propagated track that lie
    past a depth step behind the track (``_behind``), which the track does not take, or None.
    Returns the [H, W] int32 id map (None when there is nothing in either), the next free track id,
    counts of what happened (refined, absorbed, new, ignored proposals) and the frame's merge evidence.
    """
    stats = {"refined": 0, "absorbed": 0, "split": 0, "new": 0, "ignored": 0}
    events = FrameEvents()
    shape = next(iter(propagated.values())).shape if propagated else proposals[0].shape if proposals else None
    if shape is None:
        return None, next_id, stats, events
    tids = list(propagated)
    P = np.stack([p.reshape(-1) for p in proposals]).astype(np.float32) if proposals else None
    T = np.stack([propagated[t].reshape(-1) for t in tids]).astype(np.float32) if tids else None
    assigned: dict[int, list[int]] = {}
    refining: dict[int, list[int]] = {}  # track -> the proposals that refined it (IoU >= refine_iou)
    absorbed: set[int] = set()
    new: list[int] = []
    if P is not None:
        a_p = P.sum(1)
        if T is not None:
            a_t = T.sum(1)
            inter = P @ T.T  # [num proposals, num tracks]
            iou = inter / np.maximum(a_p[:, None] + a_t[None] - inter, 1.0)
        for k in np.argsort(-a_p, kind="stable"):
            if T is None:
                new.append(int(k))
                continue
            b = int(np.argmax(iou[k]))
            c = int(np.argmax(inter[k]))
            if iou[k, b] >= cfg.refine_iou:
                assigned.setdefault(b, []).append(int(k))
                refining.setdefault(b, []).append(int(k))
                stats["refined"] += 1
            elif inter[k, c] >= cfg.absorb_frac * a_p[k]:
                assigned.setdefault(c, []).append(int(k))
                absorbed.add(int(k))
                stats["absorbed"] += 1
            elif inter[k, c] >= 0.8 * a_t[c]:
                # The track lies inside the proposal: the object came into view further.
                assigned.setdefault(c, []).append(int(k))
                stats["refined"] += 1
            elif iou[k, b] < cfg.new_track_iou:
                new.append(int(k))
            else:
                stats["ignored"] += 1
    if cfg.split_frac > 0 and P is not None:
        # A proposal lying inside a track that another proposal of this frame already refines is a
        # second thing when it is large: two touching objects that one proposal covered in the first
        # view they were seen in (a loaf and the apple against it) stayed one track for all 21 frames,
        # every later proposal of the apple absorbed into the loaf's track. A small one stays a
        # fragment (a mug's handle cut off at the crease), unless the refining proposal is a flat
        # surface and it stands off that surface's plane: an object the surface's track took in where
        # one proposal held both (the 30-object room, seed 0: a black mug inside the counter's track in
        # every frame, its own proposals absorbed, a tenth of the counter's). A piece of the surface
        # lies on its plane and still joins.
        min_px = cfg.min_area * shape[0] * shape[1]
        for j, ks in assigned.items():
            refs = refining.get(j, [])
            ref_area = float(sum(a_p[k] for k in refs))
            if not ref_area:
                continue

            def apart(k: int, refs: list[int] = refs, ref_area: float = ref_area) -> bool:
                if a_p[k] < min_px:
                    return False
                if a_p[k] >= cfg.split_frac * ref_area:
                    return True
                return off_surface is not None and any(off_surface(k, r) for r in refs)

            for k in [k for k in ks if k in absorbed and apart(k)]:
                ks.remove(k)
                new.append(k)
                stats["absorbed"] -= 1
                stats["split"] += 1
    # Refined tracks take their proposals; tracks without a proposal keep their propagated masks on top
    # (an under-segmented proposal must not swallow them); new tracks only take unclaimed pixels.
    id_map = np.zeros(shape, np.int32)
    for j, ks in assigned.items():
        for k in ks:
            m = proposals[k]
            if behind is not None and k not in absorbed:
                # A proposal that holds the track and the surface behind it (a ball and the shelf's
                # back panel) would move the track onto that surface, frame after frame, until the
                # object's own proposals start a second track: the track takes what is not behind.
                m = m & ~behind(m, propagated[tids[j]])
            id_map[m] = tids[j]
    for j, t in enumerate(tids):
        if j not in assigned:
            id_map[propagated[t]] = t
    for k in new:
        free = proposals[k] & (id_map == 0)
        if free.any():
            id_map[free] = next_id
            next_id += 1
            stats["new"] += 1
    for j, ks in assigned.items():
        events.refined.add(tids[j])
        for k in ks:
            for c in range(len(tids)):
                if c != j and inter[k, c] >= 0.8 * a_t[c] and a_t[c] < 0.5 * a_p[k]:
                    events.contained.append((tids[c], tids[j]))
    return id_map, next_id, stats, events


def track_frames(
    order: list[int],
    frames: FrameData,
    segmenter: Segmenter,
    propagator: Propagator,
    cfg: TracksConfig,
    progress: bool = True,
) -> tuple[dict[int, np.ndarray], dict[str, Any]]:
    """Run the loop over ``order``; returns raw id maps {frame: [H, W] int32} and a summary."""
    if not order:
        raise SaafError("track", "no train frames to track (the scene has no views left after the split)")
    propagator.start(order)
    scale = camera_scale(frames, order)
    maps: dict[int, np.ndarray] = {}
    no_proposals: list[int] = []
    totals = {"refined": 0, "absorbed": 0, "split": 0, "new": 0, "ignored": 0}
    events: list[FrameEvents] = []
    next_id = 1
    for f in tqdm(order, desc=f"track ({segmenter.name})", unit="frame", disable=not progress):
        proposals = segmenter.propose(frames.image(f), frames.depth(f), frames.camera(f))
        if not proposals:
            no_proposals.append(f)
            tqdm.write(f"track: frame {f} ({frames.scene.frames[f].name}): no proposals (empty frame?)")
        done = sorted(maps, key=lambda s: (view_distance(frames, s, f, scale), s))[: cfg.num_sources]
        sources = {s: {int(t): maps[s] == t for t in np.unique(maps[s]) if t > 0} for s in done}
        propagated = propagator.propagate(sources, f) if done else {}
        off = _off_surface(proposals, frames.depth(f), frames.camera(f))
        depth = frames.depth(f)
        behind = None if depth is None else (lambda m, t, depth=depth: _behind(m, t, depth))
        id_map, next_id, stats, ev = associate(propagated, proposals, next_id, cfg, off, behind)
        events.append(ev)
        for k in totals:
            totals[k] += stats[k]
        h, w = frames.camera(f).height, frames.camera(f).width
        maps[f] = id_map if id_map is not None else np.zeros((h, w), np.int32)
    if len(no_proposals) == len(order):
        raise SaafError(
            "track", f"the {segmenter.name} segmenter found no object in any of the {len(order)} frames"
        )
    absorbed = _merge_contained(maps, events)
    return maps, {"no_proposals": no_proposals, "raw_tracks": next_id - 1, "fragments": absorbed, **totals}


def _behind(proposal: np.ndarray, track: np.ndarray, depth: np.ndarray, step: float = 0.05) -> np.ndarray:
    """The pixels of ``proposal`` outside ``track`` that lie behind it past a depth step: where the
    proposal leaves the track, the depth there jumps by more than ``step`` (relative) behind the track's
    pixel next to it along most of that border, and those pixels lie deeper than ``step`` past the
    track's 95th-percentile depth. An object coming further into view continues in depth across the
    border, and nothing is cut."""
    out = np.zeros_like(proposal)
    extra = proposal & ~track & (depth > 0)
    if not extra.any() or not track.any():
        return out
    rows, cols = np.nonzero(proposal | track)
    sl = (slice(max(rows.min() - 1, 0), rows.max() + 2), slice(max(cols.min() - 1, 0), cols.max() + 2))
    t, e, z = track[sl] & (depth[sl] > 0), extra[sl], depth[sl]
    if not t.any():
        return out
    near = ndimage.grey_dilation(np.where(t, z, 0.0), size=3)
    ring = e & (near > 0)
    if not ring.any():
        return out
    jump = (z[ring] - near[ring]) / near[ring]
    if np.median(jump) <= step:
        return out
    far = np.percentile(z[t], 95) * (1.0 + step)
    out[sl] = e & (z > far)
    return out


def _off_surface(
    proposals: list[np.ndarray], depth: np.ndarray | None, camera
) -> Callable[[int, int], bool] | None:
    """``associate``'s surface test for one frame: proposal ``k`` stands off proposal ``r``'s plane
    when ``r`` is a large flat patch (``plane_of``) and the median of ``k``'s points lies more than
    twice the flatness tolerance (``FLAT_TOL`` of their depth) from that plane. None without depth."""
    if depth is None or camera is None:
        return None
    points = camera.unproject(depth)
    valid = depth > 0
    planes: dict[int, tuple[np.ndarray, float] | None] = {}

    def off(k: int, r: int) -> bool:
        if r not in planes:
            sel = proposals[r] & valid
            planes[r] = plane_of(points[sel], FLAT_TOL * depth[sel])
        plane = planes[r]
        sel = proposals[k] & valid
        if plane is None or not sel.any():
            return False
        n, d = plane
        return bool(np.median(np.abs(points[sel] @ n + d) / (FLAT_TOL * depth[sel])) > 2.0)

    return off


def _merge_contained(
    maps: dict[int, np.ndarray], events: list[FrameEvents], min_votes: int = 2, min_share: float = 0.6
) -> int:
    """Relabel a track as the one whose proposals kept containing it (in place; returns merges).

    Merged when one proposal held both in at least ``min_votes`` frames, in ``min_share`` of the frames
    both are in, and more often than the two were refined apart: one leaky proposal (a wall plane
    reaching over a strip of floor) is no evidence, a handle inside its mug's proposal view after view is.

    A vote counts for the pair whichever of the two was the smaller that frame, and the share is of the
    frames both are in (votes can come from no other): a duck tracked as head and body lay inside one
    whole-duck proposal in 17 of 21 frames, the head the smaller in 5 and the body in 12, and neither
    direction alone reached 0.6 of 21 (measured on the suite's apples_mugs seed 12; on the built-in
    scene the duck's second track, in 13 of the 21 frames, was inside the first's proposal in 11).
    The one of the pair that was the smaller more often joins the other.
    """
    directed: dict[tuple[int, int], int] = {}
    for ev in events:
        for pair in set(ev.contained):
            directed[pair] = directed.get(pair, 0) + 1
    votes: dict[tuple[int, int], int] = {}
    for (a, b), n in directed.items():
        back = directed.get((b, a), 0)
        if n > back or (n == back and a < b):
            votes[(a, b)] = n + back
    frames_of: dict[int, set[int]] = {}
    for f, m in maps.items():
        for t in np.unique(m):
            frames_of.setdefault(int(t), set()).add(f)
    target: dict[int, int] = {}
    for (small, big), n in sorted(votes.items(), key=lambda kv: -kv[1]):
        if small in target or root_of(target, big) == small:
            continue
        apart = sum(1 for ev in events if small in ev.refined and big in ev.refined)
        both = len(frames_of.get(small, set()) & frames_of.get(big, set()))
        if n >= min_votes and n >= min_share * both and n > apart:
            target[small] = big

    for m in maps.values():
        for small in target:
            m[m == small] = root_of(target, small)
    return len(target)


def root_of(target: dict[int, int], t: int) -> int:
    """Follow ``target`` (track -> the track it joins) from ``t`` to the end of the chain."""
    seen = set()
    while t in target and t not in seen:
        seen.add(t)
        t = target[t]
    return t


def merge_and_filter(
    maps: dict[int, np.ndarray], frames: FrameData | None, order: list[int], cfg: TracksConfig
) -> tuple[dict[int, np.ndarray], dict[str, int]]:
    """Merge tracks covering the same 3-D region (when depth exists), drop short or small tracks and
    renumber ids 1..T by first appearance in ``order``."""
    merged = _merge_3d(maps, frames, cfg) if frames is not None else 0
    areas = track_areas(maps)
    hw = next(iter(maps.values())).size
    keep = [t for t, a in areas.items() if len(a) >= cfg.min_frames and max(a.values()) >= cfg.min_area * hw]
    out, _ = renumber(maps, areas, keep, order)
    return out, {"merged": merged, "dropped": len(areas) - len(keep), "tracks": len(keep)}


def _one_object(a: np.ndarray, b: np.ndarray, grow: float = 1.25, alike: float = 0.5) -> bool:
    """Whether boxes ``a`` and ``b`` ([2, 3]) overlap on every axis, are of like size (the smaller's
    largest side at least ``alike`` of the larger's) and their union's largest side is at most ``grow``
    times the larger's: two sides of one object, where two objects side by side make a union about twice
    as long."""
    lo, hi = np.maximum(a[0], b[0]), np.minimum(a[1], b[1])
    if np.any(hi <= lo):
        return False
    sa, sb = float(np.max(a[1] - a[0])), float(np.max(b[1] - b[0]))
    union = float(np.max(np.maximum(a[1], b[1]) - np.minimum(a[0], b[0])))
    return min(sa, sb) >= alike * max(sa, sb) and union <= grow * max(sa, sb)


def _merge_3d(maps: dict[int, np.ndarray], frames: FrameData, cfg: TracksConfig) -> int:
    """Union tracks whose voxel sets overlap (in place on ``maps``); returns the number of merges."""
    sampled = track_points(maps, frames)
    if sampled is None:
        return 0
    pts, zs, depths = sampled
    voxel = cfg.merge_voxel * float(np.median(depths))
    if voxel <= 0:
        return 0
    # Voxel keys packed into one int64 each (21 bits per axis), sorted and unique per track.
    vox = {}
    for t, p in pts.items():
        k = np.floor(p / voxel).astype(np.int64) + (1 << 20)
        vox[t] = np.unique((k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2])
    parent = {t: t for t in vox}

    def root(t: int) -> int:
        # Tracks without a sampled pixel are in no voxel set and never merge: their own root.
        while parent.get(t, t) != t:
            t = parent[t]
        return t

    tol = {t: FLAT_TOL * z for t, z in zs.items()}
    planes = {t: plane_of(pts[t], tol[t]) for t in pts}
    # The frames a track is seen in are those it covers at least a quarter of its largest area in, and
    # its box is of those: a track that drifted off its object keeps a sliver of what lay behind it in
    # frames where a second track has the object (a soccer ball's track on the shelf behind it in the 6
    # frames of the ball's second; the 30-object room, seed 0), which is no evidence that the two were
    # seen apart and no part of the object's box.
    areas = track_areas(maps)
    seen = {t: {f for f, n in a.items() if n >= 0.25 * max(a.values())} for t, a in areas.items()}
    main = {}
    for f, m in maps.items():
        main[f] = np.where(np.isin(m, [t for t in seen if f in seen[t]]), m, 0).astype(m.dtype)
    main_pts = track_points(main, frames)
    box_pts = main_pts[0] if main_pts is not None else pts
    boxes = {t: np.percentile(box_pts.get(t, p), [5, 95], axis=0) for t, p in pts.items()}
    frames_of = {t: seen.get(t, set()) for t in pts}
    merges = 0
    ids = sorted(vox, key=lambda t: len(vox[t]))
    for i, a in enumerate(ids):
        best, best_shared = None, 0
        for b in ids[i + 1 :]:
            if root(a) == root(b) or not vox[a].size:
                continue
            same_plane = (
                planes[a] is not None
                and planes[b] is not None
                and abs(planes[a][0] @ planes[b][0]) > np.cos(np.deg2rad(10.0))
                and np.median(np.abs(pts[a] @ planes[b][0] + planes[b][1]) / tol[a]) < 1.0
            )
            # A track lost (occluded, out of view) and found again from the other side covers other
            # surfaces of the same box in space, and never shares a frame with its first half.
            # Seen from two sides, its halves' boxes may overlap little, but their union is no larger
            # than the object (``_one_object``; a ball tracked front and back by turns).
            respawned = frames_of[a].isdisjoint(frames_of[b]) and (
                box_iou(boxes[a], boxes[b]) >= 0.3 or _one_object(boxes[a], boxes[b])
            )
            if same_plane or respawned:
                # A track joins one other, the first it matches (as fragments do below), never by
                # moving the group it is in: a piece of floor that had joined a book lying on it
                # (respawned) then took the book into the floor with it (same plane; the 30-object
                # room, seed 0). Every track's own link still chains pieces into one.
                parent[a] = root(b)
                merges += 1
                break
            # An object standing on a surface shares the voxels of its base with it, and a small one
            # little else: a flat track takes in only what lies on its plane (same_plane above).
            on_surface = planes[b] is not None and planes[a] is None
            shared = np.intersect1d(vox[a], vox[b], assume_unique=True).size
            if not on_surface and shared >= cfg.merge_overlap * vox[a].size and shared > best_shared:
                best, best_shared = b, shared
        # A fragment (a mug's handle tracked apart in some views) shares most of its voxels with the
        # track that covered it in the others, and joins that one only: joining every track it shares
        # that much with bridged two touching objects (a 353-px sliver between a blue can and a blue mug
        # shared 68 % and 70 % of its voxels with them, and can and mug became one track; the suite's
        # kitchen_clutter_styled seed 11).
        if best is not None and root(a) == a and root(best) != a:
            parent[a] = root(best)
            merges += 1
    if merges:
        for m in maps.values():
            for t in np.unique(m):
                if t > 0 and root(int(t)) != t:
                    m[m == t] = root(int(t))
    return merges
