"""The uniform scene structure that every format reader returns; nothing downstream knows the format."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from saaf.errors import SaafError
from saaf.io import read_image
from saaf.scene.camera import Camera


@dataclass
class Frame:
    """One view. Paths are absolute; depth and instance maps are optional.

    ``lens`` is the camera the files were taken with when it has distortion and ``camera`` is the pinhole
    camera it was undistorted into (``saaf.scene.load.undistort_scene``): the loaders then serve the
    undistorted pixels (undistorted once, cached), so every stage sees pinhole data.
    """

    index: int
    name: str
    image_path: Path
    camera: Camera
    depth_path: Path | None = None
    instance_path: Path | None = None
    lens: Camera | None = None

    def load_image(self, background: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> np.ndarray:
        """[H, W, 3] float32 RGB in [0, 1]; RGBA is composited on ``background``."""
        im = self._read(self.image_path, "image")
        if im.ndim == 2:
            im = np.repeat(im[..., None], 3, axis=-1)
        if im.dtype == np.uint16:
            rgb = im.astype(np.float32) / 65535.0
        else:
            rgb = im.astype(np.float32) / 255.0
        if rgb.shape[-1] == 4:
            a = rgb[..., 3:4]
            rgb = rgb[..., :3] * a + np.asarray(background, np.float32) * (1.0 - a)
        self._check_size(rgb, self.image_path)
        return np.ascontiguousarray(rgb[..., :3])

    def load_depth(self, unit_scale: float) -> np.ndarray | None:
        """[H, W] float32 z-depth in metres (0 = unknown), or None when the frame has no depth."""
        d = self._read_map(self.depth_path, "depth", "depth must be a single-channel PNG")
        return None if d is None else d.astype(np.float32) * np.float32(unit_scale)

    def load_instance(self) -> np.ndarray | None:
        """[H, W] int32 instance ids (0 = background), or None when the frame has none."""
        m = self._read_map(self.instance_path, "instance", "instance map must be single-channel")
        return None if m is None else m.astype(np.int32)

    def _read(self, path: Path, kind: str) -> np.ndarray:
        """The file's pixels as ``camera`` sees them: undistorted (once, then from the cache) when the
        frame was taken through a distorting ``lens``."""
        if self.lens is None:
            return read_image(path)
        from saaf.scene.undistort import undistorted_pixels

        return undistorted_pixels(path, self.lens, self.camera, kind)

    def _read_map(self, path: Path | None, kind: str, must: str) -> np.ndarray | None:
        """A single-channel map of the frame's size, or None when the frame has none."""
        if path is None:
            return None
        m = self._read(path, kind)
        if m.ndim != 2:
            raise SaafError(path, f"{must}, got shape {m.shape}")
        self._check_size(m, path)
        return m

    def _check_size(self, arr: np.ndarray, path: Path) -> None:
        h, w = arr.shape[:2]
        if (w, h) != (self.camera.width, self.camera.height):
            raise SaafError(
                path, f"size {w}x{h} does not match the intrinsics {self.camera.width}x{self.camera.height}"
            )


@dataclass
class Instance:
    """A ground-truth object (scene.json). ``kind`` is "object" or "background" (table, floor, walls)."""

    id: int
    label: str
    category: str = ""
    supercategories: list[str] = field(default_factory=list)
    color: str = ""
    description: str = ""
    aabb_world: np.ndarray | None = None  # [2, 3] min and max corner, metres
    pose_world: np.ndarray | None = None  # [4, 4]
    kind: str = "object"


@dataclass
class Query:
    """An evaluation query: ``ids`` are every instance the text refers to."""

    text: str
    ids: list[int]
    ambiguous: bool

    @property
    def specific(self) -> bool:
        """A specific query names one instance: the queries retrieval mIoU and the 3D answer are scored on."""
        return not self.ambiguous and len(self.ids) == 1


@dataclass
class Scene:
    """A capture: frames with cameras, plus whatever ground truth and priors the folder carries."""

    root: Path
    frames: list[Frame]
    source_format: str
    depth_unit_scale: float = 0.001
    background_color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    background_id: int = 0
    instances: list[Instance] = field(default_factory=list)
    queries: list[Query] = field(default_factory=list)
    points_xyz: np.ndarray | None = None  # [P, 3] sparse points (COLMAP), for initialisation
    points_rgb: np.ndarray | None = None  # [P, 3] uint8
    extra: dict[str, Any] = field(default_factory=dict)
    # The run's choices that every stage shares (SceneSpec, same defaults): the split, and the
    # resolution divisor of the stages that render (splat, field).
    test_every: int = 8
    downscale: int = 2
    # Cameras, split, COLMAP model, scene.json, queries.json: what the frames' paths do not name.
    meta_files: list[Path] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def has_depth(self) -> bool:
        return bool(self.frames) and all(f.depth_path is not None for f in self.frames)

    @property
    def has_instances(self) -> bool:
        return bool(self.frames) and all(f.instance_path is not None for f in self.frames)

    @property
    def objects(self) -> list[Instance]:
        """Ground-truth instances that are objects (not table/floor/walls)."""
        return [i for i in self.instances if i.kind == "object"]

    def instance(self, instance_id: int) -> Instance:
        for inst in self.instances:
            if inst.id == instance_id:
                return inst
        raise SaafError("scene.json", f"no instance with id {instance_id}")

    def split(self, test_every: int | None = None) -> tuple[list[int], list[int]]:
        """Train and test frame indices: every ``test_every``-th view (0, 8, 16, ...) is held out.

        ``test_every`` defaults to the scene's own (``SceneSpec.test_every`` for a run's scene), so every
        stage of a run holds out the same views; ``<= 0`` holds out nothing. A scene whose frames came
        from split files (``transforms_train.json`` / ``transforms_test.json``) keeps that split instead.
        """
        if "split" in self.extra:
            split = self.extra["split"]
            return list(split["train"]), list(split["test"])
        every = self.test_every if test_every is None else test_every
        idx = list(range(len(self.frames)))
        if every <= 0:
            return idx, []
        test = [i for i in idx if i % every == 0]
        train = [i for i in idx if i % every != 0]
        return train, test

    def files(self) -> list[Path]:
        """Every file the scene is read from: the metadata files and each frame's image, depth and
        instance map (what a change of the scene must show in its digest)."""
        out = list(self.meta_files)
        for f in self.frames:
            out += [p for p in (f.image_path, f.depth_path, f.instance_path) if p is not None]
        return out

    def load_image(self, i: int) -> np.ndarray:
        return self.frames[i].load_image(self.background_color)

    def load_image_u8(self, i: int) -> np.ndarray:
        """[H, W, 3] uint8 RGB of frame ``i`` (what trackers, labellers and encoders see)."""
        return (np.clip(self.load_image(i), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)

    def load_depth(self, i: int) -> np.ndarray | None:
        return self.frames[i].load_depth(self.depth_unit_scale)

    def load_instance(self, i: int) -> np.ndarray | None:
        return self.frames[i].load_instance()
