"""The large room (issue 23): more than 30 objects furnish an 8 x 8 m room with a desk and a bookcase
beside the 6 x 6 m room's furniture, and draw the catalogue's "large" entries (look-alike groups of 4-6)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from saaf.errors import SaafError
from saaf.io import read_image
from saaf.scene.synth import CATALOGUE, synthesize
from saaf.scene.synth.room import LARGE_ROOM, SMALL_ROOM, SMALL_ROOM_MAX, resolve_room, room_plan


def test_room_plan_by_count():
    """Up to 30 objects the 6 x 6 m room (its draws never take a "large" entry); above, the large one."""
    assert room_plan(SMALL_ROOM_MAX) is SMALL_ROOM and room_plan(SMALL_ROOM_MAX + 1) is LARGE_ROOM
    for seed in range(10):
        assert not any(s.large for s in resolve_room(None, np.random.default_rng(seed), count=30))
    n_large_pool = len(CATALOGUE)
    with pytest.raises(SaafError, match="--count"):
        resolve_room(None, np.random.default_rng(0), count=n_large_pool + 1)
    # 60 of the catalogue's entries, all different, in look-alike groups of at least 4.
    specs = resolve_room(None, np.random.default_rng(0), count=60)
    assert len({s.name for s in specs}) == 60
    cats: dict[str, int] = {}
    for s in specs:
        cats[s.category] = cats.get(s.category, 0) + 1
    assert sum(n >= 4 for n in cats.values()) >= 5, cats


def test_sixty_object_room(tmp_path: Path):
    """60 objects at a tiny size: every object stands on the furniture its "surface" names, desk and
    bookcase included, every object is seen in some view (90 views: each object is the centre of at
    least one), the cameras stay inside the 8 m walls, and the look-alike categories are ambiguous
    queries with all their members."""
    root = synthesize(
        tmp_path / "room60", seed=0, layout="room", count=60, views=90, size=(64, 48), supersample=1,
        points=100, progress=False,
    )  # fmt: skip
    meta = json.loads((root / "scene.json").read_text())
    objs = [i for i in meta["instances"] if i["kind"] == "object"]
    bg = {i["name"] for i in meta["instances"] if i["kind"] == "background"}
    assert len(objs) == 60 and len({o["name"] for o in objs}) == 60
    assert bg == {"table", "counter", "sink", "shelf", "floor", "wall", "desk", "bookcase"}
    heights: dict[str, set[float]] = {}
    for s in LARGE_ROOM.surfaces:
        heights.setdefault(s.name, set()).add(s.height)
    on = {o["surface"] for o in objs}
    assert {"desk", "bookcase"} <= on <= set(heights)
    for o in objs:
        bottom = o["aabb_world"][0][2]
        assert min(abs(bottom - h) for h in heights[o["surface"]]) < 0.02, o["name"]
    tf = json.loads((root / "transforms.json").read_text())
    eyes = np.array([np.asarray(f["transform_matrix"])[:3, 3] for f in tf["frames"]])
    assert len(eyes) == 90 and np.abs(eyes[:, :2]).max() < LARGE_ROOM.half
    # Some cameras stand where the 6 x 6 m room had its walls: the room really is larger.
    assert np.abs(eyes[:, :2]).max() > SMALL_ROOM.half
    seen: set[int] = set()
    for i in range(90):
        seen |= set(np.unique(read_image(root / "instance" / f"frame_{i:03d}.png")).tolist())
    assert {o["id"] for o in objs} <= seen
    queries = {q["text"]: q for q in json.loads((root / "queries.json").read_text())}
    cats: dict[str, list[int]] = {}
    for o in objs:
        cats.setdefault(o["category"], []).append(o["id"])
    big = {c: ids for c, ids in cats.items() if len(ids) >= 4}
    assert len(big) >= 5, {c: len(ids) for c, ids in cats.items()}
    for c, ids in big.items():
        assert queries[c]["ambiguous"] and queries[c]["ids"] == sorted(ids), c
