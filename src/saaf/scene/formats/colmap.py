"""COLMAP sparse models (``cameras``, ``images``, ``points3D``) in text and binary form.

The binary reader and writer are written by hand with ``struct`` (pycolmap would be a large dependency for
it). The layouts follow COLMAP's reconstruction I/O (and its ``scripts/python/read_write_model.py``):
little-endian, ``uint64`` counts, ``double`` parameters. Cameras with lens distortion are read as they
are; ``saaf.scene.undistort`` serves them to the stages as pinhole views.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import numpy as np
from scipy.spatial.transform import Rotation

from saaf.errors import SaafError
from saaf.io import atomic_path, write_text
from saaf.scene.camera import Camera, is_rotation
from saaf.scene.formats.transforms import resolve_path
from saaf.scene.scene import Frame, Scene

# model name -> (COLMAP model id, number of parameters); only the models saaf can use.
CAMERA_MODELS: dict[str, tuple[int, int]] = {
    "SIMPLE_PINHOLE": (0, 3),
    "PINHOLE": (1, 4),
    "SIMPLE_RADIAL": (2, 4),
    "RADIAL": (3, 5),
    "OPENCV": (4, 8),
    "OPENCV_FISHEYE": (5, 8),
    "FULL_OPENCV": (6, 12),
}
MODEL_BY_ID = {mid: name for name, (mid, _) in CAMERA_MODELS.items()}
# COLMAP's full list, only to name an unsupported model in the error message.
_OTHER_MODEL_IDS = {
    7: "FOV",
    8: "SIMPLE_RADIAL_FISHEYE",
    9: "RADIAL_FISHEYE",
    10: "THIN_PRISM_FISHEYE",
}


@dataclass
class ColmapCamera:
    """One entry of ``cameras.txt``: ``params`` in COLMAP's order for ``model``."""

    id: int
    model: str
    width: int
    height: int
    params: np.ndarray

    def intrinsics(self) -> tuple[np.ndarray, np.ndarray]:
        """K [3, 3] and the distortion in OpenCV's order (``Camera.dist``): [4] k1 k2 p1 p2, [8] k1 k2 p1
        p2 k3 k4 k5 k6 for FULL_OPENCV, [4] k1 k2 k3 k4 for OPENCV_FISHEYE."""
        p = self.params
        dist = np.zeros(4)
        if self.model == "SIMPLE_PINHOLE":
            fx = fy = p[0]
            cx, cy = p[1], p[2]
        elif self.model == "PINHOLE":
            fx, fy, cx, cy = p[:4]
        elif self.model == "SIMPLE_RADIAL":
            fx = fy = p[0]
            cx, cy = p[1], p[2]
            dist[0] = p[3]
        elif self.model == "RADIAL":
            fx = fy = p[0]
            cx, cy = p[1], p[2]
            dist[:2] = p[3:5]
        else:  # OPENCV, OPENCV_FISHEYE, FULL_OPENCV: fx fy cx cy and the coefficients in OpenCV's order
            fx, fy, cx, cy = p[:4]
            dist = p[4:].copy()
        return Camera.intrinsics(float(fx), float(fy), float(cx), float(cy)), dist


@dataclass
class ColmapImage:
    """One entry of ``images.txt``: world-to-camera rotation as quaternion (w, x, y, z) and translation."""

    id: int
    qvec: np.ndarray
    tvec: np.ndarray
    camera_id: int
    name: str

    @property
    def w2c(self) -> np.ndarray:
        """[4, 4] world-to-camera, OpenCV axes."""
        T = np.eye(4)
        T[:3, :3] = qvec_to_rotmat(self.qvec)
        T[:3, 3] = self.tvec
        return T


@dataclass
class ColmapModel:
    """A sparse model: cameras by id, images by id, points [P, 3] float64 and colours [P, 3] uint8."""

    cameras: dict[int, ColmapCamera]
    images: dict[int, ColmapImage]
    points_xyz: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    points_rgb: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint8))
    path: Path = Path(".")
    binary: bool = False


def qvec_to_rotmat(qvec: np.ndarray) -> np.ndarray:
    """[3, 3] rotation of a quaternion (w, x, y, z); it is normalised first, as COLMAP does."""
    q = np.asarray(qvec, np.float64)
    return Rotation.from_quat(q, scalar_first=True).as_matrix()


def rotmat_to_qvec(R: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z) with w >= 0 of a [3, 3] rotation."""
    q = Rotation.from_matrix(np.asarray(R, np.float64)).as_quat(scalar_first=True)
    return -q if q[0] < 0 else q


def find_sparse_dir(root: Path) -> Path | None:
    """``root/sparse/0`` or ``root/sparse`` when it holds a model (cameras and images), else None."""
    for d in (root / "sparse" / "0", root / "sparse"):
        for ext in (".bin", ".txt"):
            if (d / f"cameras{ext}").is_file() and (d / f"images{ext}").is_file():
                return d
    return None


def read_model(sparse_dir: str | Path) -> ColmapModel:
    """Read a COLMAP model folder, binary when ``cameras.bin`` and ``images.bin`` exist, else text.

    ``points3D`` is optional. Every malformed entry raises a SaafError naming the file.
    """
    d = Path(sparse_dir)
    binary = (d / "cameras.bin").is_file() and (d / "images.bin").is_file()
    ext = ".bin" if binary else ".txt"
    for name in ("cameras", "images"):
        if not (d / f"{name}{ext}").is_file():
            raise SaafError(d / f"{name}{ext}", "COLMAP model file not found")
    read_cams, read_imgs, read_pts = (
        (_read_cameras_bin, _read_images_bin, _read_points_bin)
        if binary
        else (_read_cameras_txt, _read_images_txt, _read_points_txt)
    )
    cameras = _guard(d / f"cameras{ext}", read_cams)
    images = _guard(d / f"images{ext}", read_imgs)
    pts_path = d / f"points3D{ext}"
    xyz, rgb = (
        _guard(pts_path, read_pts) if pts_path.is_file() else (np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    )
    for img in images.values():
        if img.camera_id not in cameras:
            raise SaafError(
                d / f"images{ext}", f"image {img.id} ({img.name}) uses unknown camera {img.camera_id}"
            )
    return ColmapModel(cameras, images, xyz, rgb, d, binary)


def _guard(path: Path, reader):
    """Run a reader, turning truncated or garbled content into one SaafError naming the file."""
    try:
        return reader(path)
    except SaafError:
        raise
    except (struct.error, ValueError, IndexError, UnicodeDecodeError, OverflowError) as e:
        raise SaafError(path, f"malformed COLMAP model file ({e})") from None


def _camera(
    path: Path, cam_id: int, model: str, width: int, height: int, params: list[float]
) -> ColmapCamera:
    if model not in CAMERA_MODELS:
        supported = ", ".join(CAMERA_MODELS)
        raise SaafError(path, f"camera {cam_id}: model {model} is not supported (supported: {supported})")
    n = CAMERA_MODELS[model][1]
    if len(params) != n:
        raise SaafError(path, f"camera {cam_id}: model {model} needs {n} parameters, got {len(params)}")
    return ColmapCamera(cam_id, model, int(width), int(height), np.asarray(params, np.float64))


def _data_lines(path: Path) -> list[str]:
    """Lines of a COLMAP text file with comments removed (blank lines kept: images.txt needs them)."""
    return [ln.rstrip("\n") for ln in path.read_text(encoding="utf-8").splitlines() if not ln.startswith("#")]


def _read_cameras_txt(path: Path) -> dict[int, ColmapCamera]:
    cams = {}
    for ln in _data_lines(path):
        el = ln.split()
        if not el:
            continue
        cam_id = int(el[0])
        cams[cam_id] = _camera(path, cam_id, el[1], int(el[2]), int(el[3]), [float(x) for x in el[4:]])
    return cams


def _read_images_txt(path: Path) -> dict[int, ColmapImage]:
    lines = _data_lines(path)
    images = {}
    i = 0
    while i < len(lines):
        ln = lines[i].strip()
        i += 1
        if not ln:
            continue
        el = ln.split(maxsplit=9)
        if len(el) < 10:
            raise SaafError(
                path, f"image line needs 10 fields (IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME): {ln!r}"
            )
        img_id = int(el[0])
        images[img_id] = ColmapImage(
            img_id,
            np.array([float(x) for x in el[1:5]]),
            np.array([float(x) for x in el[5:8]]),
            int(el[8]),
            el[9],
        )
        i += 1  # the POINTS2D line that follows every image line (saaf does not use the keypoints)
    return images


def _read_points_txt(path: Path) -> tuple[np.ndarray, np.ndarray]:
    xyz, rgb = [], []
    for ln in _data_lines(path):
        el = ln.split()
        if not el:
            continue
        if len(el) < 7:
            raise SaafError(path, f"point line needs POINT3D_ID X Y Z R G B ...: {ln[:80]!r}")
        p, c = [float(x) for x in el[1:4]], [int(x) for x in el[4:7]]
        if not all(np.isfinite(p)):
            raise SaafError(path, f"point {el[0]}: coordinates must be finite, got {el[1:4]}")
        if not all(0 <= v <= 255 for v in c):
            raise SaafError(path, f"point {el[0]}: colour must be 0..255 per channel, got {el[4:7]}")
        xyz.append(p)
        rgb.append(c)
    return np.asarray(xyz, np.float64).reshape(-1, 3), np.asarray(rgb, np.uint8).reshape(-1, 3)


def _unpack(f: BinaryIO, fmt: str) -> tuple:
    fmt = "<" + fmt
    n = struct.calcsize(fmt)
    data = f.read(n)
    if len(data) != n:
        raise struct.error(f"file ends early (wanted {n} more bytes)")
    return struct.unpack(fmt, data)


def _read_cameras_bin(path: Path) -> dict[int, ColmapCamera]:
    cams = {}
    with open(path, "rb") as f:
        (count,) = _unpack(f, "Q")
        _check_count(path, f, count, struct.calcsize("<iiQQ") + 3 * 8, "cameras")
        for _ in range(count):
            cam_id, model_id, width, height = _unpack(f, "iiQQ")
            if model_id not in MODEL_BY_ID:
                name = _OTHER_MODEL_IDS.get(model_id, f"id {model_id}")
                supported = ", ".join(CAMERA_MODELS)
                raise SaafError(
                    path, f"camera {cam_id}: model {name} is not supported (supported: {supported})"
                )
            model = MODEL_BY_ID[model_id]
            params = _unpack(f, "d" * CAMERA_MODELS[model][1])
            cams[cam_id] = _camera(path, cam_id, model, width, height, list(params))
    return cams


def _read_images_bin(path: Path) -> dict[int, ColmapImage]:
    images = {}
    with open(path, "rb") as f:
        (count,) = _unpack(f, "Q")
        _check_count(path, f, count, struct.calcsize("<idddddddi") + 1 + 8, "images")
        for _ in range(count):
            img_id, qw, qx, qy, qz, tx, ty, tz, cam_id = _unpack(f, "idddddddi")
            name = bytearray()
            while (c := f.read(1)) != b"\x00":
                if not c:
                    raise struct.error("file ends inside an image name")
                name += c
            (n_points2d,) = _unpack(f, "Q")
            f.seek(n_points2d * 24, os.SEEK_CUR)  # x, y (double) and point3D id (int64) per keypoint
            images[img_id] = ColmapImage(
                img_id, np.array([qw, qx, qy, qz]), np.array([tx, ty, tz]), cam_id, name.decode("utf-8")
            )
    return images


# Bytes of one points3D.bin record without its track: id, xyz, rgb, error, track length.
_POINT_RECORD = struct.calcsize("<QdddBBBdQ")


def _check_count(path: Path, f: BinaryIO, count: int, min_record: int, what: str) -> None:
    """A header count the rest of the file cannot hold is refused before anything is allocated for it
    (a garbled count of 10^12 points once asked for terabytes)."""
    left = os.fstat(f.fileno()).st_size - f.tell()
    if count * min_record > left:
        raise SaafError(
            path, f"claims {count} {what} but its {left} remaining bytes hold at most {left // min_record}"
        )


def _read_points_bin(path: Path) -> tuple[np.ndarray, np.ndarray]:
    with open(path, "rb") as f:
        (count,) = _unpack(f, "Q")
        _check_count(path, f, count, _POINT_RECORD, "points")
        xyz = np.empty((count, 3), np.float64)
        rgb = np.empty((count, 3), np.uint8)
        for k in range(count):
            _pid, x, y, z, r, g, b, _err, track_len = _unpack(f, "QdddBBBdQ")
            xyz[k] = (x, y, z)
            rgb[k] = (r, g, b)
            f.seek(track_len * 8, os.SEEK_CUR)  # (image id, point2D index) as two int32 per observation
    return xyz, rgb


def write_model(model: ColmapModel, sparse_dir: str | Path, binary: bool = False) -> Path:
    """Write ``cameras``, ``images`` (without keypoints) and ``points3D`` into ``sparse_dir``, atomically."""
    d = Path(sparse_dir)
    d.mkdir(parents=True, exist_ok=True)
    if binary:
        _write_bin(model, d)
    else:
        _write_txt(model, d)
    return d


def _fmt(x: float) -> str:
    return repr(float(x))  # shortest text that reads back to the same double


def _write_txt(model: ColmapModel, d: Path) -> None:
    cams = [
        "# Camera list with one line of data per camera:",
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
    ]
    cams.append(f"# Number of cameras: {len(model.cameras)}")
    for c in model.cameras.values():
        cams.append(" ".join([str(c.id), c.model, str(c.width), str(c.height), *map(_fmt, c.params)]))
    write_text(d / "cameras.txt", "\n".join(cams) + "\n")

    imgs = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
        f"# Number of images: {len(model.images)}, mean observations per image: 0",
    ]
    for im in model.images.values():
        imgs.append(
            " ".join([str(im.id), *map(_fmt, im.qvec), *map(_fmt, im.tvec), str(im.camera_id), im.name])
        )
        imgs.append("")
    write_text(d / "images.txt", "\n".join(imgs) + "\n")

    pts = [
        "# 3D point list with one line of data per point:",
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
        f"# Number of points: {len(model.points_xyz)}, mean track length: 0",
    ]
    for k, (p, c) in enumerate(zip(model.points_xyz, model.points_rgb, strict=True)):
        pts.append(" ".join([str(k + 1), *map(_fmt, p), *(str(int(v)) for v in c), "0"]))
    write_text(d / "points3D.txt", "\n".join(pts) + "\n")


def _write_bin(model: ColmapModel, d: Path) -> None:
    with atomic_path(d / "cameras.bin") as tmp, open(tmp, "wb") as f:
        f.write(struct.pack("<Q", len(model.cameras)))
        for c in model.cameras.values():
            mid, n = CAMERA_MODELS[c.model]
            f.write(struct.pack("<iiQQ", c.id, mid, c.width, c.height))
            f.write(struct.pack("<" + "d" * n, *c.params))
    with atomic_path(d / "images.bin") as tmp, open(tmp, "wb") as f:
        f.write(struct.pack("<Q", len(model.images)))
        for im in model.images.values():
            f.write(struct.pack("<idddddddi", im.id, *im.qvec, *im.tvec, im.camera_id))
            f.write(im.name.encode("utf-8") + b"\x00")
            f.write(struct.pack("<Q", 0))
    with atomic_path(d / "points3D.bin") as tmp, open(tmp, "wb") as f:
        f.write(struct.pack("<Q", len(model.points_xyz)))
        for k, (p, c) in enumerate(zip(model.points_xyz, model.points_rgb, strict=True)):
            f.write(struct.pack("<QdddBBBdQ", k + 1, *p, *(int(v) for v in c), 0.0, 0))


def model_cameras(model: ColmapModel) -> list[tuple[str, Camera]]:
    """(image NAME, Camera) for every image of the model, sorted by name (COLMAP ids are arbitrary)."""
    where = model.path / ("images.bin" if model.binary else "images.txt")
    out = []
    for im in sorted(model.images.values(), key=lambda im: im.name):
        finite = np.all(np.isfinite(im.qvec)) and np.all(np.isfinite(im.tvec))
        if not finite or np.linalg.norm(im.qvec) < 1e-12:  # scipy raises on a zero quaternion
            raise SaafError(
                where, f"image {im.id} ({im.name}): pose needs a finite, non-zero quaternion and translation"
            )
        R = qvec_to_rotmat(im.qvec)
        if not is_rotation(R):
            raise SaafError(
                where, f"image {im.id} ({im.name}): pose is not a finite rotation and translation"
            )
        cam = model.cameras[im.camera_id]
        K, dist = cam.intrinsics()
        camera = Camera(K=K, w2c=im.w2c, width=cam.width, height=cam.height, dist=dist, model=cam.model)
        out.append((im.name, camera))
    return out


def model_from_cameras(
    named: list[tuple[str, Camera]],
    points_xyz: np.ndarray | None = None,
    points_rgb: np.ndarray | None = None,
) -> ColmapModel:
    """A model for (image NAME, Camera) pairs: one COLMAP camera per distinct intrinsics.

    PINHOLE when a camera has no distortion; else OPENCV_FISHEYE for a fisheye, FULL_OPENCV when it has
    k3..k6, OPENCV otherwise (SIMPLE_RADIAL and RADIAL are OPENCV cameras with fx = fy).
    """
    cameras: dict[int, ColmapCamera] = {}
    key_to_id: dict[tuple, int] = {}
    images: dict[int, ColmapImage] = {}
    for k, (name, cam) in enumerate(named):
        dist = np.asarray(cam.dist, np.float64)
        if cam.fisheye and cam.distorted:
            model, params = "OPENCV_FISHEYE", [cam.fx, cam.fy, cam.cx, cam.cy, *dist]
        elif np.any(dist[4:] != 0):
            full = np.zeros(8)
            full[: len(dist)] = dist
            model, params = "FULL_OPENCV", [cam.fx, cam.fy, cam.cx, cam.cy, *full]
        elif cam.distorted:
            model, params = "OPENCV", [cam.fx, cam.fy, cam.cx, cam.cy, *dist[:4]]
        else:
            model, params = "PINHOLE", [cam.fx, cam.fy, cam.cx, cam.cy]
        key = (model, cam.width, cam.height, *params)
        if key not in key_to_id:
            key_to_id[key] = len(key_to_id) + 1
            cid = key_to_id[key]
            cameras[cid] = ColmapCamera(cid, model, cam.width, cam.height, np.asarray(params, np.float64))
        images[k + 1] = ColmapImage(
            k + 1, rotmat_to_qvec(cam.w2c[:3, :3]), cam.w2c[:3, 3].copy(), key_to_id[key], name
        )
    xyz = np.zeros((0, 3)) if points_xyz is None else np.asarray(points_xyz, np.float64).reshape(-1, 3)
    rgb = np.zeros((len(xyz), 3), np.uint8) if points_rgb is None else np.asarray(points_rgb, np.uint8)
    return ColmapModel(cameras, images, xyz, rgb.reshape(-1, 3))


def read_colmap_scene(root: Path, sparse_dir: Path, background: tuple[float, float, float]) -> Scene:
    """A scene from a COLMAP model: images under ``root/images/NAME``, depth and instance maps found by
    image stem in ``root/depth`` and ``root/instance`` (millimetre depth), points from ``points3D``."""
    model = read_model(sparse_dir)
    images_file = model.path / ("images.bin" if model.binary else "images.txt")
    if not model.images:
        raise SaafError(images_file, "the model has no images")
    frames = []
    for k, (name, cam) in enumerate(model_cameras(model)):
        image = resolve_path(root / "images" / name)
        if not image.is_file():
            raise SaafError(image, f"image file not found (listed in {images_file})")
        maps = [root / sub / f"{image.stem}.png" for sub in ("depth", "instance")]
        depth, inst = (resolve_path(p) if p.is_file() else None for p in maps)
        frames.append(Frame(k, image.stem, image, cam, depth_path=depth, instance_path=inst))
    return Scene(
        root=root.resolve(),
        frames=frames,
        source_format="colmap-binary" if model.binary else "colmap-text",
        background_color=tuple(float(c) for c in background),
        points_xyz=model.points_xyz,
        points_rgb=model.points_rgb,
        extra={"cameras_file": str(images_file.resolve())},
    )


def write_colmap(scene: Scene, sparse_dir: str | Path, binary: bool = False) -> Path:
    """Write ``scene``'s cameras (and sparse points, if any) as a COLMAP model into ``sparse_dir``.

    Image NAMEs are relative to ``scene.root/images`` (COLMAP's image folder), as docs/SCENE_FORMAT.md says.
    Frames are written with the cameras their files were taken with (``Frame.lens`` when undistorted).
    """
    images_dir = (scene.root / "images").resolve()
    named = [
        (Path(os.path.relpath(f.image_path, images_dir)).as_posix(), f.lens or f.camera) for f in scene.frames
    ]
    model = model_from_cameras(named, scene.points_xyz, scene.points_rgb)
    return write_model(model, sparse_dir, binary=binary)


def is_colmap(root: Path) -> bool:
    """A COLMAP folder: a model in ``sparse/0`` or ``sparse``."""
    return find_sparse_dir(root) is not None


def read_colmap_folder(root: Path, background: tuple[float, float, float]) -> tuple[Scene, list[Path]]:
    """(scene, metadata files) of a COLMAP folder (the model's files are added by ``load_scene``)."""
    sparse = find_sparse_dir(root)
    if sparse is None:
        raise SaafError(root / "sparse", "no COLMAP model (cameras and images) in sparse/0 or sparse")
    return read_colmap_scene(root, sparse, background), []
