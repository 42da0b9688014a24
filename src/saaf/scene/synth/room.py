"""The room layout: 30+ objects on a table, a kitchen counter with a sink, a two-board shelf and the floor.

A draw of more than SMALL_ROOM_MAX objects furnishes the large room (LARGE_ROOM): 8 x 8 m, the same
furniture where it was plus a desk, a second open shelf (a bookcase) and a second patch of floor, and
the catalogue's "large" entries join the draw (look-alike groups of 4-6); 60 objects fit.

``saaf synth --layout room`` writes the same scene folder as the table-top layouts (docs/SCENE_FORMAT.md):
each piece of furniture is a background instance (or id 0 with ``--background zero``); the cameras are
spread over the furniture groups in proportion to their objects, on rings around each group, as close as
keeps an object and its neighbours in the frame and never outside the walls. Objects of one draw are scaled by
0.85-1.2 each, so look-alikes also differ in size (a "biggest" reply has an answer). Everything random
follows the seed through generators of its own, so the table-top layouts stay bit for bit what they were.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from saaf.errors import SaafError
from saaf.scene.camera import Camera, look_at_gl
from saaf.scene.synth import meshes, textures
from saaf.scene.synth.catalogue import CATALOGUE, ObjectSpec, Shape
from saaf.scene.synth.framing import FOV_Y_DEG, _background_entry, _box_corners, _fit_distance, _object_entry
from saaf.scene.synth.render import World

ROOM_HALF = 3.0  # walls at +-ROOM_HALF in x and y (a 6 x 6 m room)
WALL_HEIGHT = 2.6
# A view frames its object with the group's objects this close to it (metres, centre to centre), from no
# nearer than MIN_DISTANCE.
NEAR_FRAME = 0.3
MIN_DISTANCE = 0.45
# Scale drawn per object: look-alikes of one category differ in size too.
SCALE_RANGE = (0.85, 1.2)


@dataclass(frozen=True)
class Surface:
    """A rectangle objects stand on: its furniture's name, centre (x, y), half sizes and height."""

    name: str
    centre: tuple[float, float]
    half: tuple[float, float]
    height: float
    group: str  # the furniture whose cameras look at it


# Furniture footprint: table in one corner, the counter (sink at its +x end) along one wall, the open shelf
# (two boards, no back panel, so it is seen from every side) in another, a patch of floor in the fourth.
TABLE = ((-1.3, -1.1), (0.6, 0.4), 0.75)
COUNTER = ((1.2, -1.6), (0.8, 0.3), 0.9)
SINK = ((1.65, -1.6), (0.22, 0.2))  # on the counter's top
SHELF = ((1.3, 1.3), (0.55, 0.2), (0.35, 0.85))  # centre, half sizes, board heights
FLOOR_PATCH = ((-1.2, 1.3), (0.6, 0.5))

SURFACES = [
    Surface("table", TABLE[0], (TABLE[1][0] - 0.06, TABLE[1][1] - 0.06), TABLE[2], "table"),
    # The counter without the sink's end.
    Surface("counter", (COUNTER[0][0] - 0.22, COUNTER[0][1]), (0.52, 0.24), COUNTER[2], "counter"),
    Surface("shelf", SHELF[0], (SHELF[1][0] - 0.04, SHELF[1][1] - 0.03), SHELF[2][0], "shelf"),
    Surface("shelf", SHELF[0], (SHELF[1][0] - 0.04, SHELF[1][1] - 0.03), SHELF[2][1], "shelf"),
    Surface("floor", FLOOR_PATCH[0], FLOOR_PATCH[1], 0.0, "floor"),
]
# Room-layout background instances: (label, supercategories, colour, description).
FURNITURE_TEXT = {
    "table": ("table", ["furniture"], "light wood", "a light wooden table"),
    "counter": ("counter", ["furniture"], "white", "a white kitchen counter"),
    "sink": ("sink", ["fixture"], "steel grey", "a steel kitchen sink"),
    "shelf": ("shelf", ["furniture"], "dark brown", "an open dark wooden shelf"),
    "floor": ("floor", [], "light grey", "a light grey tiled floor"),
    "wall": ("wall", [], "cream", "a cream plastered wall"),
}
# Camera ring elevations (degrees) per furniture group: the shelf's lower board needs low views.
GROUP_RINGS = {"table": (26.0, 42.0, 60.0), "counter": (26.0, 42.0, 60.0), "shelf": (10.0, 22.0, 36.0)}
GROUP_RINGS["floor"] = (30.0, 48.0, 66.0)

# The large room's extra furniture, in the 8 x 8 m room's free quarters: a desk against the -y wall, a
# bookcase (an open two-board shelf like SHELF) against the +y wall, a floor patch by the +x wall.
DESK = ((-1.3, -3.0), (0.7, 0.4), 0.72)
BOOKCASE = ((-1.6, 3.1), (0.55, 0.2), (0.35, 0.85))
FLOOR_PATCH_2 = ((3.0, -0.1), (0.6, 0.6))
FURNITURE_TEXT["desk"] = ("desk", ["furniture"], "dark grey", "a dark grey office desk")
FURNITURE_TEXT["bookcase"] = ("bookcase", ["furniture"], "white", "an open white bookcase")
BOARD_GAP = 0.25  # metres: objects whose bottoms differ by less stand on one board (boards are 0.5 m apart)
SMALL_ROOM_MAX = 30  # the 6 x 6 m room's default count; more objects furnish the large room


@dataclass(frozen=True)
class RoomPlan:
    """A room's size, the surfaces objects stand on and the camera rings per furniture group."""

    half: float  # walls at +-half in x and y
    surfaces: tuple[Surface, ...]
    rings: dict[str, tuple[float, float, float]]
    large: bool  # furnishes the desk and bookcase, draws the catalogue's "large" entries
    # Frame a view with the neighbours on the object's own board only. Framed with both boards' objects
    # a view aims at the lower board, below the upper one, and a small object on the upper board can be
    # hidden in all of them (a golf ball on the bookcase's top board, seed 0: in none of 90 views). The
    # small room keeps its framing, so that its scenes stay bit for bit those already measured.
    frame_by_board: bool = False


SMALL_ROOM = RoomPlan(ROOM_HALF, tuple(SURFACES), GROUP_RINGS, False)
LARGE_ROOM = RoomPlan(
    4.0,
    (
        *SURFACES,
        Surface("desk", DESK[0], (DESK[1][0] - 0.06, DESK[1][1] - 0.06), DESK[2], "desk"),
        *(
            Surface("bookcase", BOOKCASE[0], (BOOKCASE[1][0] - 0.04, BOOKCASE[1][1] - 0.03), z, "bookcase")
            for z in BOOKCASE[2]
        ),
        Surface("floor", FLOOR_PATCH_2[0], FLOOR_PATCH_2[1], 0.0, "floor2"),
    ),
    {
        **GROUP_RINGS,
        "desk": GROUP_RINGS["table"],
        "bookcase": GROUP_RINGS["shelf"],
        "floor2": GROUP_RINGS["floor"],
    },
    True,
    frame_by_board=True,
)


def room_plan(count: int) -> RoomPlan:
    """The room a draw of ``count`` objects stands in: the 6 x 6 m room up to SMALL_ROOM_MAX, else the
    large one (the small room's surfaces hold about 30 of the catalogue's objects)."""
    return SMALL_ROOM if count <= SMALL_ROOM_MAX else LARGE_ROOM


def _box_at(size: tuple[float, float, float], centre: tuple[float, float, float]) -> meshes.Mesh:
    """A box of ``size`` centred on ``centre``[:2] whose top is at height ``centre``[2]."""
    m = meshes.box(size)
    m.vertices[:, 0] += centre[0]
    m.vertices[:, 1] += centre[1]
    m.vertices[:, 2] += centre[2] - size[2]  # meshes.box rests on z = 0: its top at centre[2]
    return m


def _col(size: tuple[float, float, float], centre: tuple[float, float, float]) -> tuple:
    """A collision box (half extents, centre) for a box of ``size`` whose centre is ``centre``."""
    return (np.array(size) / 2, np.array(centre))


def _open_shelf(
    centre: tuple[float, float], half: tuple[float, float], boards: tuple[float, ...], tex: np.ndarray
) -> tuple[Shape, list]:
    """Boards on four corner posts, no back panel (seen from every side): the shape and its collision
    boxes."""
    (px, py), (phx, phy) = centre, half
    board_t, post = 0.025, 0.03
    parts, col = [], []
    for h in boards:
        parts.append(_box_at((2 * phx, 2 * phy, board_t), (px, py, h)))
        col.append(_col((2 * phx, 2 * phy, board_t), (px, py, h - board_t / 2)))
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(
                _box_at(
                    (post, post, boards[-1]),
                    (px + sx * (phx - post / 2), py + sy * (phy - post / 2), boards[-1]),
                )
            )
    return Shape(meshes.merge(parts), tex, source="room"), col


def _table(
    centre: tuple[float, float], half: tuple[float, float], height: float, tex: np.ndarray
) -> tuple[Shape, list]:
    """A top on four legs: the shape and its collision box (the top)."""
    (tx, ty), (thx, thy), th = centre, half, height
    top_t, leg = 0.04, 0.05
    parts = [_box_at((2 * thx, 2 * thy, top_t), (tx, ty, th))]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(
                _box_at((leg, leg, th - top_t), (tx + sx * (thx - 0.08), ty + sy * (thy - 0.08), th - top_t))
            )
    col = [_col((2 * thx, 2 * thy, top_t), (tx, ty, th - top_t / 2))]
    return Shape(meshes.merge(parts), tex, source="room"), col


def room_furniture(
    rng: np.random.Generator, plan: RoomPlan = SMALL_ROOM
) -> dict[str, tuple[Shape, list, tuple]]:
    """Table, counter, sink, shelf, floor and walls (and in the large room a desk and a bookcase):
    (shape, collision boxes, text) per background instance (procedural textures only: the room must not
    depend on the fetched assets). The small room's textures are drawn first, so it stays what it was."""
    out: dict[str, tuple[Shape, list, tuple]] = {}
    out["table"] = (*_table(*TABLE, textures.wood(rng)), FURNITURE_TEXT["table"])
    (cx, cy), (chx, chy), ch = COUNTER
    counter = _box_at((2 * chx, 2 * chy, ch), (cx, cy, ch))
    tex = textures.mottled((0.9, 0.9, 0.88), rng, (256, 256), 0.04, 0.02)
    out["counter"] = (
        Shape(counter, tex, source="room"),
        [_col((2 * chx, 2 * chy, ch), (cx, cy, ch / 2))],
        FURNITURE_TEXT["counter"],
    )
    (sx_, sy_), (shx, shy) = SINK
    sink = _box_at((2 * shx, 2 * shy, 0.012), (sx_, sy_, ch + 0.012))
    stex = textures.mottled((0.62, 0.64, 0.67), rng, (128, 128), 0.08, 0.03)
    out["sink"] = (
        Shape(sink, stex, source="room"),
        [_col((2 * shx, 2 * shy, 0.012), (sx_, sy_, ch + 0.006))],
        FURNITURE_TEXT["sink"],
    )
    shelf_tex = textures.wood(rng, color=(0.36, 0.22, 0.12))
    out["shelf"] = (*_open_shelf(*SHELF, shelf_tex), FURNITURE_TEXT["shelf"])
    half = plan.half
    # Tiles and plaster repeat as often per metre in the large room as in the small one.
    reps = round(4 * half / ROOM_HALF)
    floor = _box_at((2 * half, 2 * half, 0.02), (0.0, 0.0, 0.0))
    floor_tex = np.ascontiguousarray(np.tile(textures.tiles((0.75, 0.74, 0.72), rng), (reps, reps, 1)))
    out["floor"] = (
        Shape(floor, floor_tex, source="room"),
        [_col((2 * half, 2 * half, 0.02), (0, 0, -0.01))],
        FURNITURE_TEXT["floor"],
    )
    walls = []
    for axis in (0, 1):
        for sign in (-1, 1):
            size = [2 * half, 2 * half, WALL_HEIGHT]
            size[axis] = 0.05
            c = [0.0, 0.0, WALL_HEIGHT]
            c[axis] = sign * half
            walls.append(_box_at(tuple(size), tuple(c)))
    wall_tex = textures.mottled((0.9, 0.86, 0.78), rng, (256, 256), 0.06, 0.02)
    wreps = round(3 * half / ROOM_HALF)
    out["wall"] = (
        Shape(meshes.merge(walls), np.ascontiguousarray(np.tile(wall_tex, (wreps, wreps, 1))), source="room"),
        [],
        FURNITURE_TEXT["wall"],
    )
    if plan.large:
        desk_tex = textures.mottled((0.3, 0.3, 0.32), rng, (256, 256), 0.05, 0.02)
        out["desk"] = (*_table(*DESK, desk_tex), FURNITURE_TEXT["desk"])
        case_tex = textures.mottled((0.92, 0.92, 0.9), rng, (256, 256), 0.04, 0.02)
        out["bookcase"] = (*_open_shelf(*BOOKCASE, case_tex), FURNITURE_TEXT["bookcase"])
    return out


def resolve_room(
    names: list[str] | None, rng: np.random.Generator, count: int = 30, lookalikes: int | None = None
) -> list[ObjectSpec]:
    """Catalogue entries by name, or ``count`` drawn from the whole catalogue (extended and room entries
    included; the "large" ones too above SMALL_ROOM_MAX) as look-alike groups first: each category with
    at least 3 members (4 in the large room; ``lookalikes``: exactly that many) gives a group of 3-5 (4-6)
    while the count allows, the rest is drawn from everything else."""
    if names is not None:
        from saaf.scene.synth.catalogue import resolve

        return resolve(names, rng)
    large = room_plan(count).large
    pool = [n for n, s in CATALOGUE.items() if large or not s.large]
    if not 1 <= count <= len(pool):
        raise SaafError(
            "--count", f"the room layout draws 1 to {len(pool)} objects (the catalogue), got {count}"
        )
    if lookalikes is not None and lookalikes < 2:
        raise SaafError("--lookalikes", f"a look-alike group needs at least 2 objects, got {lookalikes}")
    by_cat: dict[str, list[str]] = {}
    for n in pool:
        by_cat.setdefault(CATALOGUE[n].category, []).append(n)
    need = lookalikes or (4 if large else 3)
    groups = [g for g in by_cat.values() if len(g) >= need]
    if not groups:
        raise SaafError("--lookalikes", f"no category has {lookalikes} objects")
    chosen: list[str] = []
    for gi in rng.permutation(len(groups)):
        g = groups[gi]
        take = lookalikes or int(rng.integers(need, need + 3))
        take = min(take, len(g))
        if len(chosen) + take > count:
            continue
        chosen += [g[i] for i in rng.permutation(len(g))[:take]]
    rest = [n for n in pool if n not in chosen]
    chosen += [rest[i] for i in rng.permutation(len(rest))[: max(0, count - len(chosen))]]
    return [CATALOGUE[n] for n in chosen[:count]]


def _assign(
    feet: list[float], rng: np.random.Generator, surfaces: tuple[Surface, ...] = tuple(SURFACES)
) -> list[list[int]]:
    """Object indices per surface of ``surfaces``: shuffled, each surface filled up to its share of the
    area (discs of radius ``feet``), so that a crowded draw overflows onto the next surface."""
    area = np.array([4 * s.half[0] * s.half[1] for s in surfaces])
    room = area * 0.45  # disc area a surface takes before it counts as full
    used = np.zeros(len(surfaces))
    out: list[list[int]] = [[] for _ in surfaces]
    for k in rng.permutation(len(feet)):
        need = math.pi * feet[k] ** 2
        order = np.argsort(used / room + rng.uniform(0, 0.05, len(surfaces)))
        for j in order:
            if used[j] + need <= room[j]:
                out[j].append(int(k))
                used[j] += need
                break
        else:
            raise SaafError("--count", f"{len(feet)} objects do not fit on the room's surfaces; choose fewer")
    return out


def _place_on(
    surface: Surface, radii: list[float], rng: np.random.Generator, gap: float = 0.02
) -> list[np.ndarray]:
    """Non-overlapping xy positions (discs of ``radii``) inside ``surface`` (rejection sampling)."""
    half = np.array(surface.half)
    c = np.array(surface.centre)
    for _attempt in range(50):
        placed: list[np.ndarray] = []
        for r in sorted(radii, reverse=True):
            for _ in range(400):
                xy = c + rng.uniform(-half + r, half - r)
                if all(np.linalg.norm(xy - q) >= r + rr + gap for q, rr in placed):
                    placed.append((xy, r))
                    break
            else:
                break
        if len(placed) == len(radii):
            # Back in the order of ``radii`` (placed largest first).
            order = np.argsort([-r for r in radii], kind="stable")
            xy_of = [None] * len(radii)
            for slot, k in enumerate(order):
                xy_of[int(k)] = placed[slot][0]
            return xy_of  # type: ignore[return-value]
    raise SaafError("--count", f"the objects drawn for the {surface.name} do not fit on it; choose fewer")


def settle_room(
    world: World,
    specs: list[ObjectSpec],
    shapes: list[Shape],
    furniture: dict[str, tuple[Shape, list, tuple]],
    rng: np.random.Generator,
    seed: int,
    background: str,
    plan: RoomPlan = SMALL_ROOM,
) -> tuple[dict[int, int], list[dict[str, Any]], list[np.ndarray], list[str]]:
    """Drop each object onto its surface, settle, and read back the instances.

    Returns the map body -> instance id, the scene.json instances (objects carry ``"surface"``: the
    furniture they stand on, ground truth for spatial questions), each object's world vertices and the
    camera group of each object.
    """
    radii = [0.5 * float(np.hypot(*s.mesh.extent[:2])) for s in shapes]
    per_surface = _assign(radii, rng, plan.surfaces)
    bodies: dict[int, int] = {}
    where: dict[int, Surface] = {}
    obj_bodies: dict[int, int] = {}
    for j, idx in enumerate(per_surface):
        if not idx:
            continue
        xy = _place_on(plan.surfaces[j], [radii[k] for k in idx], rng)
        for k, p in zip(idx, xy, strict=True):
            yaw = float(rng.uniform(0, 2 * np.pi))
            z = plan.surfaces[j].height + 0.01
            b = world.add(shapes[k], (float(p[0]), float(p[1]), z), yaw, mass=specs[k].mass)
            bodies[b] = k + 1
            obj_bodies[k] = b
            where[k] = plan.surfaces[j]
    bg_ids: dict[str, int] = {}
    for name, (shape, boxes, _) in furniture.items():
        b = world.add(shape, (0.0, 0.0, 0.0), collision_boxes=boxes)
        bg_ids[name] = 0 if background == "zero" else len(specs) + 1 + len(bg_ids)
        bodies[b] = bg_ids[name]
    world.settle()
    instances, verts, groups = [], [], []
    for k, (spec, shape) in enumerate(zip(specs, shapes, strict=True)):
        T = world.pose(obj_bodies[k])
        v = shape.mesh.vertices @ T[:3, :3].T + T[:3, 3]
        s = where[k]
        if v[:, 2].min() < s.height - 0.03:
            raise SaafError(
                spec.name, f"fell off the {s.name} while settling (seed {seed}); try another seed"
            )
        verts.append(v)
        groups.append(s.group)
        instances.append({**_object_entry(k + 1, spec, v, T, shape.source), "surface": s.name})
    if background != "zero":
        for name, (shape, _, bg_text) in furniture.items():
            instances.append(_background_entry(bg_ids[name], name, bg_text, shape.mesh.vertices))
    return bodies, instances, verts, groups


def room_cameras(
    views: int,
    size: tuple[int, int],
    verts: list[np.ndarray],
    groups: list[str],
    rng: np.random.Generator,
    plan: RoomPlan = SMALL_ROOM,
) -> list[Camera]:
    """``views`` cameras shared among the furniture groups in proportion to their objects (at least 6 a
    group that has any). Each view looks at one object of its group (round robin, so every object is
    the centre of some views) and frames it with the group's objects within NEAR_FRAME metres of it, from
    a ring elevation of the group and an azimuth spread over that object's views, as close as keeps
    those boxes in the frame (never nearer than MIN_DISTANCE) and never outside the walls. Framing a
    whole 1.2 m table from one view leaves a 6 cm mug ~10 px wide at 320x240, below what the tracker
    proposes; framed by neighbourhood it is ~25-40 px, as on the table-top scenes."""
    w, h = size
    f = (h / 2) / math.tan(math.radians(FOV_Y_DEG) / 2)
    K = Camera.intrinsics(f, f, w / 2, h / 2)
    names = [g for g in plan.rings if g in groups]
    if views < 6 * len(names):
        raise SaafError(
            "--views",
            f"the room layout needs at least {6 * len(names)} views (6 per furniture group), got {views}",
        )
    counts = np.array([groups.count(g) for g in names], np.float64)
    share = np.maximum(6, np.floor(views * counts / counts.sum())).astype(int)
    while share.sum() > views:
        share[int(np.argmax(share))] -= 1
    while share.sum() < views:
        share[int(np.argmax(counts / share))] += 1
    cams: list[Camera] = []
    limit = plan.half - 0.15
    centres = [0.5 * (v.min(0) + v.max(0)) for v in verts]
    bottoms = [float(v[:, 2].min()) for v in verts]
    for g, n in zip(names, share, strict=True):
        members = [k for k, gg in enumerate(groups) if gg == g]
        order = [members[i] for i in rng.permutation(len(members))]
        rings = plan.rings[g]
        az0 = {k: rng.uniform(0, 2 * np.pi) for k in order}
        seen = {k: 0 for k in order}
        per_object = {k: n // len(order) + (i < n % len(order)) for i, k in enumerate(order)}
        for j in range(n):
            k = order[j % len(order)]
            near = [
                m
                for m in members
                if np.linalg.norm(centres[m][:2] - centres[k][:2]) <= NEAR_FRAME
                and (not plan.frame_by_board or abs(bottoms[m] - bottoms[k]) < BOARD_GAP)
            ]
            v = np.concatenate([verts[m] for m in near])
            corners = np.concatenate([_box_corners(verts[m]) for m in near])
            target = np.array([*(v[:, :2].min(0) + v[:, :2].max(0)) / 2, v[:, 2].min() + 0.03])
            t = seen[k]
            seen[k] += 1
            elev = rings[(t + j // len(order)) % len(rings)]
            az = az0[k] + 2 * np.pi * t / max(per_object[k], 1) + rng.uniform(-0.15, 0.15)
            el = math.radians(elev + rng.uniform(-3, 3))
            u = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
            d = max(MIN_DISTANCE, _fit_distance(u, target, corners, K, (w, h)) * rng.uniform(1.0, 1.06))
            # Stay inside the walls (and below the ceiling): closer is a tighter frame, never a wall.
            for a in (0, 1):
                if abs(u[a]) > 1e-9:
                    d = min(d, (math.copysign(limit, u[a]) - target[a]) / u[a])
            d = min(d, (WALL_HEIGHT - 0.2 - target[2]) / max(u[2], 1e-9))
            cams.append(Camera.from_c2w_gl(look_at_gl(target + d * u, target), K, w, h))
    return cams


def build_room_shapes(shapes: list[Shape], rng: np.random.Generator) -> tuple[list[Shape], list[float]]:
    """Each shape scaled by a factor drawn from SCALE_RANGE (returned beside them)."""
    scales = [float(rng.uniform(*SCALE_RANGE)) for _ in shapes]
    out = [
        Shape(s.mesh.transformed(scale=f), s.texture, s.rgba, s.source)
        for s, f in zip(shapes, scales, strict=True)
    ]
    return out, scales


def describe(path: Path) -> str:
    """One line per furniture group: how many objects stand there (for the CLI's summary)."""
    from saaf.io import read_json

    meta = read_json(path / "scene.json")
    counts: dict[str, int] = {}
    for inst in meta["instances"]:
        if inst.get("kind") == "object":
            counts[inst.get("surface", "?")] = counts.get(inst.get("surface", "?"), 0) + 1
    return ", ".join(f"{n} on the {s}" for s, n in counts.items())
