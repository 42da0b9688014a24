"""Ground-truth files of a synthetic scene: queries.json and the COLMAP text model (sparse/0).

The COLMAP writer is deliberately minimal (one PINHOLE camera, observations of points sampled from
depth); the general readers and writers for any COLMAP model live in ``saaf.scene.formats``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from saaf.io import write_text
from saaf.scene.camera import Camera


def make_queries(instances: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Evaluation queries from scene.json instances.

    Specific: every object's label, the table / floor / wall, and a category or supercategory that only
    one object has. Ambiguous: every category and supercategory that two or more objects share. Each
    text appears once (the first rule that produces it wins).
    """
    objects = [i for i in instances if i.get("kind", "object") == "object"]
    out: list[dict[str, Any]] = []
    seen: set[str] = set()

    def add(text: str, ids: list[int]) -> None:
        if text and text not in seen:
            seen.add(text)
            out.append({"text": text, "ids": sorted(ids), "ambiguous": len(ids) > 1})

    for inst in objects:
        add(inst["label"], [inst["id"]])
    for inst in instances:
        if inst.get("kind") == "background":
            add(inst["label"], [inst["id"]])
    groups: dict[str, list[int]] = {}
    for inst in objects:
        for word in [inst.get("category", ""), *inst.get("supercategories", [])]:
            if word:
                groups.setdefault(word, [])
                if inst["id"] not in groups[word]:
                    groups[word].append(inst["id"])
    for word, ids in sorted(groups.items(), key=lambda kv: (-len(kv[1]), kv[0])):
        add(word, ids)
    return out


def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    """[4] unit quaternion (w, x, y, z) of a rotation matrix, w >= 0."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    q = np.array([w, x, y, z])
    return q if q[0] >= 0 else -q


def write_colmap_text(
    folder: str | Path,
    cameras: list[Camera],
    names: list[str],
    points_xyz: np.ndarray,
    points_rgb: np.ndarray,
    observations: list[tuple[int, float, float]],
) -> None:
    """Write cameras.txt, images.txt and points3D.txt.

    cameras:      one per image, all sharing the intrinsics of the first (one PINHOLE camera, id 1).
    names:        image names relative to ``images/``.
    points_xyz:   [P, 3] world points; points_rgb: [P, 3] uint8.
    observations: per point, (image index, x, y) in pixels (corner origin) where it was seen.
    """
    folder = Path(folder)
    c0 = cameras[0]
    write_text(
        folder / "cameras.txt",
        "# Camera list with one line of data per camera:\n"
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
        f"# Number of cameras: 1\n1 PINHOLE {c0.width} {c0.height} "
        f"{c0.fx!r} {c0.fy!r} {c0.cx!r} {c0.cy!r}\n",
    )
    per_image: list[list[str]] = [[] for _ in cameras]
    tracks: list[str] = []
    for pid, (img, x, y) in enumerate(observations):
        idx = len(per_image[img])
        per_image[img].append(f"{float(x):.4f} {float(y):.4f} {pid + 1}")
        tracks.append(f"{img + 1} {idx}")
    lines = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
        f"# Number of images: {len(cameras)}",
    ]
    for i, (cam, name) in enumerate(zip(cameras, names, strict=True)):
        q = _quat_wxyz(cam.w2c[:3, :3])
        t = cam.w2c[:3, 3]
        lines.append(" ".join([str(i + 1), *(repr(float(v)) for v in (*q, *t)), "1", name]))
        lines.append(" ".join(per_image[i]))
    write_text(folder / "images.txt", "\n".join(lines) + "\n")
    pts = [
        "# 3D point list with one line of data per point:",
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
        f"# Number of points: {len(points_xyz)}",
    ]
    for pid, (p, c) in enumerate(zip(points_xyz, points_rgb, strict=True)):
        pts.append(
            f"{pid + 1} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} {int(c[0])} {int(c[1])} {int(c[2])} 0 {tracks[pid]}"
        )
    write_text(folder / "points3D.txt", "\n".join(pts) + "\n")
