"""The catalogue of table-top objects: names, ground-truth text, and how to build each one's mesh.

Look-alikes share a ``category`` (two apples, three mugs, two bottles, two cans, several balls) so that a
category query is ambiguous; ``supercategories`` go from specific to general and are shared across
categories ("fruit", "container", "toy"). ``description`` is the sentence the simulated image encoder
embeds for the object.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from saaf.errors import SaafError
from saaf.io import read_image
from saaf.scene.synth import meshes, textures
from saaf.scene.synth.assets import pybullet_data_dir, robosuite_assets
from saaf.scene.synth.meshes import Mesh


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


def _apple(rgb: tuple[float, float, float], radius: float):
    def make(ctx: BuildContext, rng: np.random.Generator) -> Shape:
        return Shape(meshes.apple(radius), textures.apple_skin(rgb, rng))

    return make


def _mug(rgb: tuple[float, float, float], scale: float = 1.0):
    def make(ctx: BuildContext, rng: np.random.Generator) -> Shape:
        m = meshes.load_obj(ctx.pybullet / "objects" / "mug.obj").transformed(scale=scale)
        # The shipped mug has no texture coordinates: map one so the glaze can carry some variation.
        m = cylindrical_uvs(m.rest_on_ground())
        return Shape(m, textures.mottled(rgb, rng, amount=0.05, speckle=0.03), source="pybullet_data")

    return make


def _duck(ctx: BuildContext, rng: np.random.Generator) -> Shape:
    # duck.obj is y-up; its URDF scales it by 0.05.
    m = meshes.load_obj(ctx.pybullet / "duck.obj").transformed(_rot_x(90), 0.055).rest_on_ground()
    return Shape(m, read_image(ctx.pybullet / "duckCM.png")[..., :3], source="pybullet_data")


def _soccer_ball(ctx: BuildContext, rng: np.random.Generator) -> Shape:
    m = meshes.load_obj(ctx.pybullet / "soccerball.obj").transformed(scale=0.1).rest_on_ground()
    return Shape(m, read_image(ctx.pybullet / "colors16.png")[..., :3], source="pybullet_data")


def _ball(kind: str, radius: float):
    def make(ctx: BuildContext, rng: np.random.Generator) -> Shape:
        return Shape(meshes.sphere(radius), textures.ball_pattern(kind, rng))

    return make


def _plain_ball(rgb: tuple[float, float, float], radius: float):
    def make(ctx: BuildContext, rng: np.random.Generator) -> Shape:
        return Shape(meshes.sphere(radius), textures.mottled(rgb, rng, amount=0.06, speckle=0.04))

    return make


def _bottle(body: tuple, cap: tuple, label: tuple, height: float, radius: float, neck: float):
    def make(ctx: BuildContext, rng: np.random.Generator) -> Shape:
        m = meshes.bottle(radius, height, neck, height * 0.3)
        tex = textures.banded([(0.03, body), (0.93, body), (1.0, cap)], rng)
        tex = textures.label_band(tex, (0.25, 0.5), label, rng)
        return Shape(m, tex)

    return make


def _robosuite(
    mesh: str,
    texture: str,
    scale: float | tuple,
    fallback: Callable[[BuildContext, np.random.Generator], Shape],
    recolor: Callable[[np.ndarray], np.ndarray] | None = None,
):
    """A robosuite mesh with its photo texture, or ``fallback`` (with a warning) when not fetched."""

    def make(ctx: BuildContext, rng: np.random.Generator) -> Shape:
        if ctx.robosuite is None:
            ctx.fallbacks.append(mesh)
            return fallback(ctx, rng)
        m = meshes.load_obj(ctx.robosuite / "objects" / "meshes" / f"{mesh}.obj")
        tex = read_image(ctx.robosuite / "textures" / texture)[..., :3]
        if recolor is not None:
            tex = recolor(tex)
        return Shape(m.transformed(scale=np.asarray(scale)).rest_on_ground(), tex, source="robosuite")

    return make


def _swap_red_blue(tex: np.ndarray) -> np.ndarray:
    # Swapping channels turns the red soda livery blue while keeping its print: a same-shape look-alike.
    return np.ascontiguousarray(tex[..., ::-1])


def _swap_red_green(tex: np.ndarray) -> np.ndarray:
    # The same trick for a third, green can: red and green channels exchanged.
    return np.ascontiguousarray(tex[..., [1, 0, 2]])


def _golf_ball(ctx: BuildContext, rng: np.random.Generator) -> Shape:
    return Shape(meshes.sphere(0.0215), textures.dimpled((0.95, 0.95, 0.93), rng))


def _proc_can(body: tuple, label: tuple):
    def make(ctx: BuildContext, rng: np.random.Generator) -> Shape:
        tex = textures.banded([(0.08, (0.75, 0.75, 0.78)), (0.92, body), (1.0, (0.75, 0.75, 0.78))], rng)
        return Shape(meshes.cylinder(0.031, 0.1), textures.label_band(tex, (0.4, 0.6), label, rng))

    return make


def _proc_lemon(ctx: BuildContext, rng: np.random.Generator) -> Shape:
    return Shape(meshes.sphere(0.028, squash=(1.35, 1.0, 1.0)), textures.mottled((0.95, 0.85, 0.2), rng))


def _proc_bread(ctx: BuildContext, rng: np.random.Generator) -> Shape:
    m = meshes.sphere(0.06, squash=(1.0, 0.6, 0.5))
    return Shape(m, textures.mottled((0.78, 0.52, 0.25), rng, amount=0.2, speckle=0.08))


def _book(rgb: tuple[float, float, float], size: tuple[float, float, float] = (0.15, 0.21, 0.035)):
    """A closed book lying flat: a coloured cover box with a pale band of page edges round the sides."""

    def make(ctx: BuildContext, rng: np.random.Generator) -> Shape:
        tex = textures.label_band(
            textures.mottled(rgb, rng, (128, 128), 0.04, 0.02), (0.2, 0.8), (0.93, 0.9, 0.82), rng
        )
        return Shape(meshes.box(size), tex)

    return make


def _bowl(rgb: tuple[float, float, float], radius: float = 0.075, height: float = 0.05):
    """A solid bowl turned on a lathe (foot, flaring side, rim, a shallow well)."""

    def make(ctx: BuildContext, rng: np.random.Generator) -> Shape:
        r = np.array([0.0, 0.45, 0.5, 0.8, 0.97, 1.0, 0.92, 0.0]) * radius
        z = np.array([0.0, 0.0, 0.08, 0.35, 0.8, 1.0, 1.0, 0.45]) * height
        return Shape(meshes.lathe(r, z), textures.mottled(rgb, rng, amount=0.04, speckle=0.02))

    return make


def _proc_box(size: tuple, rgb: tuple, label: tuple):
    def make(ctx: BuildContext, rng: np.random.Generator) -> Shape:
        tex = textures.label_band(textures.mottled(rgb, rng, (128, 128), 0.05, 0.03), (0.3, 0.7), label, rng)
        return Shape(meshes.box(size), tex)

    return make


CATALOGUE: dict[str, ObjectSpec] = {
    s.name: s
    for s in [
        ObjectSpec(
            "red_apple",
            "red apple",
            "apple",
            ("fruit", "food"),
            "red",
            "a shiny red apple",
            _apple((0.72, 0.08, 0.06), 0.04),
            0.18,
        ),
        ObjectSpec(
            "green_apple",
            "green apple",
            "apple",
            ("fruit", "food"),
            "green",
            "a green apple with a short brown stem",
            _apple((0.45, 0.75, 0.18), 0.04),
            0.18,
        ),
        ObjectSpec(
            "lemon",
            "lemon",
            "lemon",
            ("citrus", "fruit", "food"),
            "yellow",
            "a bright yellow lemon",
            _robosuite("lemon", "lemon.png", (2.2, 1.5, 1.5), _proc_lemon),
            0.1,
        ),
        ObjectSpec(
            "bread",
            "loaf of bread",
            "bread",
            ("baked goods", "food"),
            "brown",
            "a golden-brown loaf of bread",
            _robosuite("bread", "bread.png", 1.7, _proc_bread),
            0.25,
        ),
        ObjectSpec(
            "red_mug",
            "red mug",
            "mug",
            ("drinkware", "container"),
            "red",
            "a red ceramic coffee mug",
            _mug((0.75, 0.1, 0.1)),
            0.3,
        ),
        ObjectSpec(
            "blue_mug",
            "blue mug",
            "mug",
            ("drinkware", "container"),
            "blue",
            "a blue ceramic coffee mug",
            _mug((0.12, 0.25, 0.75)),
            0.3,
        ),
        ObjectSpec(
            "white_mug",
            "white mug",
            "mug",
            ("drinkware", "container"),
            "white",
            "a plain white ceramic mug",
            _mug((0.92, 0.92, 0.9)),
            0.3,
        ),
        ObjectSpec(
            "duck",
            "rubber duck",
            "duck",
            ("toy",),
            "yellow",
            "a yellow rubber duck with an orange beak",
            _duck,
            0.1,
        ),
        ObjectSpec(
            "soccer_ball",
            "soccer ball",
            "ball",
            ("sports equipment", "toy"),
            "black and white",
            "a small black and white soccer ball",
            _soccer_ball,
            0.2,
        ),
        ObjectSpec(
            "tennis_ball",
            "tennis ball",
            "ball",
            ("sports equipment", "toy"),
            "yellow-green",
            "a fuzzy yellow-green tennis ball",
            _ball("tennis", 0.034),
            0.06,
        ),
        ObjectSpec(
            "basketball",
            "small basketball",
            "ball",
            ("sports equipment", "toy"),
            "orange",
            "a small orange basketball with black ribs",
            _ball("basket", 0.045),
            0.15,
        ),
        ObjectSpec(
            "red_ball",
            "red rubber ball",
            "ball",
            ("toy",),
            "red",
            "a glossy red rubber ball",
            _plain_ball((0.8, 0.1, 0.12), 0.035),
            0.08,
        ),
        ObjectSpec(
            "water_bottle",
            "water bottle",
            "bottle",
            ("container",),
            "clear blue",
            "a clear plastic water bottle with a blue cap",
            _bottle((0.7, 0.82, 0.9), (0.1, 0.3, 0.8), (0.2, 0.5, 0.9), 0.2, 0.032, 0.012),
            0.3,
        ),
        ObjectSpec(
            "wine_bottle",
            "wine bottle",
            "bottle",
            ("container",),
            "dark green",
            "a dark green wine bottle with a cream label",
            _bottle((0.08, 0.22, 0.1), (0.45, 0.05, 0.08), (0.92, 0.88, 0.75), 0.24, 0.035, 0.013),
            0.5,
        ),
        ObjectSpec(
            "red_can",
            "red soda can",
            "can",
            ("drink", "container"),
            "red",
            "a red aluminium soda can",
            _robosuite("can", "soda.png", 1.25, _proc_can((0.75, 0.08, 0.08), (0.95, 0.95, 0.95))),
            0.1,
        ),
        ObjectSpec(
            "blue_can",
            "blue soda can",
            "can",
            ("drink", "container"),
            "blue",
            "a blue aluminium soda can",
            _robosuite(
                "can", "soda.png", 1.25, _proc_can((0.1, 0.2, 0.75), (0.95, 0.95, 0.95)), _swap_red_blue
            ),
            0.1,
        ),
        ObjectSpec(
            "cereal",
            "cereal box",
            "box",
            ("food", "container"),
            "colourful",
            "a colourful box of breakfast cereal",
            _robosuite(
                "cereal", "cereal.png", 1.0, _proc_box((0.1, 0.035, 0.15), (0.9, 0.7, 0.1), (0.8, 0.1, 0.1))
            ),
            0.3,
        ),
        ObjectSpec(
            "milk",
            "milk carton",
            "carton",
            ("drink", "container"),
            "white",
            "a white carton of milk",
            _robosuite(
                "milk",
                "ceramic.png",
                1.0,
                _proc_box((0.05, 0.05, 0.16), (0.95, 0.95, 0.95), (0.2, 0.4, 0.85)),
            ),
            0.3,
        ),
        # Extended entries: a third apple, can, bottle and rubber ball (look-alike groups of 3+) and
        # naturally small objects (lime, plum, golf ball: 2-3 cm across).
        ObjectSpec(
            "yellow_apple",
            "yellow apple",
            "apple",
            ("fruit", "food"),
            "yellow",
            "a golden yellow apple",
            _apple((0.88, 0.74, 0.16), 0.039),
            0.18,
            extended=True,
        ),
        ObjectSpec(
            "green_can",
            "green soda can",
            "can",
            ("drink", "container"),
            "green",
            "a green aluminium soda can",
            _robosuite(
                "can", "soda.png", 1.25, _proc_can((0.1, 0.6, 0.15), (0.95, 0.95, 0.95)), _swap_red_green
            ),
            0.1,
            extended=True,
        ),
        ObjectSpec(
            "beer_bottle",
            "beer bottle",
            "bottle",
            ("container",),
            "brown",
            "a brown glass beer bottle with a gold label",
            _bottle((0.32, 0.16, 0.05), (0.8, 0.65, 0.2), (0.85, 0.7, 0.25), 0.21, 0.03, 0.012),
            0.4,
            extended=True,
        ),
        ObjectSpec(
            "blue_ball",
            "blue rubber ball",
            "ball",
            ("toy",),
            "blue",
            "a glossy blue rubber ball",
            _plain_ball((0.12, 0.25, 0.8), 0.035),
            0.08,
            extended=True,
        ),
        ObjectSpec(
            "lime",
            "lime",
            "lime",
            ("citrus", "fruit", "food"),
            "green",
            "a small green lime",
            lambda ctx, rng: Shape(
                meshes.sphere(0.022, squash=(1.2, 1.0, 1.0)), textures.mottled((0.4, 0.68, 0.16), rng)
            ),
            0.06,
            extended=True,
        ),
        ObjectSpec(
            "plum",
            "plum",
            "plum",
            ("fruit", "food"),
            "purple",
            "a dark purple plum",
            lambda ctx, rng: Shape(meshes.sphere(0.023), textures.mottled((0.35, 0.1, 0.3), rng, amount=0.1)),
            0.06,
            extended=True,
        ),
        ObjectSpec(
            "golf_ball",
            "golf ball",
            "ball",
            ("sports equipment", "toy"),
            "white",
            "a small white dimpled golf ball",
            _golf_ball,
            0.05,
            extended=True,
        ),
        # Room-only entries (saaf synth --layout room): look-alike groups of up to six (mugs) and three
        # (books, bowls), and one more fruit.
        ObjectSpec(
            "green_mug",
            "green mug",
            "mug",
            ("drinkware", "container"),
            "green",
            "a green ceramic coffee mug",
            _mug((0.15, 0.55, 0.2)),
            0.3,
            room=True,
        ),
        ObjectSpec(
            "yellow_mug",
            "yellow mug",
            "mug",
            ("drinkware", "container"),
            "yellow",
            "a yellow ceramic coffee mug",
            _mug((0.9, 0.78, 0.15)),
            0.3,
            room=True,
        ),
        ObjectSpec(
            "black_mug",
            "black mug",
            "mug",
            ("drinkware", "container"),
            "black",
            "a black ceramic coffee mug",
            _mug((0.1, 0.1, 0.11)),
            0.3,
            room=True,
        ),
        ObjectSpec(
            "red_book",
            "red book",
            "book",
            ("reading matter",),
            "red",
            "a closed book with a red cover",
            _book((0.7, 0.1, 0.1)),
            0.4,
            room=True,
        ),
        ObjectSpec(
            "blue_book",
            "blue book",
            "book",
            ("reading matter",),
            "blue",
            "a closed book with a blue cover",
            _book((0.12, 0.22, 0.6)),
            0.4,
            room=True,
        ),
        ObjectSpec(
            "green_book",
            "green book",
            "book",
            ("reading matter",),
            "green",
            "a closed book with a green cover",
            _book((0.12, 0.45, 0.2)),
            0.4,
            room=True,
        ),
        ObjectSpec(
            "red_bowl",
            "red bowl",
            "bowl",
            ("tableware", "container"),
            "red",
            "a red ceramic bowl",
            _bowl((0.72, 0.12, 0.1)),
            0.3,
            room=True,
        ),
        ObjectSpec(
            "white_bowl",
            "white bowl",
            "bowl",
            ("tableware", "container"),
            "white",
            "a white porcelain bowl",
            _bowl((0.93, 0.93, 0.91)),
            0.3,
            room=True,
        ),
        ObjectSpec(
            "blue_bowl",
            "blue bowl",
            "bowl",
            ("tableware", "container"),
            "blue",
            "a blue ceramic bowl",
            _bowl((0.15, 0.3, 0.7)),
            0.3,
            room=True,
        ),
        ObjectSpec(
            "orange",
            "orange",
            "orange",
            ("citrus", "fruit", "food"),
            "orange",
            "a round orange",
            lambda ctx, rng: Shape(
                meshes.sphere(0.037), textures.mottled((0.95, 0.5, 0.05), rng, amount=0.1, speckle=0.05)
            ),
            0.15,
            room=True,
        ),
    ]
}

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
