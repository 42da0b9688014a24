"""How much memory a fit of a scene needs, estimated before any stage runs, and the refusal when the machine
has less: one error naming the option to lower, instead of an out-of-memory kill minutes into a stage.

The estimate counts the arrays that grow with views x pixels and with the Gaussian budget (the largest
terms; model weights and the interpreter are not counted):

- the splat's training views: every train view at 1/downscale, RGB float32, held for the whole fit, plus
  the rasteriser's per-pixel buffers of one view;
- the Gaussians: parameters, their gradients and two Adam moments (59 floats each);
- the tracker: the id map of every tracked view (int32 at full size), the per-frame
  arrays of one proposal step (back-projected points, normals, the pixel graph, distance transforms:
  about ``TRACK_FRAME_BYTES_PER_PX``) and the float32 proposal and track mask matrices of one
  association step (``TRACK_MASKS`` masks), both at the tracker's frame size (``track_factor``).

It also holds what the stages' sizes follow from the scene: the splat's Gaussian counts grow with its
training views' pixels (``scaled_count``, up to ``MAX_SCALED_GAUSSIANS``) and the tracker works at most at
``TRACK_MAX_PIXELS`` a frame (``track_factor``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from saaf.errors import SaafError
from saaf.scene.scene import Scene

GIB = 1 << 30
# Floats per Gaussian (means 3, scales 3, quats 4, opacity 1, SH degree 3: 48) x (value, gradient, 2 Adam).
GAUSSIAN_BYTES = 59 * 4 * 4
# Per pixel of one training view: RGB float32 (12) + alpha/depth (8).
VIEW_BYTES_PER_PX = 20
# Rasteriser buffers per pixel of the view being rendered (colour, depth, alpha, their gradients, tiles).
RASTER_BYTES_PER_PX = 256
# One proposal step: float64 points and normals and their differences (~150 B), the pixel graph's two
# edges per pixel (int64 row and column, CSR copy: ~70 B), labels and distance-transform indices (~40 B).
TRACK_FRAME_BYTES_PER_PX = 260
# Masks in one association step (proposals + propagated tracks), float32 each: a 30-object room has ~80.
TRACK_MASKS = 100
# What is left to the rest of the process (weights, Python, the image encoder's batches).
HEADROOM = 0.8


# The training-view size (pixels) the splat's Gaussian counts (init_points, the cap) are set for: the
# built-in 320x240 scene at downscale 2, on which the presets' 10-20k were chosen. A scene whose training
# views have more pixels gets proportionally more (SplatConfig.scale_to_pixels): at the constants, the
# 30-object room's 320x240 training views (seed 1, fast) reached 20.5 dB held-out with 7.8k Gaussians
# (3.9k sparse points and no more to start from), its small objects 0-5 Gaussians each and masks of IoU 0;
# started from 30k points (depth top-up) with a 60k cap, 24.0 dB, 47.6k Gaussians, SaaF mIoU 0.62 -> 0.80.
SPLAT_REFERENCE_PIXELS = 160 * 120
# The most Gaussians a scaled budget reaches (an explicit, larger --strategy.max-gaussians stays as given):
# 40x the reference's 20k, ~0.75 GiB of parameters, gradients and Adam state (GAUSSIAN_BYTES).
MAX_SCALED_GAUSSIANS = 800_000
# The tracker's frame size (TracksConfig.max_pixels; the scene layer cannot read the tracker's config,
# tests/test_limits_budget.py holds the two equal).
TRACK_MAX_PIXELS = 76_800


def pixel_factor(width: int, height: int, downscale: int) -> float:
    """How many reference training views (``SPLAT_REFERENCE_PIXELS``) one ``width`` x ``height`` image
    at 1/``downscale`` holds; never below 1 (a smaller scene keeps the preset's counts)."""
    d = max(int(downscale), 1)
    return max(1.0, (width // d) * (height // d) / SPLAT_REFERENCE_PIXELS)


def scaled_count(count: int, width: int, height: int, downscale: int) -> int:
    """``count`` Gaussians (a start or a cap set for reference-size views) for training views of
    ``width`` x ``height`` at 1/``downscale``: ``count`` times :func:`pixel_factor`, at most
    ``MAX_SCALED_GAUSSIANS`` (or ``count`` when that is more); 0 (no cap) stays 0."""
    if count <= 0:
        return count
    scaled = math.ceil(count * pixel_factor(width, height, downscale))
    return max(count, min(scaled, MAX_SCALED_GAUSSIANS))


def track_factor(width: int, height: int, max_pixels: int = TRACK_MAX_PIXELS) -> int:
    """The k the tracker divides ``width`` x ``height`` frames by: the smallest that leaves at most
    ``max_pixels`` a frame (``max_pixels`` 0: 1), never below 8 pixels a side."""
    k = 1
    if max_pixels <= 0:
        return k
    while (width // k) * (height // k) > max_pixels and min(width, height) // (k + 1) >= 8:
        k += 1
    return k


@dataclass(frozen=True)
class FitMemory:
    """Estimated peak bytes of a fit's view- and Gaussian-sized arrays."""

    views: int
    width: int
    height: int
    downscale: int
    gaussians: int
    splat_bytes: int
    tracker_bytes: int

    @property
    def total(self) -> int:
        # The stages run one after the other: the peak is the larger of the two.
        return max(self.splat_bytes, self.tracker_bytes)


def estimate_fit_memory(
    scene: Scene,
    downscale: int,
    max_gaussians: int,
    splat: bool = True,
    tracks: bool = True,
    scaled: bool = True,
    track_pixels: int = TRACK_MAX_PIXELS,
) -> FitMemory:
    """The estimate for ``scene`` (its views at 1/downscale for the splat; for the tracker, its
    per-frame arrays at the tracker's size, ``track_pixels`` a frame at most, and the id maps it keeps at
    full size) with at most ``max_gaussians`` Gaussians (0, no cap: counted as 1 per training pixel),
    grown with the views' pixels as the splat grows it (:func:`scaled_count`) when ``scaled``; a stage
    that will not run (``splat``, ``tracks`` False) counts nothing."""
    frames = scene.frames
    views = len(frames)
    width = max(f.camera.width for f in frames)
    height = max(f.camera.height for f in frames)
    px = width * height
    px_small = (width // max(downscale, 1)) * (height // max(downscale, 1))
    if scaled:
        max_gaussians = scaled_count(max_gaussians, width, height, downscale)
    gaussians = max_gaussians if max_gaussians > 0 else views * px_small
    splat = splat * (
        views * px_small * VIEW_BYTES_PER_PX + px_small * RASTER_BYTES_PER_PX + gaussians * GAUSSIAN_BYTES
    )
    k = track_factor(width, height, track_pixels)
    px_track = (width // k) * (height // k)
    tracker = tracks * (views * px * 4 + px_track * TRACK_FRAME_BYTES_PER_PX + TRACK_MASKS * px_track * 4)
    return FitMemory(views, width, height, downscale, gaussians, int(splat), int(tracker))


def available_bytes() -> int:
    """Memory this process may still take (psutil's ``available``: free plus reclaimable caches)."""
    import psutil

    return int(psutil.virtual_memory().available)


def check_fit_memory(estimate: FitMemory, available: int | None = None) -> None:
    """Refuse a fit whose estimate exceeds ``HEADROOM`` of the available memory, naming what to lower:
    ``--downscale`` when the splat's views and Gaussians are the larger term, ``--views`` (fewer views,
    or smaller images) when the tracker's full-size views are."""
    avail = available_bytes() if available is None else available
    if estimate.total <= HEADROOM * avail:
        return
    e = estimate
    need = f"{e.total / GIB:.1f} GiB"
    have = f"{avail / GIB:.1f} GiB available"
    what = f"{e.views} views at {e.width}x{e.height}"
    if e.splat_bytes >= e.tracker_bytes:
        raise SaafError(
            "--downscale",
            f"the splat of {what} (1/{e.downscale}) with up to {e.gaussians} Gaussians needs about {need}, "
            f"{have}: raise --downscale, lower --splat.strategy.max-gaussians (it grows with the training"
            " views' pixels unless --no-splat.scale-to-pixels) or use fewer views",
        )
    raise SaafError(
        "--views",
        f"tracking {what} needs about {need}, {have}: use fewer views or smaller images",
    )


# The splat stage's default Gaussian budget (saaf.splat.fit.SplatConfig's strategy): the scene layer sits
# below the splat's and cannot read it; tests/test_track_room.py holds the two equal.
DEFAULT_MAX_GAUSSIANS = 20_000


def memory_note(scene: Scene, max_gaussians: int = DEFAULT_MAX_GAUSSIANS) -> str:
    """One line for ``saaf scene check``: what a fit with the splat's default Gaussian budget would need,
    against what this machine has (a warning that fit would refuse it, when it would)."""
    est = estimate_fit_memory(scene, scene.downscale, max_gaussians)
    avail = available_bytes()
    line = (
        f"memory: a fit of {est.views} views at {est.width}x{est.height} needs about"
        f" {est.total / GIB:.2f} GiB "
        f"for its view- and Gaussian-sized arrays ({avail / GIB:.1f} GiB available)"
    )
    try:
        check_fit_memory(est, avail)
    except SaafError as e:
        return f"{line}; saaf fit would refuse it: {e}"
    return line
