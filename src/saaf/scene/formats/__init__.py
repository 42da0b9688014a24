"""Readers and writers of scene-folder formats; each returns the uniform ``saaf.scene.Scene``.

``FORMATS`` is the registry ``load_scene`` detects from, in registration order: a new layout is its own
module here with a ``detect(root) -> bool`` and a ``read(root, background) -> (Scene, metadata files)``,
plus one registration line below (docs/SCENE_FORMAT.md).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from saaf.registry import Registry
from saaf.scene.formats import colmap, transforms
from saaf.scene.scene import Scene


@dataclass(frozen=True)
class SceneFormat:
    """One scene layout: ``detect(root)`` says whether a folder is one; ``read(root, background)``
    returns the scene and the metadata files its digest hashes (beside every frame's own files)."""

    detect: Callable[[Path], bool]
    read: Callable[[Path, tuple[float, float, float]], tuple[Scene, list[Path]]]


FORMATS: Registry[SceneFormat] = Registry("scene format", "--format")
FORMATS.register("transforms", SceneFormat(transforms.is_transforms, transforms.read_transforms_folder))
FORMATS.register("nerf-synthetic", SceneFormat(transforms.is_split_transforms, transforms.read_split_folder))
FORMATS.register("colmap", SceneFormat(colmap.is_colmap, colmap.read_colmap_folder))

__all__ = ["FORMATS", "SceneFormat"]
