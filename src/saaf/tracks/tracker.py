"""The paper's multi-object tracking loop, the ``tracks/`` artifacts and the ``track`` stage.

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

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from saaf.errors import SaafError
from saaf.io import read_json, read_npz, write_json, write_npz
from saaf.pipeline import Run, StageResult, check_range, option_name
from saaf.registry import Registry, load_object
from saaf.scene.scene import Scene
from saaf.tracks.base import FrameData, Masks, Propagator, Segmenter
from saaf.tracks.offline import OfflinePropagatorConfig, OfflineSegmenterConfig, fit_plane
from saaf.tracks.sam2 import Sam2Config


@dataclass
class TrackConfig:
    """Settings of the ``track`` stage (defaults chosen on the synthetic scenes, see the README).

    Attributes:
        backend: "offline" (geometry, no weights) or "sam2".
        new_track_iou: a proposal starts a new track when its IoU with every propagated track is below this.
        refine_iou: a proposal replaces the propagated mask of the track it overlaps with at least this IoU.
        absorb_frac: a proposal lying this much inside one track (a fragment of it) joins that track.
        num_sources: tracks are propagated from this many of the nearest frames already tracked.
        min_frames: tracks seen in fewer frames are dropped.
        min_area: tracks whose largest mask is below this fraction of the image are dropped.
        merge_overlap: two tracks are merged when this fraction of the smaller one's 3-D voxels lies in the
            other's (needs depth).
        merge_voxel: voxel edge for that test, as a fraction of the median scene depth.
        top_k: number of largest-area frames listed per track (for labelling).
        split_frac: a proposal lying inside a track that another proposal of the same frame refines
            starts a track of its own when its area is at least this fraction of the refining one's
            (and at least ``min_area``); 0: never (such proposals join the track, as fragments do).
        background: mark background surfaces (needs depth; geometry only, never ground truth). A track is a
            surface (table top, floor, wall) when its 3-D points fused over all its frames lie on one plane,
            or two (a track round a room's corner), its mask touches the image border and spans much of
            the view; a track on one surface's plane joins it; one on several surfaces' planes, or beneath
            a surface the cameras look down on (a table's legs), is marked background too. An object's
            fused points are never one plane (two faces of a box, a curved side) and never span the view.
        surface_planar: fraction of a surface's points within 1 % of their depth of its plane(s); the
            same fraction decides joining a surface and lying beneath one.
        surface_border: fraction of its frames in which a surface's mask touches the image border.
        surface_span: fraction of the image width or height a surface's mask spans in its largest frame.
        per_surface: regroup the background tracks' pixels into one track per surface plane (table top,
            floor, each wall; see ``_one_track_per_plane``); False keeps them as tracked.
        reclaim: give an object track back its pixels in the frames it is missing from, where its surface
            went to another track (needs depth; see ``reclaim_hidden``); False keeps the loop's maps.
        offline, offline_propagation, sam2: backend settings.
    """

    backend: str = "offline"
    new_track_iou: float = 0.3
    refine_iou: float = 0.5
    absorb_frac: float = 0.5
    num_sources: int = 3
    min_frames: int = 3
    min_area: float = 0.0015
    merge_overlap: float = 0.5
    merge_voxel: float = 0.01
    top_k: int = 5
    split_frac: float = 0.3
    background: bool = True
    surface_planar: float = 0.8
    surface_border: float = 0.5
    surface_span: float = 0.5
    per_surface: bool = True
    reclaim: bool = True
    offline: OfflineSegmenterConfig = field(default_factory=OfflineSegmenterConfig)
    offline_propagation: OfflinePropagatorConfig = field(default_factory=OfflinePropagatorConfig)
    sam2: Sam2Config = field(default_factory=Sam2Config)

    def __post_init__(self) -> None:
        # Checked before the stage touches the run: e.g. --min-frames -1 --new-track-iou 5 once replaced
        # good tracks with degenerate ones.
        for name in (
            "new_track_iou",
            "refine_iou",
            "absorb_frac",
            "min_area",
            "merge_overlap",
            "split_frac",
            "surface_planar",
            "surface_border",
            "surface_span",
        ):
            check_range(option_name(name), getattr(self, name), 0, 1)
        for name in ("num_sources", "min_frames", "top_k"):
            check_range(option_name(name), getattr(self, name), 1, integer=True)
        check_range("--merge-voxel", self.merge_voxel, above=0)
        TRACKERS[self.backend]  # an unknown name: one error listing the registered backends
        for group in ("offline", "offline_propagation"):
            sub = getattr(self, group)
            for f in fields(sub) if is_dataclass(sub) else ():
                value = getattr(sub, f.name)
                if isinstance(value, (int, float)) and not isinstance(value, bool):
                    check_range(f"--{group.replace('_', '-')}.{f.name.replace('_', '-')}", value, 0)


# What a track is (tracks.json "kind"; the labeller reads the same two words, saaf.labels.base.KINDS).
TRACK_KINDS = ("object", "background")


@dataclass
class Track:
    """One tracked instance: its mask area (pixels) per frame, best frame and the top-k frames.

    kind: "object", or "background" for a background surface (table top, floor, wall; see
    ``TrackConfig.background``). tracks.json written before kinds existed reads as "object".
    """

    id: int
    areas: dict[int, int]
    best_frame: int
    top_frames: list[int]
    num_frames: int
    kind: str = "object"

    def to_json(self) -> dict[str, Any]:
        # asdict keeps the fields' order, so tracks.json reads as it always did; JSON keys are strings.
        return {**asdict(self), "areas": {str(k): int(v) for k, v in sorted(self.areas.items())}}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Track:
        return cls(
            id=int(d["id"]),
            areas={int(k): int(v) for k, v in d["areas"].items()},
            best_frame=int(d["best_frame"]),
            top_frames=[int(x) for x in d["top_frames"]],
            num_frames=int(d["num_frames"]),
            kind=_read_kind(d.get("kind", "object"), int(d["id"])),
        )


def _read_kind(kind: Any, track_id: int) -> str:
    if kind not in TRACK_KINDS:
        raise SaafError("tracks.json", f"track {track_id}: kind must be one of {TRACK_KINDS}, got {kind!r}")
    return str(kind)


class TrackSet:
    """Per-frame track-id maps plus per-track statistics (``RUN/tracks``)."""

    def __init__(
        self,
        id_maps: dict[int, np.ndarray],
        tracks: list[Track],
        backend: str,
        metrics: dict[str, Any] | None = None,
    ) -> None:
        self._maps = id_maps
        self.tracks = tracks
        self.backend = backend
        self.metrics = metrics

    @property
    def frames(self) -> list[int]:
        """Scene indices of the tracked frames, ascending."""
        return sorted(self._maps)

    @property
    def ids(self) -> list[int]:
        return [t.id for t in self.tracks]

    @property
    def object_ids(self) -> list[int]:
        """Ids of the tracks of kind "object"."""
        return [t.id for t in self.tracks if t.kind == "object"]

    @property
    def background_ids(self) -> list[int]:
        """Ids of the tracks marked as background surfaces."""
        return [t.id for t in self.tracks if t.kind == "background"]

    def kind(self, track_id: int) -> str:
        """ "object" or "background" (a table top, floor or wall)."""
        return self.track(track_id).kind

    def track(self, track_id: int) -> Track:
        for t in self.tracks:
            if t.id == track_id:
                return t
        raise SaafError("tracks.json", f"no track with id {track_id}")

    def id_map(self, frame_index: int) -> np.ndarray:
        """[H, W] int32 track id per pixel (0 = no track) of a tracked frame."""
        if frame_index not in self._maps:
            raise SaafError("tracks", f"frame {frame_index} was not tracked (tracked: {self.frames})")
        return self._maps[frame_index].astype(np.int32)

    def mask(self, track_id: int, frame_index: int) -> np.ndarray:
        """[H, W] bool mask of one track in one frame (all False where it is not seen)."""
        return self.id_map(frame_index) == track_id

    @classmethod
    def from_maps(
        cls,
        id_maps: dict[int, np.ndarray],
        backend: str,
        top_k: int = 5,
        kinds: dict[int, str] | None = None,
    ) -> TrackSet:
        """Statistics from id maps: areas per frame, best frame (largest area) and top-k frames;
        ``kinds`` {track id: "object" | "background"} (absent ids are objects)."""
        kinds = kinds or {}
        areas: dict[int, dict[int, int]] = {}
        for f in sorted(id_maps):
            ids, counts = np.unique(id_maps[f], return_counts=True)
            for i, c in zip(ids, counts, strict=True):
                if i > 0:
                    areas.setdefault(int(i), {})[f] = int(c)
        tracks = []
        for tid in sorted(areas):
            a = areas[tid]
            ranked = sorted(a, key=lambda f: (-a[f], f))
            tracks.append(Track(tid, a, ranked[0], ranked[:top_k], len(a), kinds.get(tid, "object")))
        return cls(id_maps, tracks, backend)

    def save(self, out_dir: str | Path) -> None:
        out_dir = Path(out_dir)
        write_npz(
            out_dir / "masks.npz", **{f"f{f:05d}": self._maps[f].astype(np.uint16) for f in self.frames}
        )
        write_json(
            out_dir / "tracks.json",
            {
                "backend": self.backend,
                "frames": self.frames,
                "tracks": [t.to_json() for t in self.tracks],
                "metrics": self.metrics,
            },
        )

    @classmethod
    def load(cls, directory: str | Path) -> TrackSet:
        directory = Path(directory)
        meta = read_json(directory / "tracks.json")
        arrays = read_npz(directory / "masks.npz")
        maps = {int(k[1:]): v for k, v in arrays.items()}
        missing = set(meta["frames"]) - set(maps)
        if missing:
            raise SaafError(directory / "masks.npz", f"no masks for tracked frames {sorted(missing)}")
        tracks = [Track.from_json(t) for t in meta["tracks"]]
        return cls(maps, tracks, meta["backend"], meta.get("metrics"))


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
    scale = _camera_scale(frames, indices)
    dist = np.linalg.norm(centres[:, None] - centres[None], axis=-1) / scale + (1.0 - dirs @ dirs.T)
    order = [0]
    left = set(range(1, len(indices)))
    while left:
        cur = order[-1]
        nxt = min(left, key=lambda j: (dist[cur, j], j))
        order.append(nxt)
        left.remove(nxt)
    return [indices[k] for k in order]


def _camera_scale(frames: FrameData, indices: list[int]) -> float:
    """Median distance of the cameras of ``indices`` to their centroid (the unit of ``_view_distance``)."""
    centres = np.array([frames.camera(i).center for i in indices])
    return max(float(np.median(np.linalg.norm(centres - centres.mean(0), axis=1))), 1e-9)


def _view_distance(frames: FrameData, a: int, b: int, scale: float) -> float:
    ca, cb = frames.camera(a), frames.camera(b)
    return float(np.linalg.norm(ca.center - cb.center) / scale + 1.0 - ca.c2w[:3, 2] @ cb.c2w[:3, 2])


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
    propagated: Masks, proposals: list[np.ndarray], next_id: int, cfg: TrackConfig
) -> tuple[np.ndarray | None, int, dict[str, int], FrameEvents]:
    """One frame of the loop: combine propagated tracks and new proposals into an id map.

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
        # fragment (a mug's handle cut off at the crease).
        min_px = cfg.min_area * shape[0] * shape[1]
        for j, ks in assigned.items():
            ref_area = float(sum(a_p[k] for k in refining.get(j, [])))
            if not ref_area:
                continue
            for k in [k for k in ks if k in absorbed and a_p[k] >= max(cfg.split_frac * ref_area, min_px)]:
                ks.remove(k)
                new.append(k)
                stats["absorbed"] -= 1
                stats["split"] += 1
    # Refined tracks take their proposals; tracks without a proposal keep their propagated masks on top
    # (an under-segmented proposal must not swallow them); new tracks only take unclaimed pixels.
    id_map = np.zeros(shape, np.int32)
    for j, ks in assigned.items():
        for k in ks:
            id_map[proposals[k]] = tids[j]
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
    cfg: TrackConfig,
    progress: bool = True,
) -> tuple[dict[int, np.ndarray], dict[str, Any]]:
    """Run the loop over ``order``; returns raw id maps {frame: [H, W] int32} and a summary."""
    if not order:
        raise SaafError("track", "no train frames to track (the scene has no views left after the split)")
    propagator.start(order)
    scale = _camera_scale(frames, order)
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
        done = sorted(maps, key=lambda s: (_view_distance(frames, s, f, scale), s))[: cfg.num_sources]
        sources = {s: {int(t): maps[s] == t for t in np.unique(maps[s]) if t > 0} for s in done}
        propagated = propagator.propagate(sources, f) if done else {}
        id_map, next_id, stats, ev = associate(propagated, proposals, next_id, cfg)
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
    maps: dict[int, np.ndarray], frames: FrameData | None, order: list[int], cfg: TrackConfig
) -> tuple[dict[int, np.ndarray], dict[str, int]]:
    """Merge tracks covering the same 3-D region (when depth exists), drop short or small tracks and
    renumber ids 1..T by first appearance in ``order``."""
    merged = _merge_3d(maps, frames, cfg) if frames is not None else 0
    areas = _areas(maps)
    hw = next(iter(maps.values())).size
    keep = [t for t, a in areas.items() if len(a) >= cfg.min_frames and max(a.values()) >= cfg.min_area * hw]
    out, _ = _renumber(maps, areas, keep, order)
    return out, {"merged": merged, "dropped": len(areas) - len(keep), "tracks": len(keep)}


def _areas(maps: dict[int, np.ndarray]) -> dict[int, dict[int, int]]:
    """{track id: {frame: pixels}} of the ids > 0 in ``maps``."""
    areas: dict[int, dict[int, int]] = {}
    for f, m in maps.items():
        ids, counts = np.unique(m, return_counts=True)
        for i, c in zip(ids, counts, strict=True):
            if i > 0:
                areas.setdefault(int(i), {})[f] = int(c)
    return areas


def _renumber(
    maps: dict[int, np.ndarray], areas: dict[int, dict[int, int]], keep: list[int], order: list[int]
) -> tuple[dict[int, np.ndarray], dict[int, int]]:
    """New maps with the ``keep`` ids renumbered 1..T by first appearance in ``order`` (others 0), and
    {old id: new id}."""
    rank = {f: k for k, f in enumerate(order)}
    first = {t: min(rank.get(f, len(rank)) for f in areas[t]) for t in keep}
    new_ids = {t: k + 1 for k, t in enumerate(sorted(keep, key=lambda t: (first[t], t)))}
    lut = np.zeros(max(areas, default=0) + 1, np.int32)
    for t, n in new_ids.items():
        lut[t] = n
    return {f: lut[m] for f, m in maps.items()}, new_ids


def _track_points(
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


def _merge_3d(maps: dict[int, np.ndarray], frames: FrameData, cfg: TrackConfig) -> int:
    """Union tracks whose voxel sets overlap (in place on ``maps``); returns the number of merges."""
    sampled = _track_points(maps, frames)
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
    planes = {t: _plane_of(pts[t], tol[t]) for t in pts}
    boxes = {t: np.percentile(p, [5, 95], axis=0) for t, p in pts.items()}
    frames_of = {t: {f for f, m in maps.items() if np.any(m == t)} for t in pts}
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
            respawned = frames_of[a].isdisjoint(frames_of[b]) and _box_iou(boxes[a], boxes[b]) >= 0.3
            if same_plane or respawned:
                parent[root(a)] = root(b)
                merges += 1
                continue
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


def _box_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two [2, 3] (min, max) boxes."""
    inter = np.prod(np.clip(np.minimum(a[1], b[1]) - np.maximum(a[0], b[0]), 0, None))
    union = np.prod(a[1] - a[0]) + np.prod(b[1] - b[0]) - inter
    return float(inter / union) if union > 0 else 0.0


def _plane_of(points: np.ndarray, tol: np.ndarray) -> tuple[np.ndarray, float] | None:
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
    centres: np.ndarray,
    frac: float,
) -> int | None:
    """The surface (its track id) ``frac`` of [N, 3] points lie beneath: on the far side of its plane
    from the cameras and inside its extent (a table's legs, under its top); None when there is none. No
    camera can see an object standing on that surface there, and what holds a surface up is part of the
    background."""
    for s, planes in surfaces.items():
        for n, d in planes:
            side = np.sign(np.median(centres @ n + d))
            if side == 0:
                continue
            below = side * (points @ n + d) < -tol
            if below.mean() < frac:
                continue
            # The surface's extent in its plane: the 1st-99th percentile box of its points along two
            # axes, grown by 5 % a side so that its own rim (a table top's edge face) is inside.
            u = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
            u /= np.linalg.norm(u)
            axes = np.stack([u, np.cross(n, u)], 1)  # [3, 2]
            lo, hi = np.percentile(surface_points[s] @ axes, [1, 99], axis=0)
            lo, hi = lo - 0.05 * (hi - lo), hi + 0.05 * (hi - lo)
            q = points @ axes
            inside = np.all((q >= lo) & (q <= hi), 1)
            if np.mean(below & inside) >= frac:
                return s
    return None


def mark_background(
    maps: dict[int, np.ndarray], frames: FrameData, order: list[int], cfg: TrackConfig
) -> tuple[dict[int, np.ndarray], dict[int, str], dict[str, int]]:
    """Find the background surfaces among the tracks of ``maps`` (see ``TrackConfig.background``).

    Returns the maps (renumbered when a track lying on a surface joined it), {track id: kind} and
    counts. Reads depth and cameras only, never ground truth.
    """
    sampled = _track_points(maps, frames)
    if sampled is None or not cfg.background:
        return maps, {}, {"surfaces": 0, "joined_surface": 0, "background": 0}
    pts, zs, _ = sampled
    h, w = next(iter(maps.values())).shape
    areas = _areas(maps)
    border: dict[int, int] = {}
    for m in maps.values():
        for t in np.unique(np.concatenate([m[0], m[-1], m[:, 0], m[:, -1]])):
            border[int(t)] = border.get(int(t), 0) + 1
    surfaces: dict[int, list[tuple[np.ndarray, float]]] = {}
    for t, a in areas.items():
        if t not in pts or len(pts[t]) < 50:
            continue
        best = max(a, key=lambda f: (a[f], -f))
        rows, cols = np.nonzero(maps[best] == t)
        span = max((rows.max() - rows.min() + 1) / h, (cols.max() - cols.min() + 1) / w)
        if border.get(t, 0) < cfg.surface_border * len(a) or span < cfg.surface_span:
            continue
        planes = _surface_planes(pts[t], FLAT_TOL * zs[t], cfg.surface_planar)
        if planes:
            surfaces[t] = planes
    kinds = {t: "background" for t in surfaces}
    under: dict[int, int] = {}  # background track -> the surface it lies beneath
    centres = np.array([frames.camera(f).center for f in maps])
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
        elif (below := _under_a_surface(pts[t], tol, surfaces, pts, centres, cfg.surface_planar)) is not None:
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
        areas = _areas(maps)
        maps, new_ids = _renumber(maps, areas, list(areas), order)
        kinds = {new_ids[t]: k for t, k in kinds.items() if t in new_ids}
    stats = {
        "surfaces": len(surfaces),
        "surface_planes": planes_found,
        "joined_surface": len(target),
        "background": sum(1 for k in kinds.values() if k == "background"),
    }
    return maps, kinds, stats


def reclaim_hidden(
    maps: dict[int, np.ndarray], frames: FrameData, kinds: dict[int, str], cfg: TrackConfig
) -> tuple[dict[int, np.ndarray], dict[str, int]]:
    """Give each object track its pixels back in the frames it is missing from (see ``TrackConfig.reclaim``).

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
    areas = _areas(out)
    scale = _camera_scale(frames, list(out))
    h, w = next(iter(out.values())).shape
    min_px = cfg.min_area * h * w
    for t in sorted(t for t in areas if kinds.get(t, "object") == "object"):
        shown = set(areas[t])

        def gap(f: int, shown: set[int] = shown) -> float:
            return min(_view_distance(frames, s, f, scale) for s in shown)

        for f in sorted((f for f in out if f not in shown), key=lambda f: (gap(f), f)):
            near = sorted(shown, key=lambda s: (_view_distance(frames, s, f, scale), s))[: cfg.num_sources]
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


@dataclass(frozen=True)
class TrackerBackend:
    """One tracking backend of the ``TRACKERS`` registry.

    target:      ``"module:function"`` building ``(segmenter, propagator)`` from ``(cfg, frames,
                 work_dir)``, imported when first built (SAM2 pulls in transformers).
    needs_depth: the backend reprojects with depth, rendered from the fitted splat when the scene has none
                 (so the stage then depends on the splat).
    digest:      the stage's config -> what else the stage's digest covers (the weights' hash), or None.
    check:       ``"module:function"`` of the stage's config raising a SaafError when the backend cannot
                 run here (``saaf.registry.Backend.check``: ``saaf fit`` runs it first), or None.
    settings:    the TrackConfig fields only this backend reads (``saaf.registry.Backend.settings``).
    """

    target: str
    needs_depth: bool = False
    digest: Callable[[TrackConfig], dict[str, Any]] | None = None
    check: str | None = None
    settings: tuple[str, ...] = ()


def _offline_backends(
    cfg: TrackConfig, frames: FrameData, work_dir: Path | None
) -> tuple[Segmenter, Propagator]:
    from saaf.tracks.offline import OfflinePropagator, OfflineSegmenter

    return OfflineSegmenter(cfg.offline), OfflinePropagator(frames, cfg.offline_propagation)


def _sam2_backends(
    cfg: TrackConfig, frames: FrameData, work_dir: Path | None
) -> tuple[Segmenter, Propagator]:
    from saaf.tracks.sam2 import Sam2Backend

    backend = Sam2Backend.from_config(cfg.sam2, frames, work_dir)
    return backend.segmenter, backend.propagator


def _sam2_digest(cfg: TrackConfig) -> dict[str, Any]:
    from saaf.tracks.sam2 import sam2_provenance

    return {"sam2_checkpoint": sam2_provenance(cfg.sam2)}  # other weights under the same name rerun


# A new tracker is its module plus one line here (docs/DESIGN.md §8).
TRACKERS: Registry[TrackerBackend] = Registry("tracking backend", "--backend")
# offline_propagation is no backend's alone: reclaim_hidden reprojects with it after any backend.
TRACKERS.register(
    "offline",
    TrackerBackend("saaf.tracks.tracker:_offline_backends", needs_depth=True, settings=("offline",)),
)
TRACKERS.register(
    "sam2",
    TrackerBackend(
        "saaf.tracks.tracker:_sam2_backends",
        digest=_sam2_digest,
        check="saaf.tracks.sam2:check_sam2",
        settings=("sam2",),
    ),
)


def build_backends(
    cfg: TrackConfig, frames: FrameData, work_dir: Path | None = None
) -> tuple[Segmenter, Propagator]:
    """The segmenter and propagator a config names (``work_dir``: where a backend may save per-frame
    results to resume from)."""
    return load_object(TRACKERS[cfg.backend].target)(cfg, frames, work_dir)


def depth_source(run: Run | None, scene: Scene):
    """Depth for every frame: the scene's depth maps, else rendered from the fitted splat."""
    if scene.has_depth:
        return scene.load_depth
    splat_dir = run.stage_dir("splat") if run is not None else None
    if splat_dir is None or run.manifest("splat") is None:
        raise SaafError(scene.root, "scene has no depth maps: run saaf splat first (its depth is used)")
    from saaf.splat import Gaussians

    gaussians = Gaussians.load(splat_dir)

    def render_depth(i: int) -> np.ndarray:
        import torch

        with torch.no_grad():
            out = gaussians.render(scene.frames[i].camera)
        depth = out["depth"].detach().cpu().numpy().astype(np.float32)
        alpha = out["alpha"].detach().cpu().numpy().astype(np.float32)
        # Pixels the splat barely covers have no reliable depth.
        return np.where(alpha > 0.5, depth, 0.0).astype(np.float32)

    return render_depth


def track_scene(
    scene: Scene, cfg: TrackConfig, run: Run | None = None, progress: bool = True
) -> tuple[TrackSet, dict[str, Any]]:
    """Track the train views of ``scene``; returns the TrackSet (metrics added when ground truth
    exists) and a summary."""
    train, _ = scene.split()
    if not train:
        raise SaafError(scene.root, "the scene has no train views to track")
    depth_fn = depth_source(run, scene) if TRACKERS[cfg.backend].needs_depth or scene.has_depth else None
    frames = FrameData(scene, depth_fn)
    segmenter, propagator = build_backends(cfg, frames, run.work_dir("tracks") if run is not None else None)
    t0 = time.perf_counter()
    order = camera_order(frames, train)
    raw, summary = track_frames(order, frames, segmenter, propagator, cfg, progress)
    has_depth = depth_fn is not None
    maps, post = merge_and_filter(raw, frames if has_depth else None, order, cfg)
    summary.update(post)
    kinds: dict[int, str] = {}
    if has_depth and maps:
        maps, kinds, bg = mark_background(maps, frames, order, cfg)
        summary.update(bg)
        if cfg.reclaim:
            maps, reclaimed = reclaim_hidden(maps, frames, kinds, cfg)
            summary.update(reclaimed)
        summary["tracks"] = len(_areas(maps))
    summary["seconds"] = round(time.perf_counter() - t0, 3)
    ts = TrackSet.from_maps(maps, cfg.backend, cfg.top_k, kinds)
    if scene.has_instances:
        from saaf.tracks.metrics import track_metrics

        ts.metrics = track_metrics(ts, scene)
    return ts, summary


def run_track(
    run: Run,
    cfg: TrackConfig | None = None,
    scene: Scene | None = None,
    force: bool = False,
    progress: bool = True,
) -> StageResult:
    """The ``track`` stage: writes ``RUN/tracks/masks.npz`` and ``tracks.json`` (docs/ARTIFACTS.md)."""
    cfg = cfg or TrackConfig()
    scene = scene if scene is not None else run.load_scene()
    backend = TRACKERS[cfg.backend]
    upstream = ["scene", "splat"] if backend.needs_depth and not scene.has_depth else ["scene"]
    if "splat" in upstream and run.manifest("splat") is None:
        raise SaafError(scene.root, "scene has no depth maps: run saaf splat first (its depth is used)")

    def build(out_dir: Path, work_dir: Path) -> dict[str, Any]:
        ts, summary = track_scene(scene, cfg, run, progress)
        ts.save(out_dir)
        if ts.metrics is not None:
            summary["metrics"] = ts.metrics["summary"]
        return summary

    return run.run_stage("tracks", TRACKERS.digest_config(cfg), upstream, build, force=force)
