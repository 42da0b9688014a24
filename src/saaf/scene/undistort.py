"""Lens undistortion: a distorted capture (a phone through COLMAP) is served to every stage as pinhole views.

The rasterizer, the reprojection check, tracking and the field all assume pinhole cameras, so a frame whose
camera has distortion (OPENCV, SIMPLE_RADIAL, RADIAL, FULL_OPENCV, OPENCV_FISHEYE) is given the pinhole
camera of the same size that OpenCV's ``getOptimalNewCameraMatrix(alpha=0)`` (``fisheye.
estimateNewCameraMatrixForUndistortRectify(balance=0)`` for a fisheye) chooses: every pixel of it sees
the scene, none is left black. Its pixels are remapped once per file: images bilinearly, depth and
instance maps by the nearest source pixel (ids never blend, depths never average across an edge). The
results are cached under ``<cache>/undistorted/`` (``$SAAF_CACHE`` or ``~/.cache/saaf``), keyed by the
source file's contents, the camera and the kind of map, written atomically and reused by every later read,
stage and run. The reader keeps the cameras as the files were taken (``load_scene``);
``saaf.scene.load.undistort_scene`` is what ``SceneSpec.load`` (every stage of a run) applies.
"""

from __future__ import annotations

import hashlib
import io
import logging
from functools import lru_cache
from pathlib import Path

import numpy as np

from saaf.errors import SaafError
from saaf.io import cache_root, file_hash, read_image, write_bytes
from saaf.scene.camera import Camera

log = logging.getLogger(__name__)

# Bumped when the remapping changes, so that cached pixels of an older one are never served.
VERSION = 1
# Kinds of file and how they are resampled.
NEAREST = ("depth", "instance")
_HASHES: dict[tuple[str, int, int], str] = {}
_WARNED: set[str] = set()


def cache_folder() -> Path:
    """Where undistorted pixels are kept: ``<cache>/undistorted``."""
    return cache_root() / "undistorted"


def _opencv_k(cam: Camera) -> np.ndarray:
    """K with OpenCV's pixel convention (centres at integers; saaf's sit at +0.5)."""
    K = np.asarray(cam.K, np.float64).copy()
    K[:2, 2] -= 0.5
    return K


def _lens_key(cam: Camera) -> tuple:
    return (cam.model, cam.width, cam.height, *np.asarray(cam.K, float).ravel(), *np.asarray(cam.dist, float))


def pinhole(cam: Camera, where: str | Path = "camera") -> Camera:
    """The pinhole camera (same pose and size, no distortion) that ``cam``'s images are undistorted into.

    A SaafError naming ``where`` when the coefficients cannot be undistorted (OpenCV finds no finite,
    positive focal length for them: a sign slip or a unit error in the cameras file).
    """
    if not cam.distorted:
        return cam
    K = _new_k(_lens_key(cam))
    if K is None:
        coeffs = " ".join(f"{v:g}" for v in cam.dist)
        raise SaafError(
            where,
            f"{cam.model} distortion ({coeffs}) cannot be undistorted: no pinhole camera of "
            f"{cam.width}x{cam.height} sees the whole image through it; check the coefficients",
        )
    return Camera(K=K, w2c=np.asarray(cam.w2c).copy(), width=cam.width, height=cam.height)


def _camera(key: tuple) -> Camera:
    model, w, h, *rest = key
    K, dist = np.array(rest[:9]).reshape(3, 3), np.array(rest[9:])
    return Camera(K=K, w2c=np.eye(4), width=w, height=h, dist=dist, model=model)


@lru_cache(maxsize=64)
def _new_k(key: tuple) -> np.ndarray | None:
    import cv2

    cam = _camera(key)
    K, size = _opencv_k(cam), (cam.width, cam.height)
    D = np.asarray(cam.dist, np.float64)
    with np.errstate(all="ignore"):
        if cam.fisheye:
            new = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(
                K, D.reshape(4, 1), size, np.eye(3), balance=0.0, new_size=size
            )
        else:
            new, _roi = cv2.getOptimalNewCameraMatrix(K, D, size, 0.0, size)
    new = np.asarray(new, np.float64)
    if not (_fold_free(cam) and np.all(np.isfinite(new)) and new[0, 0] > 0 and new[1, 1] > 0):
        return None
    new[:2, 2] += 0.5
    return new


def _fold_free(cam: Camera) -> bool:
    """True when the lens maps radii one-to-one out to the image's corners: a model that folds over
    (k1 = -9 in a cameras file) has no inverse there, and OpenCV would undistort it into garbage."""
    corners = np.array([[0, 0], [cam.width, 0], [0, cam.height], [cam.width, cam.height]], float)
    reach = np.hypot((corners[:, 0] - cam.cx) / cam.fx, (corners[:, 1] - cam.cy) / cam.fy).max()
    k = np.asarray(cam.dist, np.float64)
    if cam.fisheye:
        t = np.linspace(0.0, 0.4999 * np.pi, 20_000)  # the ray's angle; the distorted radius is theta_d
        t2 = t * t
        f = t * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))
    else:
        c = np.zeros(8)
        c[: len(k)] = k
        r = np.linspace(0.0, max(10.0 * reach, 5.0), 20_000)
        r2 = r * r
        with np.errstate(all="ignore"):
            radial = (1 + r2 * (c[0] + r2 * (c[1] + r2 * c[4]))) / (1 + r2 * (c[5] + r2 * (c[6] + r2 * c[7])))
        f = r * radial
    beyond = np.nonzero(~(f < reach))[0]  # the first radius that reaches the corners (NaN counts)
    if len(beyond) == 0:
        return False
    upto = f[: beyond[0] + 1]
    return bool(np.all(np.isfinite(upto)) and np.all(np.diff(upto) > 0))


@lru_cache(maxsize=8)
def _maps(lens_key: tuple, new_k: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Source pixel coordinates (OpenCV convention) [H, W] float32 of every pixel of the pinhole view."""
    import cv2

    cam = _camera(lens_key)
    K, size = _opencv_k(cam), (cam.width, cam.height)
    P = np.array(new_k, np.float64).reshape(3, 3).copy()
    P[:2, 2] -= 0.5
    D = np.asarray(cam.dist, np.float64)
    if cam.fisheye:
        mx, my = cv2.fisheye.initUndistortRectifyMap(K, D.reshape(4, 1), np.eye(3), P, size, cv2.CV_32FC1)
    else:
        mx, my = cv2.initUndistortRectifyMap(K, D, np.eye(3), P, size, cv2.CV_32FC1)
    return mx, my


def remap(array: np.ndarray, lens: Camera, view: Camera, kind: str) -> np.ndarray:
    """``array`` (pixels as taken through ``lens``) resampled into the pinhole ``view``.

    Images are interpolated bilinearly (edges replicated); depth and instance maps take the nearest source
    pixel, so no id or depth is ever blended; depth outside the source is 0 (unknown).
    """
    import cv2

    mx, my = _maps(_lens_key(lens), tuple(np.asarray(view.K, float).ravel()))
    if kind in NEAREST:
        h, w = array.shape[:2]
        ix, iy = np.floor(mx + 0.5).astype(np.int64), np.floor(my + 0.5).astype(np.int64)
        inside = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
        out = array[np.clip(iy, 0, h - 1), np.clip(ix, 0, w - 1)]
        if kind == "depth":
            out[~inside] = 0
        return out
    if array.dtype in (np.uint8, np.uint16, np.float32):
        return cv2.remap(array, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    lin = cv2.remap(array.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.round(lin).astype(array.dtype)


def _content_hash(path: Path) -> str:
    """sha1 of a file, remembered while its size and mtime stay the same (stages read a frame many times)."""
    st = path.stat()
    key = (str(path), st.st_size, st.st_mtime_ns)
    if key not in _HASHES:
        _HASHES[key] = file_hash(path)
    return _HASHES[key]


def cache_path(path: Path, lens: Camera, view: Camera, kind: str) -> Path:
    """The cache file of ``path`` undistorted from ``lens`` into ``view`` (content-addressed)."""
    h = hashlib.sha1(repr((VERSION, kind, _content_hash(path), _lens_key(lens), _lens_key(view))).encode())
    digest = h.hexdigest()
    return cache_folder() / digest[:2] / f"{path.stem}-{kind}-{digest}"


def _encode(array: np.ndarray) -> tuple[str, bytes]:
    import cv2

    if array.dtype in (np.uint8, np.uint16):
        # OpenCV swaps the channel order when it writes and back when it reads: the round trip is exact.
        ok, buf = cv2.imencode(".png", array)
        if ok:
            return ".png", buf.tobytes()
    out = io.BytesIO()
    np.save(out, array, allow_pickle=False)
    return ".npy", out.getvalue()


def _decode(path: Path) -> np.ndarray | None:
    import cv2

    try:
        data = path.read_bytes()
        if path.suffix == ".npy":
            return np.load(io.BytesIO(data), allow_pickle=False)
        return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    except (OSError, ValueError):
        return None


def undistorted_pixels(path: Path, lens: Camera, view: Camera, kind: str) -> np.ndarray:
    """The pixels of ``path`` (an image, depth or instance file taken through ``lens``) as the pinhole
    ``view`` sees them: from the cache when they were undistorted before, else undistorted and cached."""
    stem = cache_path(path, lens, view, kind)
    for ext in (".png", ".npy"):
        cached = stem.with_name(stem.name + ext)
        if cached.is_file():
            arr = _decode(cached)
            if arr is not None and arr.shape[:2] == (view.height, view.width):
                return arr
    src = read_image(path)
    h, w = src.shape[:2]
    if (w, h) != (lens.width, lens.height):
        raise SaafError(path, f"size {w}x{h} does not match the intrinsics {lens.width}x{lens.height}")
    out = np.ascontiguousarray(remap(src, lens, view, kind))
    ext, data = _encode(out)
    try:
        stem.parent.mkdir(parents=True, exist_ok=True)
        write_bytes(stem.with_name(stem.name + ext), data)
    except OSError as e:  # a read-only cache: serve the pixels, undistorting them again on the next read
        if str(stem.parent) not in _WARNED:
            _WARNED.add(str(stem.parent))
            log.warning("note: cannot cache undistorted frames in %s (%s)", stem.parent, e)
    return out
