"""The ``tracks`` stage's settings (``TracksConfig``) and the tracking backends they select (``TRACKERS``)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any

from saaf.pipeline import check_range, option_name
from saaf.registry import Registry, load_object
from saaf.tracks.base import FrameData, Propagator, Segmenter
from saaf.tracks.offline import OfflinePropagatorConfig, OfflineSegmenterConfig
from saaf.tracks.sam2 import Sam2Config


@dataclass
class TracksConfig:
    """Settings of the ``tracks`` stage (defaults chosen on the synthetic scenes, see the README).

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
        surface_span_frames: fraction of its frames in which a surface's mask spans ``surface_span``.
            0.25 by measurement on the 30-object room (seed 0, 640x480 tracked at 320x240): its table,
            counter, floor and walls spanned that much in 0.44-0.91 of their frames, two books lying on
            the table and the floor, flat and filling the view in a close-up, in 0.06 and 0.08.
        per_surface: regroup the background tracks' pixels into one track per surface plane (table top,
            floor, each wall; see ``_one_track_per_plane``); False keeps them as tracked.
        reclaim: give an object track back its pixels in the frames it is missing from, where its surface
            went to another track (needs depth; see ``reclaim_hidden``); False keeps the loop's maps.
        max_pixels: the tracker works on the frames at 1/k of their size, k the smallest integer that
            leaves at most this many pixels a frame (``saaf.scene.limits.track_factor``), and brings its
            masks back to full size (each id over its k x k block); 0: always at full size. Backends
            whose settings are not in pixels (SAM2, which resizes every frame itself) see the full
            frames. 76800 (320x240): the offline tracker's pixel-unit settings (bridge_px, close_px, the
            pixel graph) were chosen and measured there, and the 30-object room rendered at 640x480
            tracked worse at full size (seed 0: 24/29 objects with one track each with the tracker
            before 44dfc10, seed 1: 25/30) than at half of it (28/29, 29/30), at 2-3 times the cost.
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
    surface_span_frames: float = 0.25
    per_surface: bool = True
    reclaim: bool = True
    max_pixels: int = 76_800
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
            "surface_span_frames",
        ):
            check_range(option_name(name), getattr(self, name), 0, 1)
        check_range("--max-pixels", self.max_pixels, 0, integer=True)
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
    settings:    the TracksConfig fields only this backend reads (``saaf.registry.Backend.settings``).
    pixel_scaled: its settings are in pixels of the frames it sees, so it may track below the images'
                 size (``TracksConfig.max_pixels``); False for a backend that resizes frames itself.
    """

    target: str
    needs_depth: bool = False
    digest: Callable[[TracksConfig], dict[str, Any]] | None = None
    check: str | None = None
    settings: tuple[str, ...] = ()
    pixel_scaled: bool = False


def _offline_backends(
    cfg: TracksConfig, frames: FrameData, work_dir: Path | None
) -> tuple[Segmenter, Propagator]:
    from saaf.tracks.offline import OfflinePropagator, OfflineSegmenter

    return OfflineSegmenter(cfg.offline), OfflinePropagator(frames, cfg.offline_propagation)


def _sam2_backends(
    cfg: TracksConfig, frames: FrameData, work_dir: Path | None
) -> tuple[Segmenter, Propagator]:
    from saaf.tracks.sam2 import Sam2Backend

    backend = Sam2Backend.from_config(cfg.sam2, frames, work_dir)
    return backend.segmenter, backend.propagator


def _sam2_digest(cfg: TracksConfig) -> dict[str, Any]:
    from saaf.tracks.sam2 import sam2_provenance

    return {"sam2_checkpoint": sam2_provenance(cfg.sam2)}  # other weights under the same name rerun


# A new tracker is its module plus one line here (docs/DESIGN.md §8).
TRACKERS: Registry[TrackerBackend] = Registry("tracking backend", "--backend")
# offline_propagation is no backend's alone: reclaim_hidden reprojects with it after any backend.
TRACKERS.register(
    "offline",
    TrackerBackend(
        "saaf.tracks.config:_offline_backends", needs_depth=True, settings=("offline",), pixel_scaled=True
    ),
)
TRACKERS.register(
    "sam2",
    TrackerBackend(
        "saaf.tracks.config:_sam2_backends",
        digest=_sam2_digest,
        check="saaf.tracks.sam2:check_sam2",
        settings=("sam2",),
    ),
)


def track_factor(cfg: TracksConfig, width: int, height: int) -> int:
    """The k the tracker divides ``width`` x ``height`` frames by (``TracksConfig.max_pixels``,
    ``saaf.scene.limits.track_factor``): 1 for a backend that is not ``pixel_scaled``."""
    from saaf.scene.limits import track_factor as factor

    return factor(width, height, cfg.max_pixels) if TRACKERS[cfg.backend].pixel_scaled else 1


def build_backends(
    cfg: TracksConfig, frames: FrameData, work_dir: Path | None = None
) -> tuple[Segmenter, Propagator]:
    """The segmenter and propagator a config names (``work_dir``: where a backend may save per-frame
    results to resume from)."""
    return load_object(TRACKERS[cfg.backend].target)(cfg, frames, work_dir)
