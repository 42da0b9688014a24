"""Offline tracker: proposals, reprojection, the tracking loop, artifacts and metrics.

Most tests use a tiny ray-cast scene built here (floor, wall, spheres, a box; exact depth and instance
maps) so that they are fast and do not depend on the synthetic-scene renderer; one test runs the full
check of the issue on the shared ``small_scene``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from saaf.io import write_png
from saaf.scene.camera import Camera
from saaf.scene.scene import Frame, Instance, Scene

# (id, kind, centre, radius, rgb, checkered) for spheres; boxes as (id, min, max, rgb).
SPHERES = [
    (3, (0.10, 0.02, 0.05), 0.05, (0.85, 0.1, 0.1), False),
    (4, (-0.13, 0.06, 0.045), 0.045, (0.2, 0.75, 0.2), False),
    (6, (-0.04, -0.13, 0.06), 0.06, (0.95, 0.95, 0.95), True),
]
BOXES = [(5, (0.02, -0.20, 0.0), (0.10, -0.13, 0.12), (0.15, 0.25, 0.85))]
FLOOR_ID, WALL_ID, WALL_Y = 1, 2, 0.35


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """[4, 4] camera-to-world in OpenCV axes looking from ``eye`` at ``target`` with world z up."""
    fwd = target - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, down, fwd, eye
    return c2w


def render_toy(cam: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray-cast the toy scene: rgb [H,W,3] float32, z-depth [H,W] metres, instance ids [H,W] int32."""
    h, w = cam.height, cam.width
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    d_cam = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], -1).reshape(-1, 3)
    c2w = cam.c2w
    dirs = d_cam @ c2w[:3, :3].T
    o = c2w[:3, 3]
    n_px = dirs.shape[0]
    t_best = np.full(n_px, np.inf)
    ids = np.zeros(n_px, np.int32)
    normal = np.zeros((n_px, 3))
    with np.errstate(divide="ignore", invalid="ignore"):
        for pid, axis, k, sign in ((FLOOR_ID, 2, 0.0, 1.0), (WALL_ID, 1, WALL_Y, -1.0)):
            t = (k - o[axis]) / dirs[:, axis]
            hit = (t > 0) & (t < t_best)
            t_best[hit], ids[hit] = t[hit], pid
            normal[hit] = 0.0
            normal[hit, axis] = sign
        for sid, c, r, _, _ in SPHERES:
            oc = o - np.asarray(c)
            b = dirs @ oc
            a = np.sum(dirs * dirs, 1)
            disc = b * b - a * (oc @ oc - r * r)
            t = (-b - np.sqrt(np.maximum(disc, 0))) / a
            hit = (disc > 0) & (t > 0) & (t < t_best)
            t_best[hit], ids[hit] = t[hit], sid
            normal[hit] = (o + t[hit, None] * dirs[hit] - c) / r
        for bid, lo, hi, _ in BOXES:
            t0 = (np.asarray(lo) - o) / dirs
            t1 = (np.asarray(hi) - o) / dirs
            tn = np.max(np.minimum(t0, t1), 1)
            tf = np.min(np.maximum(t0, t1), 1)
            hit = (tn < tf) & (tn > 0) & (tn < t_best)
            t_best[hit], ids[hit] = tn[hit], bid
            ax = np.argmax(np.minimum(t0, t1)[hit], 1)
            nrm = np.zeros((hit.sum(), 3))
            nrm[np.arange(len(ax)), ax] = -np.sign(dirs[hit][np.arange(len(ax)), ax])
            normal[hit] = nrm
    p = o + np.where(np.isfinite(t_best), t_best, 0)[:, None] * dirs
    base = np.zeros((n_px, 3))
    base[ids == FLOOR_ID] = (0.55, 0.45, 0.3)
    stripes = (ids == FLOOR_ID) & (np.sin(p[:, 0] * 90) > 0.6)
    base[stripes] = (0.48, 0.38, 0.25)
    base[ids == WALL_ID] = (0.75, 0.75, 0.8)
    for sid, c, _, rgb, checkered in SPHERES:
        m = ids == sid
        base[m] = rgb
        if checkered:
            q = p[m] - c
            lon, lat = (
                np.arctan2(q[:, 1], q[:, 0]),
                np.arcsin(np.clip(q[:, 2] / np.linalg.norm(q, axis=1), -1, 1)),
            )
            dark = (np.floor(lon / 0.7) + np.floor(lat / 0.7)) % 2 == 0
            base[np.flatnonzero(m)[dark]] = (0.05, 0.05, 0.05)
    for bid, _, _, rgb in BOXES:
        base[ids == bid] = rgb
    light = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    shade = 0.45 + 0.55 * np.clip(normal @ light, 0, 1)
    rgb = np.clip(base * shade[:, None], 0, 1).astype(np.float32).reshape(h, w, 3)
    z = np.where(np.isfinite(t_best), t_best, 0.0).reshape(h, w)  # z-depth: d_cam has z = 1
    return rgb, z.astype(np.float32), ids.reshape(h, w)


def make_toy_scene(
    root: Path, views: int = 12, size: tuple[int, int] = (96, 72), depth: bool = True
) -> Scene:
    """Write the toy scene's images (and depth / instance maps) under ``root`` and return its Scene."""
    w, h = size
    f = 0.9 * w
    K = Camera.intrinsics(f, f, w / 2, h / 2)
    frames = []
    for i, a in enumerate(np.linspace(-1.2, 1.2, views)):
        eye = np.array([0.55 * np.sin(a), -0.55 * np.cos(a), 0.32])
        cam = Camera(K=K, w2c=np.linalg.inv(_look_at(eye, np.array([0.0, -0.03, 0.04]))), width=w, height=h)
        rgb, z, ids = render_toy(cam)
        name = f"frame_{i:03d}.png"
        write_png(root / "images" / name, (rgb * 255 + 0.5).astype(np.uint8))
        write_png(root / "instance" / name, ids.astype(np.uint16))
        if depth:
            write_png(root / "depth" / name, np.round(z * 1000).astype(np.uint16))
        frames.append(
            Frame(
                index=i,
                name=name,
                image_path=root / "images" / name,
                camera=cam,
                depth_path=root / "depth" / name if depth else None,
                instance_path=root / "instance" / name,
            )
        )
    instances = [Instance(FLOOR_ID, "floor", kind="background"), Instance(WALL_ID, "wall", kind="background")]
    instances += [Instance(s[0], f"sphere {s[0]}") for s in SPHERES] + [Instance(b[0], "box") for b in BOXES]
    return Scene(root=root, frames=frames, source_format="test", instances=instances)


@pytest.fixture(scope="module")
def toy_scene(tmp_path_factory) -> Scene:
    return make_toy_scene(tmp_path_factory.mktemp("toy"))
