"""Write a synthetic table-top scene with ground truth in the SCENE_FORMAT.md layout."""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image
from tqdm import tqdm

from saaf.errors import SaafError
from saaf.io import cache_root, make_temp_dir, read_image, write_json, write_png
from saaf.scene.camera import Camera, look_at_gl
from saaf.scene.synth import meshes, textures
from saaf.scene.synth.assets import robosuite_assets
from saaf.scene.synth.catalogue import BUILTIN_OBJECTS, ObjectSpec, Shape, build_shapes, resolve
from saaf.scene.synth.ground_truth import make_queries, write_colmap_text
from saaf.scene.synth.render import Light, World

TABLE_SIZE = (1.2, 0.8)  # metres, x by y
TABLE_HEIGHT = 0.75  # top surface above the floor
ROOM_HALF = 2.2  # walls at +-ROOM_HALF in x and y
WALL_HEIGHT = 2.4
FOV_Y_DEG = 50.0
RINGS = (24.0, 40.0, 58.0)  # camera elevations in degrees


# How table, floor and walls are written: as instances of kind "background", or as id 0 (no entry).
BACKGROUND_MODES = ("instances", "zero")


def _box_corners(v: np.ndarray) -> np.ndarray:
    """[8, 3] corners of the axis-aligned box of points [N, 3]."""
    lo, hi = v.min(0), v.max(0)
    return np.array(
        [[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)]
    )


def _tiled(tex: np.ndarray, reps: int) -> np.ndarray:
    return np.ascontiguousarray(np.tile(tex, (reps, reps, 1)))


def _room(rng: np.random.Generator, assets: Path | None) -> dict[str, tuple[Shape, list]]:
    """Table, floor and walls: (shape, collision boxes) per background instance."""

    def photo(name: str, fallback: np.ndarray, side: int = 512) -> np.ndarray:
        if assets is None:
            return fallback
        # Room surfaces are tiled; a 512 px tile keeps the texture small enough to load fast.
        img = Image.fromarray(read_image(assets / "textures" / name)[..., :3])
        return np.asarray(img.resize((side, side), Image.Resampling.LANCZOS))

    wood = photo("light-wood.png", textures.wood(rng))
    floor_tex = photo("light-gray-floor-tile.png", textures.tiles((0.75, 0.74, 0.72), rng))
    wall_tex = photo("cream-plaster.png", textures.mottled((0.9, 0.86, 0.78), rng, (256, 256), 0.06, 0.02))
    tx, ty = TABLE_SIZE
    top_t, leg = 0.04, 0.05
    top = meshes.box((tx, ty, top_t))
    top.vertices[:, 2] += TABLE_HEIGHT - top_t
    legs = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            m = meshes.box((leg, leg, TABLE_HEIGHT - top_t))
            m.vertices[:, :2] += [sx * (tx / 2 - 0.08), sy * (ty / 2 - 0.08)]
            legs.append(m)
    table = meshes.merge([top, *legs])
    table_col = [(np.array([tx / 2, ty / 2, top_t / 2]), np.array([0, 0, TABLE_HEIGHT - top_t / 2]))]
    floor = meshes.box((2 * ROOM_HALF, 2 * ROOM_HALF, 0.02))
    floor.vertices[:, 2] -= 0.02
    floor_col = [(np.array([ROOM_HALF, ROOM_HALF, 0.01]), np.array([0, 0, -0.01]))]
    walls = []
    for axis in (0, 1):
        for sign in (-1, 1):
            size = [2 * ROOM_HALF, 2 * ROOM_HALF, WALL_HEIGHT]
            size[axis] = 0.05
            m = meshes.box(tuple(size))
            m.vertices[:, axis] += sign * ROOM_HALF
            walls.append(m)
    return {
        "table": (Shape(table, wood, source="room"), table_col),
        "floor": (Shape(floor, _tiled(floor_tex, 3), source="room"), floor_col),
        "wall": (Shape(meshes.merge(walls), _tiled(wall_tex, 2), source="room"), []),
    }


BACKGROUND = {
    "table": ("table", ["furniture"], "light wood", "a light wooden table"),
    "floor": ("floor", [], "light grey", "a light grey tiled floor"),
    "wall": ("wall", [], "cream", "a cream plastered wall"),
}


def _place(radii: list[float], rng: np.random.Generator, gap: float = 0.02) -> list[np.ndarray]:
    """Non-overlapping xy positions (discs of ``radii``) in a region that grows until they fit."""
    half = np.array([0.16, 0.12])
    for _attempt in range(200):
        placed: list[np.ndarray] = []
        for r in radii:
            for _ in range(200):
                xy = rng.uniform(-half + r, half - r)
                if all(np.linalg.norm(xy - q) >= r + radii[k] + gap for k, q in enumerate(placed)):
                    placed.append(xy)
                    break
            else:
                break
        if len(placed) == len(radii):
            return placed
        half = np.minimum(half * 1.05, np.array(TABLE_SIZE) / 2 - 0.1)
    raise SaafError("objects", f"{len(radii)} objects do not fit on the table; choose fewer")


def _fit_distance(
    direction: np.ndarray,
    target: np.ndarray,
    points: np.ndarray,
    K: np.ndarray,
    size: tuple[int, int],
    margin: float = 0.06,
) -> float:
    """Smallest distance along ``direction`` from ``target`` at which all ``points`` [P, 3] project
    inside the image with ``margin`` (fraction of the size) to spare (bisection on the distance)."""
    w, h = size
    lo, hi = 0.1, 5.0
    for _ in range(30):
        d = (lo + hi) / 2
        cam = Camera.from_c2w_gl(look_at_gl(target + d * direction, target), K, w, h)
        uv, z = cam.project(points)
        inside = (
            np.all(z > 0.05)
            and np.all((uv[:, 0] > margin * w) & (uv[:, 0] < (1 - margin) * w))
            and np.all((uv[:, 1] > margin * h) & (uv[:, 1] < (1 - margin) * h))
        )
        lo, hi = (lo, d) if inside else (d, hi)
    return hi


def _cameras(
    views: int, size: tuple[int, int], target: np.ndarray, points: np.ndarray, rng: np.random.Generator
) -> list[Camera]:
    """``views`` cameras on len(RINGS) rings around ``target``, ordered ring by ring, by azimuth.

    Each camera looks at ``target`` from as close as keeps every point of ``points`` [P, 3] (the
    objects' box corners) in the frame, so objects are as large as possible in every view.
    """
    w, h = size
    f = (h / 2) / math.tan(math.radians(FOV_Y_DEG) / 2)
    K = Camera.intrinsics(f, f, w / 2, h / 2)
    per_ring = [views // len(RINGS) + (k < views % len(RINGS)) for k in range(len(RINGS))]
    cams = []
    az0 = rng.uniform(0, 2 * np.pi)
    for k, (elev, n) in enumerate(zip(RINGS, per_ring, strict=True)):
        step = 2 * np.pi / max(n, 1)
        for j in range(n):
            az = az0 + j * step + k * step / len(RINGS) + rng.uniform(-0.1, 0.1) * step
            el = math.radians(elev + rng.uniform(-3, 3))
            u = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
            d = _fit_distance(u, target, points, K, (w, h)) * rng.uniform(1.0, 1.06)
            cams.append(Camera.from_c2w_gl(look_at_gl(target + d * u, target), K, w, h))
    return cams


def _light(rng: np.random.Generator) -> Light:
    """A light from above at a random azimuth, with jittered ambient and diffuse strength."""
    az, el = rng.uniform(0, 2 * np.pi), rng.uniform(math.radians(50), math.radians(75))
    return Light(
        direction=(math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)),
        ambient=float(rng.uniform(0.45, 0.55)),
        diffuse=float(rng.uniform(0.5, 0.6)),
    )


def _entry(id_: int, name: str, kind: str, text: dict[str, Any], v: np.ndarray, T: np.ndarray) -> dict:
    """One scene.json instance; ``v`` [N, 3] are its world-space vertices, ``T`` [4, 4] its pose."""
    return {
        "id": id_,
        "name": name,
        **text,
        "aabb_world": [v.min(0).round(5).tolist(), v.max(0).round(5).tolist()],
        "pose_world": T.round(6).tolist(),
        "kind": kind,
    }


def _settle(
    world: World,
    specs: list[ObjectSpec],
    shapes: list[Shape],
    room: dict,
    rng: np.random.Generator,
    seed: int,
    background: str = "instances",
) -> tuple[dict[int, int], list[dict[str, Any]], list[np.ndarray]]:
    """Drop the objects just above the table, let physics settle them, and read back where they are.

    Returns the map pybullet body id -> instance id (objects 1..N, then table, floor, wall), the
    scene.json instances, and each object's world-space vertices [N_k, 3]. With ``background="zero"``
    table, floor and walls are written as id 0 with no instance entry, as scenes from other tools are.
    """
    bodies: dict[int, int] = {}
    radii = [0.5 * float(np.hypot(*s.mesh.extent[:2])) for s in shapes]
    xy = _place(radii, rng)
    obj_bodies = []
    for k, (spec, shape, p) in enumerate(zip(specs, shapes, xy, strict=True)):
        yaw = float(rng.uniform(0, 2 * np.pi))
        b = world.add(shape, (float(p[0]), float(p[1]), TABLE_HEIGHT + 0.01), yaw, mass=spec.mass)
        bodies[b] = k + 1
        obj_bodies.append(b)
    bg_ids = {}
    for name, (shape, boxes) in room.items():
        b = world.add(shape, (0.0, 0.0, 0.0), collision_boxes=boxes)
        bg_ids[name] = 0 if background == "zero" else len(specs) + 1 + len(bg_ids)
        bodies[b] = bg_ids[name]
    world.settle()

    instances, verts = [], []
    for k, (spec, shape, b) in enumerate(zip(specs, shapes, obj_bodies, strict=True)):
        T = world.pose(b)
        v = shape.mesh.vertices @ T[:3, :3].T + T[:3, 3]
        if v[:, 2].min() < TABLE_HEIGHT - 0.03:
            raise SaafError(spec.name, f"fell off the table while settling (seed {seed}); try another seed")
        verts.append(v)
        text = {
            "label": spec.label,
            "category": spec.category,
            "supercategories": list(spec.supercategories),
            "color": spec.color,
            "description": spec.description,
        }
        instances.append({**_entry(k + 1, spec.name, "object", text, v, T), "source": shape.source})
    for name, (shape, _) in room.items():
        if background == "zero":
            break
        label, sup, color, desc = BACKGROUND[name]
        text = {
            "label": label,
            "category": label,
            "supercategories": sup,
            "color": color,
            "description": desc,
        }
        instances.append(_entry(bg_ids[name], name, "background", text, shape.mesh.vertices, np.eye(4)))
    return bodies, instances, verts


def _render_views(
    world: World,
    cams: list[Camera],
    light: Light,
    bodies: dict[int, int],
    folder: Path,
    supersample: int,
    points: int,
    rng: np.random.Generator,
    progress: bool,
) -> tuple[list[dict], np.ndarray, np.ndarray, list[tuple[int, float, float]]]:
    """Render and write every view's RGB, depth (mm) and instance map into ``folder``.

    Returns the transforms.json frames, and ``points`` surface points sampled from the depth maps:
    xyz [P, 3], rgb [P, 3] uint8 and (view index, x, y) where each was seen.
    """
    lut_keys = np.array(sorted(bodies))
    lut_vals = np.array([bodies[k] for k in lut_keys], np.uint16)
    frames, xyz, rgbs, obs = [], [], [], []
    prng = np.random.default_rng(rng.integers(2**32))
    per_view = max(1, points // len(cams))
    for i, cam in enumerate(tqdm(cams, desc="synth: rendering", unit="view", disable=not progress)):
        rgb, depth, body = world.render(cam, light, supersample)
        ids = np.zeros(body.shape, np.uint16)
        hit = body >= 0
        ids[hit] = lut_vals[np.searchsorted(lut_keys, body[hit])]
        depth_mm = np.clip(np.round(depth * 1000.0), 0, 65535).astype(np.uint16)
        name = f"frame_{i:03d}.png"
        write_png(folder / "images" / name, rgb)
        write_png(folder / "depth" / name, depth_mm)
        write_png(folder / "instance" / name, ids)
        frames.append(
            {
                "file_path": f"images/{name}",
                "depth_file_path": f"depth/{name}",
                "instance_mask_path": f"instance/{name}",
                "transform_matrix": cam.c2w_gl.tolist(),
            }
        )
        ys, xs = np.nonzero(depth_mm > 0)
        pick = prng.choice(len(ys), size=min(per_view, len(ys)), replace=False)
        ys, xs = ys[pick], xs[pick]
        # Points come from the written millimetre depth, so they agree with what readers load.
        xyz.append(cam.unproject(depth_mm.astype(np.float64) / 1000.0)[ys, xs])
        rgbs.append(rgb[ys, xs])
        obs += [(i, float(x) + 0.5, float(y) + 0.5) for x, y in zip(xs, ys, strict=True)]
    return frames, np.concatenate(xyz), np.concatenate(rgbs), obs


def _transforms(cams: list[Camera], frames: list[dict]) -> dict[str, Any]:
    """transforms.json (nerfstudio): shared pinhole intrinsics, millimetre depth, per-frame paths."""
    c0 = cams[0]
    return {
        "camera_model": "PINHOLE",
        "fl_x": c0.fx,
        "fl_y": c0.fy,
        "cx": c0.cx,
        "cy": c0.cy,
        "w": c0.width,
        "h": c0.height,
        "k1": 0.0,
        "k2": 0.0,
        "p1": 0.0,
        "p2": 0.0,
        "camera_angle_x": 2 * math.atan(c0.width / (2 * c0.fx)),
        "depth_unit_scale_factor": 0.001,
        "frames": frames,
    }


def synthesize(
    out_dir: str | Path,
    seed: int = 0,
    objects: list[str] | None = None,
    views: int = 24,
    size: tuple[int, int] = (320, 240),
    supersample: int = 2,
    points: int = 4000,
    cache: str | Path | None = None,
    progress: bool = True,
    background: str = "instances",
) -> Path:
    """Write a synthetic table-top scene to ``out_dir`` and return its path.

    seed:        everything random (object choice, placement, yaw, lighting, camera jitter) follows it.
    objects:     catalogue names (``saaf.scene.synth.CATALOGUE``); None draws 7 with two look-alike groups.
    views:       number of cameras, spread over three rings around the objects.
    size:        (width, height) of the images in pixels.
    supersample: RGB is rendered at this factor and area-averaged.
    points:      number of surface points (from depth) written to sparse/0/points3D.txt.
    cache:       cache folder with the fetched assets (default ``$SAAF_CACHE`` or ``~/.cache/saaf``).
    background:  "instances" writes table, floor and walls as instances of kind "background"; "zero"
                 writes them as id 0 with no instance entry (as scenes made by other tools do).

    An existing ``out_dir`` is replaced only if it is empty or holds a scene (transforms.json).
    """
    out_dir = Path(out_dir)
    w, h = (int(v) for v in size)
    if views < 2:
        raise SaafError("--views", f"need at least 2 views, got {views}")
    if w < 16 or h < 16:
        raise SaafError("--size", f"image size {w}x{h} is too small (at least 16x16)")
    if supersample < 1:
        raise SaafError("supersample", f"must be >= 1, got {supersample}")
    if background not in BACKGROUND_MODES:
        raise SaafError("--background", f"must be one of {', '.join(BACKGROUND_MODES)}, got {background!r}")
    if out_dir.exists() and any(out_dir.iterdir()) and not (out_dir / "transforms.json").exists():
        raise SaafError(out_dir, "exists, is not empty and is not a scene; choose another output folder")
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    specs = resolve(objects, rng)
    shapes = build_shapes(specs, rng, Path(cache) if cache is not None else None)
    assets = robosuite_assets(cache)
    room = _room(rng, assets)
    light = _light(rng)

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = make_temp_dir(out_dir.parent, f".{out_dir.name}.")  # umask modes, not mkdtemp's 0700
    try:
        with World() as world:
            bodies, instances, verts = _settle(world, specs, shapes, room, rng, seed, background)
            allv = np.concatenate(verts)
            target = np.array([*(allv[:, :2].min(0) + allv[:, :2].max(0)) / 2, TABLE_HEIGHT + 0.03])
            box_corners = np.concatenate([_box_corners(v) for v in verts])
            cams = _cameras(views, (w, h), target, box_corners, rng)
            frames, xyz, rgb, obs = _render_views(
                world, cams, light, bodies, tmp, supersample, points, rng, progress
            )
        write_json(tmp / "transforms.json", _transforms(cams, frames))
        write_colmap_text(
            tmp / "sparse" / "0", cams, [f"frame_{i:03d}.png" for i in range(views)], xyz, rgb, obs
        )
        synth_meta = {
            "seed": seed,
            "objects": [s.name for s in specs],
            "views": views,
            "size": [w, h],
            "supersample": supersample,
            "background": background,
            "assets": "robosuite" if assets is not None else "procedural stand-ins",
            "light": {"direction": list(light.direction), "ambient": light.ambient, "diffuse": light.diffuse},
            "seconds": round(time.perf_counter() - t0, 2),
        }
        write_json(tmp / "scene.json", {"background_id": 0, "instances": instances, "synth": synth_meta})
        write_json(tmp / "queries.json", make_queries(instances))
        _replace_dir(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


def _replace_dir(tmp: Path, out_dir: Path) -> None:
    """Move the finished folder ``tmp`` onto ``out_dir`` (which may hold an older scene)."""
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    if out_dir.exists():
        trash = out_dir.with_name(f".{out_dir.name}.old-{os.getpid()}")
        os.replace(out_dir, trash)
        os.replace(tmp, out_dir)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.replace(tmp, out_dir)


def _code_key() -> str:
    """Hash of this package's source: a changed generator invalidates cached built-in scenes."""
    h = hashlib.sha1()
    for p in sorted(Path(__file__).parent.glob("*.py")):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:12]


def builtin_scene(cache_dir: str | Path | None = None, progress: bool = False) -> Path:
    """The built-in scene (7 objects incl. red/green apple and red/blue mug, 24 views, 320x240).

    Synthesised on first use and cached under ``cache_dir`` (default ``<cache>/scenes``), keyed by the
    generator's source, so later calls return at once.
    """
    assets = "robosuite" if robosuite_assets() is not None else "procedural"
    key = hashlib.sha1(
        json.dumps({"code": _code_key(), "assets": assets, "objects": BUILTIN_OBJECTS}).encode()
    ).hexdigest()[:12]
    root = Path(cache_dir) if cache_dir is not None else cache_root() / "scenes"
    path = root / f"builtin-{key}"
    if (path / "scene.json").is_file():
        return path
    root.mkdir(parents=True, exist_ok=True)
    tmp = make_temp_dir(root, ".builtin-")
    synthesize(tmp / "scene", seed=0, objects=list(BUILTIN_OBJECTS), progress=progress)
    try:
        os.replace(tmp / "scene", path)
    except OSError:
        if not (path / "scene.json").is_file():  # another process finishing first is fine
            raise
    shutil.rmtree(tmp, ignore_errors=True)
    return path
