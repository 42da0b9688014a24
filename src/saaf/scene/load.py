"""``load_scene``: detect a scene folder's format and read it into the uniform ``Scene``.

Detection follows the registry ``saaf.scene.formats.FORMATS`` in its order: ``transforms.json``
(nerfstudio / instant-ngp), ``transforms_{train,val,test}.json`` (NeRF-synthetic), then a COLMAP model in
``sparse/0`` or ``sparse``. When a transforms file and a COLMAP model are both present, the transforms
file gives the cameras and COLMAP the sparse points.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from saaf.errors import SaafError
from saaf.scene.formats import FORMATS
from saaf.scene.formats.colmap import find_sparse_dir, read_model, write_colmap
from saaf.scene.formats.groundtruth import read_instances, read_queries
from saaf.scene.formats.transforms import read_transforms, write_transforms
from saaf.scene.scene import Scene
from saaf.scene.undistort import cache_folder, pinhole

__all__ = [
    "FORMATS",
    "SceneSpec",
    "detect_format",
    "load_scene",
    "undistort_scene",
    "write_colmap",
    "write_transforms",
]


@dataclass(frozen=True)
class SceneSpec:
    """How a run reads its scene: the folder, and the choices every stage of the run shares.

    Recorded in ``run.json``; a run's stages get the scene from ``Run.scene()``, so the split and the
    resolution are decided once here and never per stage (see docs/SCENE_FORMAT.md).

    Attributes:
        path: the scene folder (or a transforms .json file inside it); stored absolute.
        format: one of transforms, nerf-synthetic, colmap; None detects it (e.g. colmap reads the cameras
            from sparse/0 of a folder that also has a transforms.json).
        background: RGB in [0, 1] that RGBA images are composited on.
        test_every: every test_every-th view (0, N, 2N, ...) is held out of every stage and scored by
            eval; 0 holds out none. Scenes with split files (transforms_train.json, ...) keep their split.
        downscale: the splat trains at 1/downscale of the image size (2: 160x120 for the built-in
            320x240 scene), the field too with --fast (else at full size, field.scale); tracking,
            labelling and encoding see the full images.
    """

    path: Path
    format: str | None = None
    background: tuple[float, float, float] = (1.0, 1.0, 1.0)
    test_every: int = 8
    downscale: int = 2

    def __post_init__(self) -> None:
        if self.format is not None:
            FORMATS[self.format]  # a SaafError naming --format and the registered formats
        if len(self.background) != 3 or not all(0.0 <= float(c) <= 1.0 for c in self.background):
            raise SaafError("--background", f"must be three numbers in [0, 1], got {self.background!r}")
        for name, lo in (("test_every", 0), ("downscale", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise SaafError("--" + name.replace("_", "-"), f"must be a whole number >= {lo}, got {v!r}")

    def resolved(self) -> SceneSpec:
        """The same spec with an absolute path (what run.json records)."""
        return replace(self, path=Path(self.path).resolve(), background=tuple(map(float, self.background)))

    def load(self) -> Scene:
        """The scene, read with this spec's format and background and carrying its split and downscale;
        cameras with lens distortion are served as pinhole views (``saaf.scene.undistort``)."""
        scene = undistort_scene(load_scene(self.path, background=self.background, format=self.format))
        scene.test_every, scene.downscale = self.test_every, self.downscale
        return scene

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "path": str(self.path), "background": list(self.background)}

    @classmethod
    def from_json(cls, data: dict[str, Any] | str) -> SceneSpec:
        """A spec from run.json (a bare path string is what runs written before SceneSpec hold)."""
        if isinstance(data, str):
            return cls(Path(data))
        known = {k: v for k, v in data.items() if k in cls.__dataclass_fields__}
        known["path"] = Path(known["path"])
        if "background" in known:
            known["background"] = tuple(known["background"])
        return cls(**known)


def detect_format(root: Path) -> str:
    """The format of a scene folder: the first of ``FORMATS`` that detects it, or a SaafError saying what
    was expected."""
    for name in FORMATS:
        if FORMATS[name].detect(root):
            return name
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
    if format is not None:
        FORMATS[format]  # a SaafError naming --format and the registered formats
    if path.is_file():
        if path.suffix != ".json":
            raise SaafError(path, "not a scene folder or a transforms .json file")
        root = path.parent
        scene = read_transforms(path, background)
        meta = [path]
    else:
        root = path
        scene, meta = FORMATS[format or detect_format(root)].read(root, background)

    sparse = find_sparse_dir(root)
    if sparse is not None:
        meta += sorted(p for p in sparse.iterdir() if p.is_file())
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
        meta.append(root / "scene.json")
    if (root / "queries.json").is_file():
        scene.queries = read_queries(root / "queries.json")
        meta.append(root / "queries.json")
    scene.meta_files = meta
    if scene.points_xyz is not None and not np.all(np.isfinite(scene.points_xyz)):
        raise SaafError(scene.extra.get("points_file", root), "sparse points contain non-finite coordinates")
    return scene


def undistort_scene(scene: Scene) -> Scene:
    """``scene`` with every distorted frame given its pinhole camera and ``lens`` (the camera its files
    were taken with), so that its loaders serve undistorted pixels; other frames are left as they are."""
    where = scene.extra.get("cameras_file", scene.root)
    frames = []
    for f in scene.frames:
        if f.lens is None and f.camera.distorted:
            f = replace(f, camera=pinhole(f.camera, where), lens=f.camera)
        frames.append(f)
    scene.frames = frames
    return scene


def undistort_plan(scene: Scene) -> str | None:
    """What ``undistort_scene`` will do to ``scene``, in a line for ``saaf scene check``; None when every
    camera is a pinhole."""
    models = Counter(f.camera.model for f in scene.frames if f.lens is None and f.camera.distorted)
    if not models:
        return None
    what = ", ".join(f"{n} camera{'s' if n > 1 else ''} {m}" for m, n in sorted(models.items()))
    return (
        f"{what}: will be undistorted once into {cache_folder()} (pinhole cameras of the same size, every "
        "pixel valid; images bilinear, depth and instance maps nearest)"
    )
