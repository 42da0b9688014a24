"""How much memory a fit of a scene needs, estimated before any stage runs, and the refusal when the machine
has less: one error naming the option to lower, instead of an out-of-memory kill minutes into a stage.

The estimate counts the arrays that grow with views x pixels and with the Gaussian budget (the largest
terms; model weights and the interpreter are not counted):

- the splat's training views: every train view at 1/downscale, RGB float32, held for the whole fit, plus
  the rasteriser's per-pixel buffers of one view;
- the Gaussians: parameters, their gradients and two Adam moments (59 floats each);
- the tracker: the id map of every tracked view (int32, kept to the end of the loop), the per-frame
  arrays of one proposal step (back-projected points, normals, the pixel graph, distance transforms:
  about ``TRACK_FRAME_BYTES_PER_PX``) and the float32 proposal and track mask matrices of one
  association step (``TRACK_MASKS`` masks).
"""

from __future__ import annotations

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
    scene: Scene, downscale: int, max_gaussians: int, splat: bool = True, tracks: bool = True
) -> FitMemory:
    """The estimate for ``scene`` (its views at their full size for the tracker, at 1/downscale for the
    splat) with at most ``max_gaussians`` Gaussians (0, no cap: counted as 1 per training pixel); a stage
    that will not run (``splat``, ``tracks`` False) counts nothing."""
    frames = scene.frames
    views = len(frames)
    width = max(f.camera.width for f in frames)
    height = max(f.camera.height for f in frames)
    px = width * height
    px_small = (width // max(downscale, 1)) * (height // max(downscale, 1))
    gaussians = max_gaussians if max_gaussians > 0 else views * px_small
    splat = splat * (
        views * px_small * VIEW_BYTES_PER_PX + px_small * RASTER_BYTES_PER_PX + gaussians * GAUSSIAN_BYTES
    )
    tracker = tracks * (views * px * 4 + px * TRACK_FRAME_BYTES_PER_PX + TRACK_MASKS * px * 4)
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
            f"{have}: raise --downscale, lower --splat.strategy.max-gaussians or use fewer views",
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
