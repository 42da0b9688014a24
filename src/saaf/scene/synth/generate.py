"""Write a synthetic table-top scene with ground truth in the docs/SCENE_FORMAT.md layout."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import re
import shutil
import time
from pathlib import Path
from typing import Any, get_args

import numpy as np
from PIL import Image
from tqdm import tqdm

from saaf.errors import SaafError
from saaf.io import cache_root, make_temp_dir, read_image, read_json, write_json, write_png
from saaf.scene.camera import Camera, look_at_gl
from saaf.scene.synth import meshes, textures
from saaf.scene.synth import room as room_layout
from saaf.scene.synth.assets import robosuite_assets
from saaf.scene.synth.catalogue import BUILTIN_OBJECTS, ObjectSpec, Shape, build_shapes, resolve
from saaf.scene.synth.config import Background, Layout, Style, SynthConfig
from saaf.scene.synth.framing import FOV_Y_DEG, _background_entry, _box_corners, _fit_distance, _object_entry
from saaf.scene.synth.ground_truth import make_queries, write_colmap_text
from saaf.scene.synth.render import Light, World

TABLE_SIZE = (1.2, 0.8)  # metres, x by y
TABLE_HEIGHT = 0.75  # top surface above the floor
ROOM_HALF = 2.2  # walls at +-ROOM_HALF in x and y
WALL_HEIGHT = 2.4
RINGS = (24.0, 40.0, 58.0)  # camera elevations in degrees


def _tiled(tex: np.ndarray, reps: int) -> np.ndarray:
    return np.ascontiguousarray(np.tile(tex, (reps, reps, 1)))


def _room(
    rng: np.random.Generator, assets: Path | None, style: np.random.Generator | None = None
) -> dict[str, tuple[Shape, list, tuple]]:
    """Table, floor and walls: (shape, collision boxes, scene.json text) per background instance.

    ``style`` (the "varied" style's own generator) replaces the default surfaces with ones drawn from
    ``TABLE_STYLES``, ``FLOOR_STYLES`` and ``WALL_STYLES``; the default ones are still built first so that
    ``rng`` is consumed exactly as in the default style.
    """

    def photo(name: str, fallback: np.ndarray, side: int = 512) -> np.ndarray:
        if assets is None:
            return fallback
        # Room surfaces are tiled; a 512 px tile keeps the texture small enough to load fast.
        img = Image.fromarray(read_image(assets / "textures" / name)[..., :3])
        return np.asarray(img.resize((side, side), Image.Resampling.LANCZOS))

    wood = photo("light-wood.png", textures.wood(rng))
    floor_tex = photo("light-gray-floor-tile.png", textures.tiles((0.75, 0.74, 0.72), rng))
    wall_tex = photo("cream-plaster.png", textures.mottled((0.9, 0.86, 0.78), rng, (256, 256), 0.06, 0.02))
    text = dict(BACKGROUND)
    if style is not None:
        picks = {}
        for name, options in (("table", TABLE_STYLES), ("floor", FLOOR_STYLES), ("wall", WALL_STYLES)):
            color, desc, make = options[int(style.integers(len(options)))]
            picks[name] = make(style)
            label, sup, _, _ = BACKGROUND[name]
            text[name] = (label, sup, color, desc)
        wood, floor_tex, wall_tex = picks["table"], picks["floor"], picks["wall"]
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
        "table": (Shape(table, wood, source="room"), table_col, text["table"]),
        "floor": (Shape(floor, _tiled(floor_tex, 3), source="room"), floor_col, text["floor"]),
        "wall": (Shape(meshes.merge(walls), _tiled(wall_tex, 2), source="room"), [], text["wall"]),
    }


# (label, supercategories, colour, description) of the default surfaces.
BACKGROUND = {
    "table": ("table", ["furniture"], "light wood", "a light wooden table"),
    "floor": ("floor", [], "light grey", "a light grey tiled floor"),
    "wall": ("wall", [], "cream", "a cream plastered wall"),
}

# The "varied" style's surfaces: (colour, description, texture from a generator) per option.
TABLE_STYLES = [
    ("dark brown", "a dark walnut table", lambda r: textures.wood(r, color=(0.36, 0.22, 0.12))),
    (
        "white",
        "a white laminate table",
        lambda r: textures.mottled((0.9, 0.9, 0.88), r, (256, 256), 0.04, 0.02),
    ),
    (
        "red and white",
        "a table under a red and white checked cloth",
        lambda r: textures.checker((0.75, 0.12, 0.1), (0.93, 0.92, 0.9), r),
    ),
    ("grey", "a grey marble table", lambda r: textures.marble((0.8, 0.8, 0.78), (0.35, 0.35, 0.38), r)),
    ("black", "a black table", lambda r: textures.mottled((0.13, 0.13, 0.14), r, (256, 256), 0.1, 0.03)),
]
FLOOR_STYLES = [
    ("brown", "a wooden plank floor", lambda r: textures.planks((0.55, 0.38, 0.22), r)),
    (
        "dark grey",
        "a dark grey tiled floor",
        lambda r: textures.tiles((0.3, 0.3, 0.32), r, grout=(0.15, 0.15, 0.15)),
    ),
    ("blue", "a blue carpet", lambda r: textures.mottled((0.2, 0.3, 0.55), r, (256, 256), 0.15, 0.15)),
    ("beige", "a beige stone floor", lambda r: textures.tiles((0.78, 0.7, 0.58), r, n=3)),
]
WALL_STYLES = [
    (
        "pale blue",
        "a pale blue painted wall",
        lambda r: textures.mottled((0.7, 0.8, 0.9), r, (256, 256), 0.05, 0.02),
    ),
    (
        "sage green",
        "a sage green wall",
        lambda r: textures.mottled((0.62, 0.7, 0.56), r, (256, 256), 0.05, 0.02),
    ),
    ("grey", "a grey plastered wall", lambda r: textures.mottled((0.6, 0.6, 0.6), r, (256, 256), 0.08, 0.03)),
    (
        "terracotta",
        "a terracotta wall",
        lambda r: textures.mottled((0.72, 0.42, 0.3), r, (256, 256), 0.06, 0.02),
    ),
]


def _place(
    radii: list[float], rng: np.random.Generator, gap: float = 0.02, start: tuple[float, float] = (0.16, 0.12)
) -> list[np.ndarray]:
    """Non-overlapping xy positions (discs of ``radii``) in a region (half sizes ``start``) that grows
    until they fit."""
    half = np.array(start)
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


def _varied_light(rng: np.random.Generator) -> Light:
    """The "varied" style's light: any azimuth, lower or higher sun, dimmer or brighter, tinted."""
    az, el = rng.uniform(0, 2 * np.pi), rng.uniform(math.radians(30), math.radians(80))
    tint = np.array([(1.0, 0.9, 0.75), (0.8, 0.9, 1.0), (1.0, 1.0, 1.0)][int(rng.integers(3))])
    return Light(
        direction=(math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)),
        ambient=float(rng.uniform(0.3, 0.62)),
        diffuse=float(rng.uniform(0.4, 0.75)),
        color=tuple(float(c) for c in tint),
    )


def _settle(
    world: World,
    specs: list[ObjectSpec],
    shapes: list[Shape],
    room: dict,
    rng: np.random.Generator,
    seed: int,
    background: str = "instances",
    layout: str = "spread",
    footprints: list[np.ndarray] | None = None,
) -> tuple[dict[int, int], list[dict[str, Any]], list[np.ndarray]]:
    """Drop the objects just above the table, let physics settle them, and read back where they are.

    Returns the map pybullet body id -> instance id (objects 1..N, then table, floor, wall), the
    scene.json instances, and each object's world-space vertices [N_k, 3]. With ``background="zero"``
    table, floor and walls are written as id 0 with no instance entry, as scenes from other tools are.
    ``layout="clutter"`` packs the objects: each keeps only the disc inscribed in its footprint, with no
    gap, in a region that starts half as large, so neighbours touch and hide parts of each other.
    ``footprints`` ([2] xy sizes per object, default the shapes') are what the placement makes room for.
    """
    bodies: dict[int, int] = {}
    feet = footprints if footprints is not None else [s.mesh.extent[:2] for s in shapes]
    if layout == "clutter":
        radii = [0.5 * float(max(f)) for f in feet]
        xy = _place(radii, rng, gap=0.0, start=(0.08, 0.06))
    else:
        radii = [0.5 * float(np.hypot(*f)) for f in feet]
        xy = _place(radii, rng)
    obj_bodies = []
    for k, (spec, shape, p) in enumerate(zip(specs, shapes, xy, strict=True)):
        yaw = float(rng.uniform(0, 2 * np.pi))
        b = world.add(shape, (float(p[0]), float(p[1]), TABLE_HEIGHT + 0.01), yaw, mass=spec.mass)
        bodies[b] = k + 1
        obj_bodies.append(b)
    bg_ids = {}
    for name, (shape, boxes, _) in room.items():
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
        instances.append(_object_entry(k + 1, spec, v, T, shape.source))
    for name, (shape, _, bg_text) in room.items():
        if background == "zero":
            break
        instances.append(_background_entry(bg_ids[name], name, bg_text, shape.mesh.vertices))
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


# Shrunk objects are scaled until their largest bounding-box face is SMALL_SIZE squared (4.8 cm², a
# 2.4 cm ball): ~150-400 px in their best 320x240 view of a 7-object scene (full size: 1300-5000 px).
SMALL_SIZE = SynthConfig.small_size
_DEFAULT = SynthConfig()


def _check_choice(option: str, value: str, choices: Any) -> None:
    if value not in get_args(choices):
        raise SaafError(option, f"must be one of {', '.join(get_args(choices))}, got {value!r}")


def synthesize(
    out_dir: str | Path,
    config: SynthConfig | None = None,
    *,
    cache: str | Path | None = None,
    progress: bool = True,
    force: bool = False,
    **settings: Any,
) -> Path:
    """Write a synthetic table-top scene to ``out_dir`` and return its path.

    config:   the scene's settings (``SynthConfig``; its fields' docstrings say what each does); default
              ``SynthConfig()``. ``settings`` replace single fields of it: ``synthesize(out, seed=3,
              layout="room")``; ``objects`` may be any sequence of catalogue names (None: draw).
    cache:    cache folder with the fetched assets (default ``$SAAF_CACHE`` or ``~/.cache/saaf``).
    progress: show a progress bar over the views.
    force:    write into a folder holding files ``synth`` did not write (they are kept).

    An existing ``out_dir`` that holds an earlier synthetic scene and nothing else is replaced; any
    other file there makes this a ``SaafError`` unless ``force``. Other files are never removed.
    """
    if "objects" in settings:
        settings["objects"] = tuple(settings["objects"] or ())
    cfg = dataclasses.replace(config or SynthConfig(), **settings)
    objects = list(cfg.objects) or None
    out_dir = Path(out_dir)
    w, h = (int(v) for v in cfg.image_size)
    if cfg.views < 2:
        raise SaafError("--views", f"need at least 2 views, got {cfg.views}")
    if w < 16 or h < 16:
        raise SaafError("--size", f"image size {w}x{h} is too small (at least 16x16)")
    if cfg.supersample < 1:
        raise SaafError("--supersample", f"must be >= 1, got {cfg.supersample}")
    _check_choice("--background", cfg.background, Background)
    _check_choice("--layout", cfg.layout, Layout)
    _check_choice("--style", cfg.style, Style)
    if objects is not None and (cfg.count is not None or cfg.lookalikes is not None or cfg.extended):
        raise SaafError(
            "--objects", "names the objects; --count, --lookalikes and --extended only shape a draw"
        )
    if cfg.layout == "room" and (cfg.style != "default" or cfg.extended):
        raise SaafError(
            "--layout",
            "room has its own surfaces and draws from the whole catalogue; "
            "--style and --extended shape the table-top layouts",
        )
    if not (math.isfinite(cfg.small_size) and 0.01 <= cfg.small_size <= 0.2):
        raise SaafError("--small-size", f"must be 0.01 to 0.2 metres, got {cfg.small_size}")
    _check_out_dir(out_dir, force)  # before the work: fail fast
    t0 = time.perf_counter()
    rng = np.random.default_rng(cfg.seed)
    if cfg.layout == "room":
        # The room draws from the whole catalogue (extended and room entries included).
        specs = room_layout.resolve_room(objects, rng, 30 if cfg.count is None else cfg.count, cfg.lookalikes)
        plan = room_layout.room_plan(len(specs))
    else:
        specs = resolve(objects, rng, 7 if cfg.count is None else cfg.count, cfg.lookalikes, cfg.extended)
    if not 0 <= cfg.small <= len(specs):
        raise SaafError("--small", f"must be 0 to {len(specs)} (the number of objects), got {cfg.small}")
    shapes = build_shapes(specs, rng, Path(cache) if cache is not None else None)
    if cfg.layout == "room":
        shapes, _ = room_layout.build_room_shapes(shapes, np.random.default_rng([cfg.seed, 3]))
    # Variants draw from their own generators, so that the objects and placement of a seed stay those
    # of its default scene (and the default scene stays bit for bit what it was).
    shrunk = sorted(np.random.default_rng([cfg.seed, 2]).permutation(len(specs))[: cfg.small].tolist())
    # Shrunk objects keep their full-size room on the table: the layout and the camera framing stay
    # those of the full-size scene, so the shrunk objects really are small in the images.
    footprints = [sh.mesh.extent[:2].copy() for sh in shapes]
    for k in shrunk:
        sh = shapes[k]
        e = sh.mesh.extent
        # The largest face, not the longest side: a shrunk bottle stays as visible as a shrunk ball.
        scale = min(1.0, cfg.small_size / float(np.sqrt(max(e[0] * e[2], e[1] * e[2], e[0] * e[1]))))
        shapes[k] = Shape(sh.mesh.transformed(scale=scale), sh.texture, sh.rgba, sh.source)
    assets = robosuite_assets(cache)
    style_rng = np.random.default_rng([cfg.seed, 1]) if cfg.style == "varied" else None
    room = room_layout.room_furniture(rng, plan) if cfg.layout == "room" else _room(rng, assets, style_rng)
    light = _light(rng)
    if style_rng is not None:
        light = _varied_light(style_rng)

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = make_temp_dir(out_dir.parent, f".{out_dir.name}.")  # umask modes, not mkdtemp's 0700
    try:
        with World() as world:
            if cfg.layout == "room":
                bodies, instances, verts, groups = room_layout.settle_room(
                    world, specs, shapes, room, rng, cfg.seed, cfg.background, plan
                )
                cams = room_layout.room_cameras(cfg.views, (w, h), verts, groups, rng, plan)
            else:
                bodies, instances, verts = _settle(
                    world, specs, shapes, room, rng, cfg.seed, cfg.background, cfg.layout, footprints
                )
                allv = np.concatenate(verts)
                target = np.array([*(allv[:, :2].min(0) + allv[:, :2].max(0)) / 2, TABLE_HEIGHT + 0.03])
                box_corners = np.concatenate([_box_corners(v) for v in verts])
                cams = _cameras(cfg.views, (w, h), target, box_corners, rng)
            frames, xyz, rgb, obs = _render_views(
                world, cams, light, bodies, tmp, cfg.supersample, cfg.points, rng, progress
            )
        write_json(tmp / "transforms.json", _transforms(cams, frames))
        write_colmap_text(
            tmp / "sparse" / "0", cams, [f"frame_{i:03d}.png" for i in range(cfg.views)], xyz, rgb, obs
        )
        synth_meta = {
            "seed": cfg.seed,
            "objects": [s.name for s in specs],
            "views": cfg.views,
            "size": [w, h],
            "supersample": cfg.supersample,
            "background": cfg.background,
            "assets": "robosuite" if assets is not None else "procedural stand-ins",
            "light": {"direction": list(light.direction), "ambient": light.ambient, "diffuse": light.diffuse},
            "seconds": round(time.perf_counter() - t0, 2),
        }
        variant = {
            k: v
            for k, v in [
                ("count", cfg.count),
                ("lookalikes", cfg.lookalikes),
                ("extended", cfg.extended),
                ("layout", cfg.layout),
                ("small", [specs[k].name for k in shrunk]),
                ("style", cfg.style),
            ]
            if v != ([] if k == "small" else getattr(_DEFAULT, k))
        }
        if shrunk:
            variant["small_size"] = cfg.small_size
        if style_rng is not None:
            variant["surfaces"] = {name: text[3] for name, (_, _, text) in room.items()}
            synth_meta["light"]["color"] = list(light.color)
        if variant:  # only variants say so: the default scene.json stays as it was
            synth_meta["variant"] = variant
        write_json(tmp / "scene.json", {"background_id": 0, "instances": instances, "synth": synth_meta})
        write_json(tmp / "queries.json", make_queries(instances))
        _move_into(tmp, out_dir, force)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


# What synth writes besides the fixed files: one PNG per frame in each of these folders.
_FRAME_FILE = re.compile(r"(images|depth|instance)/frame_\d{3,}\.png")
_FIXED_FILES = (
    "scene.json",
    "transforms.json",
    "queries.json",
    "sparse/0/cameras.txt",
    "sparse/0/images.txt",
    "sparse/0/points3D.txt",
)


def synth_files(folder: Path) -> set[str] | None:
    """Relative paths of the files an earlier ``synth`` wrote into ``folder`` (None: no synthetic scene).

    Read from the folder itself (scene.json's ``synth`` block, transforms.json's frames), and only names
    synth itself uses count, so a doctored transforms.json cannot make another file look like synth's.
    """
    try:
        meta, tf = read_json(folder / "scene.json"), read_json(folder / "transforms.json")
    except SaafError:
        return None
    if not isinstance(meta, dict) or not isinstance(meta.get("synth"), dict) or not isinstance(tf, dict):
        return None
    files = set(_FIXED_FILES)
    for f in tf.get("frames", []) if isinstance(tf.get("frames"), list) else []:
        for key in ("file_path", "depth_file_path", "instance_mask_path"):
            if isinstance(f, dict) and isinstance(f.get(key), str) and _FRAME_FILE.fullmatch(f[key]):
                files.add(f[key])
    return files


def _check_out_dir(out_dir: Path, force: bool) -> tuple[set[str], bool]:
    """Refuse an output folder holding files synth did not write (unless ``force``).

    Returns the files an earlier synth wrote there (to be replaced) and whether other files are present.
    """
    if out_dir.is_symlink() or (out_dir.exists() and not out_dir.is_dir()):
        raise SaafError(out_dir, "exists and is not a folder; choose another output folder")
    if not out_dir.exists():
        return set(), False
    ours = synth_files(out_dir) or set()
    dirs = {p.as_posix() for f in ours for p in Path(f).parents} | {"sparse"}
    foreign = []
    for root, subdirs, files in os.walk(out_dir):
        rel_root = Path(root).relative_to(out_dir)
        foreign += [(rel_root / n).as_posix() for n in files if (rel_root / n).as_posix() not in ours]
        for n in subdirs:
            rel = (rel_root / n).as_posix()
            if (Path(root) / n).is_symlink() or (rel not in dirs and not any(os.scandir(Path(root) / n))):
                foreign.append(rel + "/")  # a link or an empty folder of the user's is theirs too
    if foreign and not force:
        shown = ", ".join(sorted(foreign)[:3]) + (", ..." if len(foreign) > 3 else "")
        raise SaafError(
            out_dir,
            f"holds {len(foreign)} file(s) that saaf synth did not write ({shown}); choose another "
            "output folder, or pass --force to write the scene beside them (they are kept)",
        )
    return ours, bool(foreign)


def _move_into(tmp: Path, out_dir: Path, force: bool) -> None:
    """Put the finished scene ``tmp`` at ``out_dir``.

    A missing, empty or synth-only ``out_dir`` is swapped for ``tmp`` whole. When other files are
    present (``force``), the new files are moved in one by one, scene.json last, and only files the
    earlier synth wrote and this one did not are removed: nothing else in the folder is touched.
    """
    # Checked again: files may have appeared while the scene was rendered.
    old_files, merge = _check_out_dir(out_dir, force)
    if not out_dir.exists():
        os.replace(tmp, out_dir)
        return
    if not merge:
        trash = out_dir.with_name(f".{out_dir.name}.old-{os.getpid()}")
        os.replace(out_dir, trash)
        os.replace(tmp, out_dir)
        shutil.rmtree(trash, ignore_errors=True)
        return
    new_files = [(Path(r) / f).relative_to(tmp).as_posix() for r, _, files in os.walk(tmp) for f in files]
    last = ["queries.json", "transforms.json", "scene.json"]
    for rel in sorted(new_files, key=lambda r: (last.index(r) if r in last else -1, r)):
        dest = out_dir / rel
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.replace(tmp / rel, dest)
    for rel in sorted(old_files - set(new_files)):
        (out_dir / rel).unlink(missing_ok=True)
    shutil.rmtree(tmp, ignore_errors=True)


def _code_key() -> str:
    """Hash of this package's source and data: a changed generator or catalogue invalidates cached
    built-in scenes."""
    h = hashlib.sha1()
    for p in sorted([*Path(__file__).parent.glob("*.py"), *Path(__file__).parent.glob("*.json")]):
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
