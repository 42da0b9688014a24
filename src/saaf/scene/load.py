"""``load_scene``: detect a scene folder's format and read it into the uniform ``Scene``.

Detection order: ``transforms.json`` (nerfstudio / instant-ngp), ``transforms_{train,val,test}.json``
(NeRF-synthetic), then a COLMAP model in ``sparse/0`` or ``sparse``. When a transforms file and a COLMAP
model are both present, the transforms file gives the cameras and COLMAP the sparse points.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from saaf.errors import SaafError
from saaf.scene.formats.colmap import find_sparse_dir, read_colmap_scene, read_model, write_colmap
from saaf.scene.formats.groundtruth import read_instances, read_queries
from saaf.scene.formats.transforms import (
    read_split_transforms,
    read_transforms,
    split_files,
    write_transforms,
)
from saaf.scene.scene import Scene

FORMATS = ("transforms", "nerf-synthetic", "colmap")

__all__ = ["FORMATS", "detect_format", "load_scene", "write_colmap", "write_transforms"]


def detect_format(root: Path) -> str:
    """The format of a scene folder: one of ``FORMATS``, or a SaafError saying what was expected."""
    if (root / "transforms.json").is_file():
        return "transforms"
    if split_files(root):
        return "nerf-synthetic"
    if find_sparse_dir(root) is not None:
        return "colmap"
    raise SaafError(
        root,
        "unknown scene format: expected transforms.json, transforms_train.json or a COLMAP sparse/0/",
    )


def load_scene(
    path: str | Path, background: tuple[float, float, float] = (1.0, 1.0, 1.0), format: str | None = None
) -> Scene:
    """Read a scene folder (or a ``transforms.json`` file) into a ``Scene``.

    path:       the scene folder, or a transforms file inside it.
    background: RGB in [0, 1] that RGBA images are composited on.
    format:     force one of ``FORMATS`` instead of detecting it (e.g. "colmap" to read the cameras from
                ``sparse/0`` of a folder that also has a transforms.json).
    ``scene.json`` and ``queries.json`` next to the cameras fill ``scene.instances`` and ``scene.queries``.
    """
    path = Path(path)
    if not path.exists():
        raise SaafError(path, "scene folder not found")
    if format is not None and format not in FORMATS:
        raise SaafError(format, f"unknown scene format; choose one of {', '.join(FORMATS)}")
    if path.is_file():
        if path.suffix != ".json":
            raise SaafError(path, "not a scene folder or a transforms .json file")
        root = path.parent
        scene = read_transforms(path, background)
    else:
        root = path
        fmt = format or detect_format(root)
        if fmt == "transforms":
            scene = read_transforms(root / "transforms.json", background)
        elif fmt == "nerf-synthetic":
            if not split_files(root):
                raise SaafError(root, "no transforms_train.json / transforms_test.json split files")
            scene = read_split_transforms(root, background)
        else:
            sparse = find_sparse_dir(root)
            if sparse is None:
                raise SaafError(root / "sparse", "no COLMAP model (cameras and images) in sparse/0 or sparse")
            scene = read_colmap_scene(root, sparse, background)

    sparse = find_sparse_dir(root)
    if scene.points_xyz is None and sparse is not None:
        model = read_model(sparse)
        xyz = model.points_xyz
        if "applied_transform" in scene.extra:
            # nerfstudio's ns-process-data rotates the world when it writes transforms.json and records
            # that rotation; COLMAP's points are in the unrotated frame.
            T = scene.extra["applied_transform"]
            xyz = xyz @ T[:, :3].T + T[:, 3]
        scene.points_xyz, scene.points_rgb = xyz, model.points_rgb
        scene.extra["points_file"] = str(model.path.resolve())

    if (root / "scene.json").is_file():
        scene.instances, scene.background_id = read_instances(root / "scene.json")
    if (root / "queries.json").is_file():
        scene.queries = read_queries(root / "queries.json")
    if scene.points_xyz is not None and not np.all(np.isfinite(scene.points_xyz)):
        raise SaafError(scene.extra.get("points_file", root), "sparse points contain non-finite coordinates")
    return scene
