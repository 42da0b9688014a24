"""nerfstudio ``transforms.json`` and its NeRF-synthetic / instant-ngp variant (``transforms_train.json``...).

Poses are camera-to-world in OpenGL axes; they are converted to OpenCV world-to-camera once, here, through
``Camera.from_c2w_gl``.
"""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from saaf.errors import SaafError
from saaf.io import read_json, write_json
from saaf.scene.camera import Camera, is_rotation
from saaf.scene.scene import Frame, Scene

log = logging.getLogger(__name__)
_NOTED: set[str] = set()  # scene roots whose split note was printed (scenes load many times a command)

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG")
# Split files of the NeRF-synthetic layout, in the order their frames are concatenated.
SPLIT_FILES = ("train", "val", "test")
SUPPORTED_MODELS = ("PINHOLE", "OPENCV", "SIMPLE_PINHOLE", "OPENCV_FISHEYE")


def resolve_path(path: Path) -> Path:
    """``path`` made absolute through its symlinks, or a SaafError naming it when they loop (pathlib
    raises a RuntimeError for that, which would reach the user as a traceback)."""
    try:
        return path.resolve()
    except (RuntimeError, OSError) as e:
        raise SaafError(path, f"cannot be resolved: a symlink loop or an unreadable link ({e})") from None


def resolve_image(base: Path, file_path: str) -> Path | None:
    """The image a ``file_path`` names: as written, or with an image extension added when it has none."""
    p = resolve_path(base / file_path)
    if p.is_file():
        return p
    if not p.suffix:
        for ext in IMAGE_EXTENSIONS:
            q = p.with_name(p.name + ext)
            if q.is_file():
                return q
    return None


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the image header, without decoding the pixels."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return im.size
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, Image.DecompressionBombError) as e:
        raise SaafError(path, f"unreadable image ({e})") from None


def _number(meta: dict[str, Any], key: str, where: Path, what: str) -> float | None:
    v = meta.get(key)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise SaafError(where, f"{what}: '{key}' must be a finite number, got {v!r}")
    return float(v)


def _frame_camera(top: dict[str, Any], fr: dict[str, Any], image: Path, json_path: Path, what: str) -> Camera:
    """The camera of one frame: per-frame intrinsics override the top-level ones."""

    def get(key: str) -> float | None:
        v = _number(fr, key, json_path, what)
        return _number(top, key, json_path, what) if v is None else v

    model = fr.get("camera_model", top.get("camera_model"))
    if model is not None and model not in SUPPORTED_MODELS:
        raise SaafError(
            json_path, f"camera_model {model!r} is not supported (use {' or '.join(SUPPORTED_MODELS)})"
        )
    w, h = get("w"), get("h")
    if w is None or h is None:
        w, h = image_size(image)
    fx, fy = get("fl_x"), get("fl_y")
    angle_x, angle_y = get("camera_angle_x"), get("camera_angle_y")
    if fx is None and angle_x is not None:
        fx = 0.5 * w / math.tan(0.5 * angle_x)
    if fy is None and angle_y is not None:
        fy = 0.5 * h / math.tan(0.5 * angle_y)
    if fx is None and fy is None:
        raise SaafError(
            json_path, f"{what}: missing intrinsics: needs fl_x/fl_y (with cx, cy, w, h) or camera_angle_x"
        )
    fx = fy if fx is None else fx
    fy = fx if fy is None else fy
    cx, cy = get("cx"), get("cy")
    cx = w / 2.0 if cx is None else cx
    cy = h / 2.0 if cy is None else cy
    if fx <= 0 or fy <= 0 or w <= 0 or h <= 0:
        raise SaafError(
            json_path, f"{what}: intrinsics must be positive (fl_x={fx}, fl_y={fy}, w={w}, h={h})"
        )
    dist, model = _distortion(get, model, json_path, what)

    M = fr.get("transform_matrix")
    try:
        c2w = np.asarray(M, dtype=np.float64)
    except (TypeError, ValueError):
        c2w = np.zeros(0)
    if c2w.shape == (3, 4):
        c2w = np.vstack([c2w, [0.0, 0.0, 0.0, 1.0]])
    if c2w.shape != (4, 4):
        raise SaafError(json_path, f"{what}: transform_matrix must be a 4x4 (or 3x4) matrix of numbers")
    if not np.all(np.isfinite(c2w)) or not is_rotation(c2w[:3, :3]) or not np.allclose(c2w[3], [0, 0, 0, 1]):
        det = np.linalg.det(c2w[:3, :3]) if np.all(np.isfinite(c2w)) else float("nan")
        raise SaafError(
            json_path,
            f"{what}: transform_matrix is not a rigid pose (rotation part not orthonormal, det {det:.4g})",
        )
    K = Camera.intrinsics(fx, fy, cx, cy)
    return Camera.from_c2w_gl(c2w, K, int(round(w)), int(round(h)), dist=dist, model=model)


def _distortion(get, model: str | None, json_path: Path, what: str) -> tuple[np.ndarray, str]:
    """(coefficients in OpenCV's order, model) of a frame, as nerfstudio reads them: OPENCV_FISHEYE takes
    k1 k2 k3 k4, every other model k1 k2 p1 p2 and k3 (so a PINHOLE file with zeros is a pinhole)."""
    k = {key: get(key) or 0.0 for key in ("k1", "k2", "k3", "k4", "p1", "p2")}
    if model == "OPENCV_FISHEYE":
        if k["p1"] or k["p2"]:
            raise SaafError(json_path, f"{what}: OPENCV_FISHEYE has no tangential distortion 'p1' 'p2'")
        return np.array([k["k1"], k["k2"], k["k3"], k["k4"]]), model
    if k["k4"]:
        # nerfstudio's k4 is a fourth radial term, OpenCV's a rational one: neither reads the other's.
        raise SaafError(json_path, f"{what}: distortion 'k4' is read only with camera_model OPENCV_FISHEYE")
    dist = [k["k1"], k["k2"], k["p1"], k["p2"]] + ([k["k3"]] if k["k3"] else [])
    return np.array(dist), "OPENCV"


def _optional_map(
    root: Path, base: Path, fr: dict[str, Any], key: str, folder: str, image: Path, json_path: Path, what: str
) -> Path | None:
    """A depth or instance map: the frame's own path, else ``root/<folder>/<image stem>.png`` if present."""
    if fr.get(key):
        p = resolve_path(base / fr[key])
        if not p.is_file():
            raise SaafError(p, f"{key.replace('_', ' ')} file not found ({what} of {json_path.name})")
        return p
    p = root / folder / f"{image.stem}.png"
    return resolve_path(p) if p.is_file() else None


def parse_frames(
    meta: Any, json_path: Path, root: Path, start: int = 0
) -> tuple[list[Frame], dict[str, Any]]:
    """Frames of one transforms file (indices from ``start``), and its top-level settings."""
    if not isinstance(meta, dict):
        raise SaafError(json_path, "must be a JSON object with a 'frames' list")
    frames_meta = meta.get("frames")
    if not isinstance(frames_meta, list):
        raise SaafError(json_path, "no 'frames' list")
    if not frames_meta:
        raise SaafError(json_path, "the 'frames' list is empty")
    base = json_path.parent
    frames = []
    for k, fr in enumerate(frames_meta):
        what = f"frame {k}"
        if not isinstance(fr, dict) or not isinstance(fr.get("file_path"), str):
            raise SaafError(json_path, f"{what}: needs a 'file_path' string")
        what = f"frame {k} ({fr['file_path']})"
        image = resolve_image(base, fr["file_path"])
        if image is None:
            raise SaafError(
                resolve_path(base / fr["file_path"]), f"image file not found (frame {k} of {json_path.name})"
            )
        cam = _frame_camera(meta, fr, image, json_path, what)
        frames.append(
            Frame(
                index=start + k,
                name=image.stem,
                image_path=image,
                camera=cam,
                depth_path=_optional_map(root, base, fr, "depth_file_path", "depth", image, json_path, what),
                instance_path=_optional_map(
                    root, base, fr, "instance_mask_path", "instance", image, json_path, what
                ),
            )
        )
    return frames, meta


def depth_scale(meta: dict[str, Any], json_path: Path) -> float:
    """Metres per depth unit (nerfstudio's default: millimetres)."""
    s = _number(meta, "depth_unit_scale_factor", json_path, "top level")
    if s is not None and s <= 0:
        raise SaafError(json_path, f"depth_unit_scale_factor must be positive, got {s}")
    return 0.001 if s is None else s


def read_transforms(json_path: Path, background: tuple[float, float, float]) -> Scene:
    """A scene from one nerfstudio / instant-ngp ``transforms.json``."""
    meta = read_json(json_path)
    root = json_path.parent
    frames, meta = parse_frames(meta, json_path, root)
    fmt = (
        "transforms"
        if any(k in meta for k in ("fl_x", "fl_y")) or "fl_x" in meta["frames"][0]
        else "instant-ngp"
    )
    scene = Scene(
        root=root.resolve(),
        frames=frames,
        source_format=fmt,
        depth_unit_scale=depth_scale(meta, json_path),
        background_color=tuple(float(c) for c in background),
        extra={"cameras_file": str(json_path.resolve())},
    )
    if "applied_transform" in meta:
        T = np.asarray(meta["applied_transform"], np.float64)
        if T.shape not in ((3, 4), (4, 4)) or not np.all(np.isfinite(T)):
            raise SaafError(json_path, "applied_transform must be a 3x4 matrix of numbers")
        scene.extra["applied_transform"] = T[:3]
    return scene


def split_files(root: Path) -> dict[str, Path]:
    """The NeRF-synthetic split files present in ``root`` (``transforms_train.json``, ...)."""
    return {
        s: root / f"transforms_{s}.json" for s in SPLIT_FILES if (root / f"transforms_{s}.json").is_file()
    }


def read_split_transforms(root: Path, background: tuple[float, float, float]) -> Scene:
    """A NeRF-synthetic scene: frames of train, val and test files, in that order, with their split kept.

    The test split is ``transforms_test.json``, or the val file when there is no test file. With
    neither, the scene keeps no split of its own, so that ``--test-every`` holds out views as for any
    other scene (it used to be ignored silently, leaving no held-out view), and a note says so.
    """
    files = split_files(root)
    frames: list[Frame] = []
    by_split: dict[str, list[int]] = {}
    scale = 0.001
    for split, path in files.items():
        fr, meta = parse_frames(read_json(path), path, root, start=len(frames))
        by_split[split] = [f.index for f in fr]
        frames.extend(fr)
        scale = depth_scale(meta, path)
    if len({f.name for f in frames}) < len(frames):
        # Blender exports reuse r_0, r_1, ... in every split; names must identify a frame.
        for f in frames:
            f.name = f"{Path(f.image_path).parent.name}_{f.name}"
    extra: dict[str, Any] = {"cameras_file": str(next(iter(files.values())).resolve())}
    if "test" in by_split or "val" in by_split:
        test = by_split.get("test", by_split.get("val", []))
        split = {"train": by_split.get("train", []), "test": test}
        if "test" in by_split and "val" in by_split:
            split["val"] = by_split["val"]
        extra["split"] = split
    elif str(root) not in _NOTED:
        _NOTED.add(str(root))
        log.warning(
            "note: %s has no transforms_test.json or transforms_val.json; --test-every holds out views",
            root,
        )
    return Scene(
        root=root.resolve(),
        frames=frames,
        source_format="nerf-synthetic",
        depth_unit_scale=scale,
        background_color=tuple(float(c) for c in background),
        extra=extra,
    )


def _rel(path: Path, base: Path) -> str:
    return Path(os.path.relpath(Path(path).resolve(), base.resolve())).as_posix()


def write_transforms(scene: Scene, path: str | Path) -> Path:
    """Write ``scene``'s cameras as a nerfstudio ``transforms.json`` (``path`` is the file or its folder).

    Shared intrinsics go to the top level, otherwise per frame; file paths are relative to the file's
    folder; depth and instance maps are listed where the frames have them. Returns the file written.
    """
    path = Path(path)
    if path.is_dir() or not path.suffix:
        path = path / "transforms.json"
    base = path.parent
    base.mkdir(parents=True, exist_ok=True)

    def intr(cam: Camera) -> dict[str, Any]:
        if cam.fisheye and cam.distorted:
            model, names = "OPENCV_FISHEYE", ("k1", "k2", "k3", "k4")
        else:
            model, names = ("OPENCV" if cam.distorted else "PINHOLE"), ("k1", "k2", "p1", "p2", "k3")
            if np.any(np.asarray(cam.dist)[5:] != 0):
                raise SaafError(path, "FULL_OPENCV distortion (k4..k6) has no transforms.json form")
        d: dict[str, Any] = {
            "camera_model": model,
            "fl_x": cam.fx,
            "fl_y": cam.fy,
            "cx": cam.cx,
            "cy": cam.cy,
            "w": cam.width,
            "h": cam.height,
        }
        d.update({k: float(v) for k, v in zip(names, cam.dist, strict=False)})
        return d

    # Frames are written with the cameras their files were taken with (Frame.lens when undistorted).
    per_frame = [intr(f.lens or f.camera) for f in scene.frames]
    shared = all(p == per_frame[0] for p in per_frame)
    out: dict[str, Any] = dict(per_frame[0]) if shared and per_frame else {}
    out["depth_unit_scale_factor"] = scene.depth_unit_scale
    frames = []
    for f, fi in zip(scene.frames, per_frame, strict=True):
        d: dict[str, Any] = {
            "file_path": _rel(f.image_path, base),
            "transform_matrix": f.camera.c2w_gl.tolist(),
        }
        if not shared:
            d.update(fi)
        if f.depth_path is not None:
            d["depth_file_path"] = _rel(f.depth_path, base)
        if f.instance_path is not None:
            d["instance_mask_path"] = _rel(f.instance_path, base)
        frames.append(d)
    out["frames"] = frames
    write_json(path, out)
    return path


def is_transforms(root: Path) -> bool:
    """A nerfstudio / instant-ngp folder: one ``transforms.json``."""
    return (root / "transforms.json").is_file()


def read_transforms_folder(root: Path, background: tuple[float, float, float]) -> tuple[Scene, list[Path]]:
    """(scene, metadata files) of a ``transforms.json`` folder."""
    return read_transforms(root / "transforms.json", background), [root / "transforms.json"]


def is_split_transforms(root: Path) -> bool:
    """A NeRF-synthetic folder: ``transforms_{train,val,test}.json``."""
    return bool(split_files(root))


def read_split_folder(root: Path, background: tuple[float, float, float]) -> tuple[Scene, list[Path]]:
    """(scene, metadata files) of a NeRF-synthetic folder; its split files give the split."""
    files = split_files(root)
    if not files:
        raise SaafError(root, "no transforms_train.json / transforms_test.json split files")
    return read_split_transforms(root, background), list(files.values())
