"""The two backend interfaces of the tracker, and the per-frame data they read.

A *segmenter* turns one frame into class-agnostic candidate masks; a *propagator* carries tracked masks
from frames already tracked to another frame. The tracking loop (``saaf.tracks.loop``) strings them into the
paper's loop and knows nothing about how either works.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections import OrderedDict
from collections.abc import Callable, Mapping

import numpy as np

from saaf.errors import SaafError
from saaf.scene.camera import Camera
from saaf.scene.scene import Scene

# {track_id: [H, W] bool mask}
Masks = dict[int, np.ndarray]


class FrameData:
    """Images, depth maps and cameras of a scene's frames, loaded on demand and cached (LRU).

    ``depth_fn(i) -> [H, W] float32 metres (0 = unknown) | None`` overrides the scene's depth maps (e.g.
    depth rendered from the fitted splat for scenes without depth). Nothing here reads ground truth.
    """

    def __init__(
        self,
        scene: Scene,
        depth_fn: Callable[[int], np.ndarray | None] | None = None,
        cache_size: int = 16,
    ) -> None:
        self.scene = scene
        self._depth_fn = depth_fn if depth_fn is not None else scene.load_depth
        self._cache: OrderedDict[tuple[str, int], np.ndarray | None] = OrderedDict()
        self._cache_size = cache_size

    def _cached(self, kind: str, i: int, load: Callable[[int], np.ndarray | None]) -> np.ndarray | None:
        key = (kind, i)
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        value = load(i)
        self._cache[key] = value
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return value

    def camera(self, i: int) -> Camera:
        return self.scene.frames[i].camera

    def image(self, i: int) -> np.ndarray:
        """[H, W, 3] float32 RGB in [0, 1]."""
        return self._cached("image", i, self.scene.load_image)

    def depth(self, i: int) -> np.ndarray | None:
        """[H, W] float32 z-depth in metres (0 = unknown), or None."""
        return self._cached("depth", i, self._depth_fn)

    def require_depth(self, i: int) -> np.ndarray:
        d = self.depth(i)
        if d is None:
            raise SaafError(self.scene.frames[i].name, "no depth for this frame: run saaf splat first")
        return d


class ScaledFrames(FrameData):
    """A scene's frames at 1/``factor`` of their size (integer ``factor``): images averaged over each
    ``factor`` x ``factor`` block, depth sampled at the block's centre pixel (an average would put points
    between an object and what is behind it), cameras scaled to match. What the tracker reads when it
    works below the images' resolution (``TracksConfig.max_pixels``); ``factor`` 1 is the scene's own."""

    def __init__(
        self,
        scene: Scene,
        factor: int,
        depth_fn: Callable[[int], np.ndarray | None] | None = None,
        cache_size: int = 16,
    ) -> None:
        super().__init__(scene, depth_fn, cache_size)
        self.factor = int(factor)

    def camera(self, i: int) -> Camera:
        cam = self.scene.frames[i].camera
        k = self.factor
        if k == 1:
            return cam
        K = cam.K.copy()
        K[:2] /= k
        w, h = cam.width // k, cam.height // k
        return Camera(K=K, w2c=cam.w2c.copy(), width=w, height=h, dist=cam.dist.copy(), model=cam.model)

    def image(self, i: int) -> np.ndarray:
        return self._cached("image", i, lambda j: block_mean(self.scene.load_image(j), self.factor))

    def depth(self, i: int) -> np.ndarray | None:
        def load(j: int) -> np.ndarray | None:
            d = self._depth_fn(j)
            return None if d is None else block_centre(d, self.factor)

        return self._cached("depth", i, load)


def block_mean(img: np.ndarray, k: int) -> np.ndarray:
    """[H // k, W // k, ...] mean of each k x k block of ``img`` (the last rows / columns that do not fill
    a block are dropped)."""
    if k == 1:
        return img
    h, w = img.shape[0] // k * k, img.shape[1] // k * k
    x = img[:h, :w]
    return x.reshape(h // k, k, w // k, k, *x.shape[2:]).mean(axis=(1, 3)).astype(img.dtype)


def block_centre(a: np.ndarray, k: int) -> np.ndarray:
    """[H // k, W // k] sample of ``a`` at each k x k block's centre pixel (row and column ``k // 2``)."""
    if k == 1:
        return a
    h, w = a.shape[0] // k * k, a.shape[1] // k * k
    return np.ascontiguousarray(a[k // 2 : h : k, k // 2 : w : k])


def upsample_ids(ids: np.ndarray, k: int, height: int, width: int) -> np.ndarray:
    """[height, width] id map from one at 1/k of it (:class:`ScaledFrames`): each id repeated over its
    k x k block, the rows / columns no block covered taking the nearest block's."""
    if k == 1 and ids.shape == (height, width):
        return ids
    up = np.repeat(np.repeat(ids, k, axis=0), k, axis=1)[:height, :width]
    pad = ((0, height - up.shape[0]), (0, width - up.shape[1]))
    return np.pad(up, pad, mode="edge") if any(p[1] for p in pad) else up


class Segmenter(ABC):
    """Class-agnostic mask proposals for one frame."""

    name: str = "segmenter"

    @abstractmethod
    def propose(
        self, image: np.ndarray, depth: np.ndarray | None = None, camera: Camera | None = None
    ) -> list[np.ndarray]:
        """Candidate object masks of one frame.

        image: [H, W, 3] float32 in [0, 1]; depth: [H, W] metres (0 = unknown) or None; camera: the frame's
        camera (backends that reason in 3D need it). Returns non-overlapping [H, W] bool masks, largest
        first; an empty list when nothing was found.
        """


class Propagator(ABC):
    """Carries tracked masks from already-tracked frames to another frame."""

    name: str = "propagator"

    def start(self, order: list[int]) -> None:  # noqa: B027 - optional hook, most backends need nothing
        """Called once with the frame order before tracking starts (video backends build a session)."""

    @abstractmethod
    def propagate(self, sources: Mapping[int, Masks], target: int) -> Masks:
        """Masks of the tracks at frame ``target``.

        sources: {source frame index: {track_id: [H, W] bool mask}}, most trusted source first (the
        tracker passes the previous frames of its order, the latest first). Returns {track_id: [H, W] bool}
        in the target frame for the tracks found there (tracks not seen are left out); masks do not
        overlap.
        """
