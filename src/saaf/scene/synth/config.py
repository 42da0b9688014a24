"""``SynthConfig``: what a synthetic scene is made of, written once.

``saaf synth`` generates its options from these fields (their docstrings are the help text) and
``synthesize(out_dir, config, **overrides)`` reads them; docs/SCENE_FORMAT.md describes what is written.
"""

from __future__ import annotations

import dataclasses
from typing import Annotated, Literal

from tyro.constructors import PrimitiveConstructorSpec

from saaf.errors import SaafError

# Default image sizes (width, height): table tops, and the room, whose objects are smaller in the views.
DEFAULT_SIZE = (320, 240)
ROOM_SIZE = (640, 480)

Background = Literal["instances", "zero"]
Layout = Literal["spread", "clutter", "room"]
Style = Literal["default", "varied"]


def parse_size(text: str) -> tuple[int, int]:
    """``"320x240"`` -> ``(320, 240)``."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise SaafError("--size", f"expected WIDTHxHEIGHT such as 320x240, got {text!r}") from None
    return w, h


def parse_names(args: list[str]) -> tuple[str, ...]:
    """Object names given comma-separated, space-separated, or both."""
    return tuple(n.strip() for a in args for n in a.split(",") if n.strip())


# One token WIDTHxHEIGHT on the command line (``--size 320x240``), a (width, height) tuple in Python.
Size = Annotated[
    tuple[int, int],
    PrimitiveConstructorSpec(
        nargs=1,
        metavar="WxH",
        instance_from_str=lambda args: parse_size(args[0]),
        is_instance=lambda x: isinstance(x, tuple) and len(x) == 2,
        str_from_instance=lambda x: [f"{x[0]}x{x[1]}"],
    ),
]
# Catalogue names: ``--objects red_apple,duck`` (as before) or ``--objects red_apple duck``.
Names = Annotated[
    tuple[str, ...],
    PrimitiveConstructorSpec(
        nargs="*",
        metavar="NAME[,NAME...]",
        instance_from_str=parse_names,
        is_instance=lambda x: isinstance(x, tuple) and all(isinstance(n, str) for n in x),
        str_from_instance=lambda x: [",".join(x)] if x else [],
    ),
]


@dataclasses.dataclass(frozen=True)
class SynthConfig:
    """The settings of a synthetic scene; every random choice follows ``seed``. The layout options
    (``layout``, ``count``, ``lookalikes``, ``extended``, ``small``, ``small_size``, ``style``) shape the
    draw and the placement; a scene.json records the ones that differ from their defaults."""

    seed: int = 0
    """Seed for object choice, placement, lighting and cameras."""
    objects: Names = ()
    """Catalogue names (e.g. red_apple,green_apple,red_mug); empty draws --count objects with two
    look-alike groups; --list-objects lists them."""
    views: int = 24
    """Number of views, on three rings around the table (the room layout wants 96)."""
    size: Size | None = None
    """Image size WIDTHxHEIGHT in pixels; default 320x240, and 640x480 for the room layout (its objects are
    3-6 cm things seen from 0.5-3 m: at 320x240 a can was 25-40 px wide, too few for the tracker)."""
    supersample: int = 2
    """RGB supersampling factor (anti-aliasing): rendered this much larger and area-averaged."""
    points: int = 4000
    """Surface points (from depth) written to sparse/0/points3D.txt."""
    background: Background = "instances"
    """How table, floor and walls are written: 'instances' (own ids, kind background) or 'zero' (id 0
    with no scene.json entry, as scenes from other tools are)."""
    layout: Layout = "spread"
    """'spread', or 'clutter': objects packed touching, partly hidden behind each other from low views;
    'room': --count (default 30) objects on a table, a counter with a sink, a two-board shelf and the
    floor of a 6 x 6 m room, look-alike groups of 3-5 (use --views 96); more than 30 (up to 63) furnish
    an 8 x 8 m room that adds a desk, a bookcase and more floor, look-alike groups of 4-6 (60 objects:
    use --views 180)."""
    count: int | None = None
    """Number of objects to draw (default 7, up to 18; 25 with --extended; 30 in the room layout,
    up to 63 in its large room)."""
    lookalikes: int | None = None
    """Draw look-alike groups of exactly K objects of one category (e.g. 3 mugs); default: groups of
    2-3."""
    extended: bool = False
    """Also draw the extended catalogue (a third apple, can and bottle, a blue ball, lime, plum, golf
    ball)."""
    small: int = 0
    """Shrink this many of the objects (picked by the seed) to --small-size."""
    small_size: float = 0.024
    """Metres: a shrunk object's largest bounding-box face is this squared (0.024: ~150-400 px in its
    best 320x240 view); objects are never enlarged."""
    style: Style = "default"
    """'default' surfaces and light, or 'varied': table, floor and wall textures and a tinted light
    drawn from the seed (objects and placement unchanged)."""

    @property
    def image_size(self) -> tuple[int, int]:
        """``size``, or the layout's default when none was given."""
        if self.size is not None:
            return self.size
        return ROOM_SIZE if self.layout == "room" else DEFAULT_SIZE
