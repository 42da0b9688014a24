"""The catalogue of table-top objects: names, ground-truth text, and how to build each one's mesh.

The entries are data, one row each in ``catalogue.json`` (name, label, category, supercategories,
colour, description, mass, and a ``shape`` that names a builder of ``SHAPES`` with its parameters);
``object_spec`` turns a row into an ``ObjectSpec``. Look-alikes share a ``category`` (apples, mugs,
bottles, cans, balls) so that a category query is ambiguous; ``supercategories`` go from specific to
general and are shared across categories ("fruit", "container", "toy"). ``description`` is the sentence
the simulated image encoder embeds for the object.
"""

from __future__ import annotations

import functools
import inspect
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from saaf.errors import SaafError
from saaf.io import read_image, read_json
from saaf.scene.synth import meshes, textures
from saaf.scene.synth.assets import pybullet_data_dir, robosuite_assets
from saaf.scene.synth.meshes import Mesh
from saaf.scene.synth.textures import RGB


@dataclass
class Shape:
    """What the renderer needs for one object: a mesh (z up, resting on z = 0), a texture, a tint.

    texture: [H, W, 3] uint8 (row 0 = v 1) or None for a flat colour.
    rgba:    colour multiplied with the texture (pybullet's ``rgbaColor``).
    source:  "pybullet_data", "robosuite" or "procedural".
    """

    mesh: Mesh
    texture: np.ndarray | None
    rgba: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    source: str = "procedural"


@dataclass
class BuildContext:
    """Where assets come from, plus the names of objects that fell back to procedural stand-ins."""

    robosuite: Path | None
    pybullet: Path = field(default_factory=pybullet_data_dir)
    fallbacks: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class ObjectSpec:
    """One catalogue entry. ``make(ctx, rng)`` builds its Shape (deterministic given ``rng``)."""

    name: str
    label: str
    category: str
    supercategories: tuple[str, ...]
    color: str
    description: str
    make: Callable[[BuildContext, np.random.Generator], Shape]
    mass: float = 0.2
    # Entries added for the scene suite (look-alike groups of three, naturally small objects) are drawn
    # only when asked for, so that the random draws of existing seeds stay what they were.
    extended: bool = False
    # Entries added for the room layout (more mugs, books, bowls) are drawn only by it: table-top draws,
    # extended ones included, stay what they were.
    room: bool = False
    # Entries added for the large room (more than 30 objects: more mugs, balls, books, bowls, bottles,
    # boxes and cartons) are drawn only by it, so that the 6 x 6 m room's draws stay what they were.
    large: bool = False


def _rot_x(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def cylindrical_uvs(mesh: Mesh) -> Mesh:
    """Give a mesh without texture coordinates a cylindrical mapping about z (u around, v up)."""
    v = mesh.vertices
    lo, hi = v[:, 2].min(), v[:, 2].max()
    u = (np.arctan2(v[:, 1], v[:, 0]) + np.pi) / (2 * np.pi)
    uv = np.stack([u, (v[:, 2] - lo) / max(hi - lo, 1e-9)], 1)
    return Mesh(v, uv, mesh.normals, mesh.faces)


# ---- shape builders: a catalogue row's "shape" names one ("kind") and gives its parameters ------------
# Each takes the build context, a generator and the row's parameters, and returns the object's Shape.
def _apple(ctx: BuildContext, rng: np.random.Generator, color: RGB, radius: float) -> Shape:
    return Shape(meshes.apple(radius), textures.apple_skin(color, rng))


def _mug(ctx: BuildContext, rng: np.random.Generator, color: RGB, scale: float = 1.0) -> Shape:
    m = meshes.load_obj(ctx.pybullet / "objects" / "mug.obj").transformed(scale=scale)
    # The shipped mug has no texture coordinates: map one so the glaze can carry some variation.
    m = cylindrical_uvs(m.rest_on_ground())
    return Shape(m, textures.mottled(color, rng, amount=0.05, speckle=0.03), source="pybullet_data")


def _pybullet(
    ctx: BuildContext,
    rng: np.random.Generator,
    obj: str,
    texture: str,
    scale: float,
    rot_x: float | None = None,
) -> Shape:
    """A mesh shipped with pybullet with its own texture, scaled (and turned about x: duck.obj is y-up)."""
    m = meshes.load_obj(ctx.pybullet / obj).transformed(None if rot_x is None else _rot_x(rot_x), scale)
    return Shape(m.rest_on_ground(), read_image(ctx.pybullet / texture)[..., :3], source="pybullet_data")


# Skins of a sphere: a texture function of saaf.scene.synth.textures, called with the row's arguments.
SKINS: dict[str, Callable[..., np.ndarray]] = {
    "mottled": textures.mottled,
    "dimpled": textures.dimpled,
    "ball_pattern": textures.ball_pattern,
}


def _sphere(
    ctx: BuildContext,
    rng: np.random.Generator,
    radius: float,
    skin: str,
    squash: tuple[float, float, float] = (1.0, 1.0, 1.0),
    **texture: Any,
) -> Shape:
    """Fruit, balls and the stand-in lemon and loaf: a (squashed) sphere whose texture is
    ``SKINS[skin](rng=rng, **texture)``."""
    return Shape(meshes.sphere(radius, squash=squash), SKINS[skin](rng=rng, **texture))


def _bottle(
    ctx: BuildContext,
    rng: np.random.Generator,
    body: RGB,
    cap: RGB,
    label: RGB,
    height: float,
    radius: float,
    neck: float,
) -> Shape:
    m = meshes.bottle(radius, height, neck, height * 0.3)
    tex = textures.banded([(0.03, body), (0.93, body), (1.0, cap)], rng)
    return Shape(m, textures.label_band(tex, (0.25, 0.5), label, rng))


def _can(ctx: BuildContext, rng: np.random.Generator, body: RGB, label: RGB) -> Shape:
    """The stand-in soda can (robosuite's can when its assets are fetched)."""
    tex = textures.banded([(0.08, (0.75, 0.75, 0.78)), (0.92, body), (1.0, (0.75, 0.75, 0.78))], rng)
    return Shape(meshes.cylinder(0.031, 0.1), textures.label_band(tex, (0.4, 0.6), label, rng))


def _box(ctx: BuildContext, rng: np.random.Generator, size: tuple, color: RGB, label: RGB) -> Shape:
    """A printed box (the stand-in cereal box and milk carton)."""
    tex = textures.label_band(textures.mottled(color, rng, (128, 128), 0.05, 0.03), (0.3, 0.7), label, rng)
    return Shape(meshes.box(size), tex)


def _book(
    ctx: BuildContext, rng: np.random.Generator, color: RGB, size: tuple = (0.15, 0.21, 0.035)
) -> Shape:
    """A closed book lying flat: a coloured cover box with a pale band of page edges round the sides."""
    tex = textures.label_band(
        textures.mottled(color, rng, (128, 128), 0.04, 0.02), (0.2, 0.8), (0.93, 0.9, 0.82), rng
    )
    return Shape(meshes.box(size), tex)


def _bowl(
    ctx: BuildContext, rng: np.random.Generator, color: RGB, radius: float = 0.075, height: float = 0.05
) -> Shape:
    """A solid bowl turned on a lathe (foot, flaring side, rim, a shallow well)."""
    r = np.array([0.0, 0.45, 0.5, 0.8, 0.97, 1.0, 0.92, 0.0]) * radius
    z = np.array([0.0, 0.0, 0.08, 0.35, 0.8, 1.0, 1.0, 0.45]) * height
    return Shape(meshes.lathe(r, z), textures.mottled(color, rng, amount=0.04, speckle=0.02))


# Channel swaps turn the red soda livery blue or green while keeping its print: same-shape look-alikes.
_RECOLOR: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "swap_red_blue": lambda tex: np.ascontiguousarray(tex[..., ::-1]),
    "swap_red_green": lambda tex: np.ascontiguousarray(tex[..., [1, 0, 2]]),
}


def _robosuite(
    ctx: BuildContext,
    rng: np.random.Generator,
    mesh: str,
    texture: str,
    scale: float | tuple,
    fallback: dict[str, Any],
    recolor: str | None = None,
) -> Shape:
    """A robosuite mesh with its photo texture, or the ``fallback`` shape (with a warning) when missing."""
    if ctx.robosuite is None:
        ctx.fallbacks.append(mesh)
        return build_shape(fallback, ctx, rng)
    m = meshes.load_obj(ctx.robosuite / "objects" / "meshes" / f"{mesh}.obj")
    tex = read_image(ctx.robosuite / "textures" / texture)[..., :3]
    if recolor is not None:
        tex = _RECOLOR[recolor](tex)
    return Shape(m.transformed(scale=np.asarray(scale)).rest_on_ground(), tex, source="robosuite")


SHAPES: dict[str, Callable[..., Shape]] = {
    "apple": _apple,
    "mug": _mug,
    "pybullet": _pybullet,
    "sphere": _sphere,
    "bottle": _bottle,
    "can": _can,
    "box": _box,
    "book": _book,
    "bowl": _bowl,
    "robosuite": _robosuite,
}


def _tuples(v: Any) -> Any:
    """JSON lists as tuples (colours, sizes), nested parameter tables kept as they are."""
    return tuple(_tuples(x) for x in v) if isinstance(v, list) else v


def build_shape(shape: dict[str, Any], ctx: BuildContext, rng: np.random.Generator) -> Shape:
    """The Shape a catalogue row's ``shape`` table describes: ``SHAPES[kind](ctx, rng, **parameters)``."""
    params = {k: _tuples(v) for k, v in shape.items() if k != "kind"}
    return SHAPES[shape["kind"]](ctx, rng, **params)


def _check_shape(name: str, shape: dict[str, Any]) -> None:
    """Refuse a row whose shape kind, parameters or recolouring do not exist, when the catalogue is
    read rather than when an object is first rendered."""
    fn = SHAPES.get(shape.get("kind", ""))
    if fn is None:
        raise SaafError(CATALOGUE_FILE, f"{name}: unknown shape kind {shape.get('kind')!r}")
    params = {k: v for k, v in shape.items() if k != "kind"}
    try:
        inspect.signature(fn).bind(None, None, **params)
    except TypeError as e:
        raise SaafError(CATALOGUE_FILE, f"{name}: shape {shape['kind']!r}: {e}") from None
    if "skin" in shape and shape["skin"] not in SKINS:
        raise SaafError(CATALOGUE_FILE, f"{name}: unknown skin {shape['skin']!r}")
    if shape.get("recolor") not in (None, *_RECOLOR):
        raise SaafError(CATALOGUE_FILE, f"{name}: unknown recolor {shape['recolor']!r}")
    if "fallback" in shape:
        _check_shape(name, shape["fallback"])


def object_spec(row: dict[str, Any]) -> ObjectSpec:
    """One catalogue row (an entry of catalogue.json) as an ObjectSpec."""
    shape = row["shape"]
    _check_shape(row["name"], shape)
    return ObjectSpec(
        name=row["name"],
        label=row["label"],
        category=row["category"],
        supercategories=tuple(row["supercategories"]),
        color=row["color"],
        description=row["description"],
        make=functools.partial(build_shape, shape),
        mass=row["mass"],
        extended=row.get("extended", False),
        room=row.get("room", False),
        large=row.get("large", False),
    )


# The catalogue is data: one row per object in catalogue.json, in draw order (the order is part of what
# a seed draws, so new rows go at the end). Rows marked "extended" (a third apple, can, bottle and rubber
# ball; lime, plum, golf ball) and "room" (more mugs, books, bowls, an orange) are drawn only when asked;
# rows marked "large" as well (room.LARGE_ROOM) only by a room of more than 30 objects.
CATALOGUE_FILE = Path(__file__).with_name("catalogue.json")
CATALOGUE: dict[str, ObjectSpec] = {s.name: s for s in map(object_spec, read_json(CATALOGUE_FILE))}

# The built-in scene: two same-category pairs (apples, mugs) plus lemon, duck and bread; "fruit" and
# "food" are shared by three and four objects.
BUILTIN_OBJECTS = ["red_apple", "green_apple", "red_mug", "blue_mug", "lemon", "duck", "bread"]


def resolve(
    names: list[str] | None,
    rng: np.random.Generator,
    count: int = 7,
    lookalikes: int | None = None,
    extended: bool = False,
) -> list[ObjectSpec]:
    """Catalogue entries by name, or ``count`` entries drawn with ``rng``.

    A draw holds two look-alike groups (same category) so that category queries are ambiguous: by
    default groups of two or three; ``lookalikes=k`` draws only from categories with at least k members
    and takes k of each. ``extended`` adds the suite's extra entries to what can be drawn.
    """
    if names is not None:
        unknown = [n for n in names if n not in CATALOGUE]
        if unknown:
            raise SaafError(
                "--objects", f"unknown object(s) {', '.join(unknown)}; choose from {', '.join(CATALOGUE)}"
            )
        if len(set(names)) != len(names):
            raise SaafError("--objects", "an object is listed twice")
        if not names:
            raise SaafError("--objects", "no objects given")
        return [CATALOGUE[n] for n in names]
    pool = [s.name for s in CATALOGUE.values() if (extended or not s.extended) and not s.room]
    if not 1 <= count <= len(pool):
        more = "" if extended else f"; {sum(not s.room for s in CATALOGUE.values())} with --extended"
        raise SaafError("--count", f"must be 1 to {len(pool)} (objects that can be drawn{more}), got {count}")
    if lookalikes is not None and lookalikes < 2:
        raise SaafError("--lookalikes", f"a look-alike group needs at least 2 objects, got {lookalikes}")
    by_cat: dict[str, list[str]] = {}
    for n in pool:
        by_cat.setdefault(CATALOGUE[n].category, []).append(n)
    groups = [g for g in by_cat.values() if len(g) >= (lookalikes or 2)]
    if not groups:
        biggest = max(len(g) for g in by_cat.values())
        hint = "" if extended else "; --extended adds more look-alikes"
        raise SaafError("--lookalikes", f"no category has {lookalikes} objects (at most {biggest}){hint}")
    take = lookalikes or 3
    chosen: list[str] = []
    # Two look-alike groups guarantee ambiguous category queries; the rest is drawn from everything.
    for gi in rng.permutation(len(groups))[:2]:
        g = groups[gi]
        chosen += [g[i] for i in rng.permutation(len(g))[: min(len(g), take)]]
    rest = [n for n in pool if n not in chosen]
    chosen += [rest[i] for i in rng.permutation(len(rest))[: max(0, count - len(chosen))]]
    return [CATALOGUE[n] for n in chosen[:count]]


def build_shapes(specs: list[ObjectSpec], rng: np.random.Generator, cache: Path | None = None) -> list[Shape]:
    """Build every object's Shape; warns once, naming the objects, when robosuite assets are missing."""
    ctx = BuildContext(robosuite=robosuite_assets(cache))
    shapes = [s.make(ctx, np.random.default_rng(rng.integers(2**32))) for s in specs]
    if ctx.fallbacks:
        warnings.warn(
            f"robosuite assets not found under {cache or 'the cache'}: procedural stand-ins used for "
            f"{', '.join(sorted(set(ctx.fallbacks)))}; "
            "run 'python scripts/fetch_assets.py' for the real meshes",
            stacklevel=2,
        )
    return shapes
