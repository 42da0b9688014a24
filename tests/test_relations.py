"""Relations over hand-made boxes (z up, metres), and the absence cut calibrated on a hand-made label bank:
each expected answer follows from the geometry; a relation read from the wrong axis, the wrong camera
frame or box tops instead of support points picks another box."""

from __future__ import annotations

import numpy as np
import pytest

from saaf.calibration.absence import absence_samples, calibrate_absence
from saaf.query.relations import box_gap, inside_share, negate, rank, rests_on, union_box


def box(cx: float, cy: float, z0: float, half: float = 0.04, height: float = 0.08) -> np.ndarray:
    return np.array([[cx - half, cy - half, z0], [cx + half, cy + half, z0 + height]])


TABLE = np.array([[-0.6, -0.4, 0.70], [0.6, 0.4, 0.75]])
# A shelf whose posts reach 1.8 m: its box top is far above the board objects stand on.
SHELF = np.array([[0.95, -0.2, 0.0], [1.75, 0.2, 1.8]])
SHELF_BOARD = np.stack(np.meshgrid(np.linspace(0.95, 1.75, 41), np.linspace(-0.2, 0.2, 21)), -1)
SHELF_BOARD = SHELF_BOARD.reshape(-1, 2)
SHELF_POINTS = np.concatenate([SHELF_BOARD, np.full((len(SHELF_BOARD), 1), 1.2)], 1)
# Candidates: 0 on the table left, 1 on the table right (small), 2 on the shelf board (big), 3 on the floor.
CANDS = np.stack([box(-0.3, 0.0, 0.75), box(0.3, 0.0, 0.75, 0.02, 0.04), box(1.3, 0.0, 1.2, 0.08, 0.2),
                  box(0.0, 1.5, 0.0)])  # fmt: skip
LEMON = box(-0.2, 0.05, 0.75, 0.03, 0.06)


def camera_looking_along(direction: np.ndarray, eye: np.ndarray) -> np.ndarray:
    """World-to-camera [4, 4] (OpenCV axes) of a camera at ``eye`` looking along ``direction``, z up."""
    fwd = direction / np.linalg.norm(direction)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([right, down, fwd], 1)
    c2w[:3, 3] = eye
    return np.linalg.inv(c2w)


FROM_SOUTH = camera_looking_along(np.array([0.0, 1.0, -0.3]), np.array([0.3, -2.5, 1.6]))  # right = +x
FROM_NORTH = camera_looking_along(np.array([0.0, -1.0, -0.3]), np.array([0.3, 3.5, 1.6]))  # right = -x


def test_geometry_primitives():
    assert box_gap(box(0, 0, 0), box(0.5, 0, 0)) == pytest.approx(0.42)
    assert box_gap(box(0, 0, 0), box(0.05, 0, 0)) == 0.0
    assert inside_share(box(0, 0, 0.1, 0.02, 0.02), box(0, 0, 0, 0.1, 0.3)) == 1.0
    assert inside_share(box(1, 0, 0), box(0, 0, 0)) == 0.0
    assert np.allclose(union_box([box(0, 0, 0), box(1, 0, 0)]), [[-0.04, -0.04, 0], [1.04, 0.04, 0.08]])


def test_support_reads_the_surface_under_the_object_not_the_box_top():
    assert rests_on(CANDS[0], TABLE) and not rests_on(CANDS[2], TABLE) and not rests_on(CANDS[3], TABLE)
    # The shelf's box top (1.8 m) is no surface; its board's Gaussians are.
    assert not rests_on(CANDS[2], SHELF)
    assert rests_on(CANDS[2], SHELF, SHELF_POINTS) and not rests_on(CANDS[0], SHELF, SHELF_POINTS)
    on = rank("on", CANDS, TABLE)
    assert on.satisfied.tolist() == [True, True, False, False] and on.best() in (0, 1)
    assert rank("on", CANDS, SHELF, SHELF_POINTS).kept() == [2]


def test_containment_and_proximity():
    bowl = np.array([[1.5, -0.1, 1.2], [1.7, 0.1, 1.3]])
    assert rank("in", CANDS, bowl).kept() == []
    # An apple in the bowl (a quarter of it above the rim) and one beside it on the board.
    apples = np.stack([box(1.6, 0.0, 1.22, 0.03, 0.1), box(1.3, 0.0, 1.2, 0.03, 0.06)])
    assert rank("in", apples, bowl).kept() == [0]
    near = rank("near", CANDS, LEMON)
    assert near.order[0] == 0 and near.order[-1] == 3 and near.satisfied.tolist()[0]
    assert rank("far", CANDS, LEMON).best() == 3


@pytest.mark.parametrize(
    ("name", "w2c", "expected"),
    [
        ("leftmost", FROM_SOUTH, 0),
        ("rightmost", FROM_SOUTH, 2),
        ("leftmost", FROM_NORTH, 2),
        ("rightmost", FROM_NORTH, 0),
        ("frontmost", FROM_SOUTH, 1),
        ("backmost", FROM_SOUTH, 3),
        ("frontmost", FROM_NORTH, 3),
    ],
)
def test_view_relative_superlatives_follow_the_camera(name, w2c, expected):
    assert rank(name, CANDS, w2c=w2c).best() == expected


def test_view_relative_binary_relations():
    others = CANDS[[1, 2]]  # right of the lemon seen from the south, left of it from the north
    assert rank("right_of", others, LEMON, w2c=FROM_SOUTH).kept() == [0, 1]
    assert rank("left_of", others, LEMON, w2c=FROM_SOUTH).kept() == []
    assert rank("left_of", others, LEMON, w2c=FROM_NORTH).kept() == [0, 1]  # the nearer to the lemon first
    behind = rank("behind", CANDS[[0, 3]], LEMON, w2c=FROM_SOUTH)
    assert behind.kept() == [1]
    with pytest.raises(ValueError, match="camera"):
        rank("left_of", others, LEMON)
    with pytest.raises(ValueError, match="anchor"):
        rank("on", others)


def test_size_superlatives_and_negation():
    assert rank("biggest", CANDS).best() == 2 and rank("smallest", CANDS).best() == 1
    assert rank("tallest", CANDS).best() == 2 and rank("shortest", CANDS).best() == 1
    assert rank("highest", CANDS).best() == 2 and rank("lowest", CANDS).best() == 3
    assert sorted(negate(rank("biggest", CANDS)).kept()) == [0, 1, 3]
    assert negate(rank("on", CANDS, TABLE)).kept() == [2, 3]
    with pytest.raises(ValueError, match="unknown"):
        rank("under", CANDS)


def _unit(v):
    v = np.asarray(v, np.float32)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_absence_samples_leave_out_near_copies_and_look_alikes():
    # Two apples (look-alikes sharing the category "apple"), a lemon, a mug. Directions: 0 apple-ness
    # (1 red / green), 2 citrus, 3 drinkware; every text's wording is its own but "apple".
    feats = _unit([[1, 0.3, 0, 0], [1, 0.35, 0.05, 0], [1, 0, 0, 0], [1, -0.3, 0, 0],
                   [1, -0.35, 0.05, 0], [1, 0, 0, 0], [0.2, 0, 1, 0], [0.25, 0, 1, 0.05],
                   [0, 0, 0.1, 1], [0, 0, 0.15, 1]])  # fmt: skip
    texts = np.array(["red apple", "crimson pome", "apple", "green apple", "verdant pome", "apple",
                      "lemon", "citrus", "mug", "cup"])  # fmt: skip
    owner = np.array([0, 0, 0, 1, 1, 1, 2, 2, 3, 3])
    levels = {"apple": "category", "red apple": "specific", "green apple": "specific"}
    scores, present = absence_samples(feats, texts, owner, levels)
    assert present.sum() == (~present).sum() == 9  # one pair per distinct text
    by = dict(zip(["red apple", "crimson pome", "apple"], scores[0::2][:3], strict=True))
    # "red apple" may not meet "apple" (a shared word) but meets "crimson pome", its own other wording.
    assert by["red apple"] == pytest.approx(float(feats[0] @ feats[1]), abs=1e-6)
    # With both apples gone, "red apple" meets only the lemon, the mug and their wordings.
    assert scores[1] == pytest.approx(float(np.max(feats[6:] @ feats[0])), abs=1e-6)
    cal = calibrate_absence(feats, texts, owner, levels)
    assert cal["balanced_accuracy"] == 1.0
    assert scores[~present].max() < cal["threshold"] < scores[present].min()
    # A single kind of thing gives no absent sample: no cut.
    assert calibrate_absence(feats[:3], texts[:3], np.array([0, 0, 0])) is None


def test_relations_bench_generates_only_clear_queries():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "relations_bench.py"
    spec = importlib.util.spec_from_file_location("relations_bench", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)

    def inst(i, label, category, color, b, kind="object"):
        return {"id": i, "label": label, "category": category, "color": color, "kind": kind,
                "supercategories": ["fruit"], "aabb_world": b.tolist()}  # fmt: skip

    scene = {
        "instances": [
            inst(1, "red apple", "apple", "red", box(-0.3, 0.0, 0.75)),
            inst(2, "green apple", "apple", "green", box(0.3, 0.0, 0.75)),
            inst(3, "lemon", "lemon", "yellow", LEMON),
            inst(4, "table", "table", "wood", TABLE, "background"),
        ]
    }
    qs = {q.text: q for q in bench.generate(scene, FROM_SOUTH, 0)}
    assert qs["the apple closest to the lemon"].ids == [1]
    assert qs["the apple closest to the lemon"].anchor_ids == [3]
    assert qs["the apple farthest from the lemon"].ids == [2]
    assert qs["the leftmost apple"].ids == [1] and qs["the rightmost apple"].ids == [2]
    assert qs["the apple that is not red"].ids == [2]
    assert qs["how many apples are there"].count == 2 and qs["both apples"].ids == [1, 2]
    # The red apple is 0.1 m left of the lemon, 0.04 of the image width from 2.5 m: no clear side.
    assert "the apple right of the lemon" not in qs and "the apple left of the lemon" not in qs
    assert "the biggest apple" not in qs  # equal boxes: no clear superlative
    assert "a banana" in qs and "a pineapple" in qs and qs["a banana"].kind == "absent"
    scene["instances"].append(inst(5, "banana", "banana", "yellow", box(0.0, 0.3, 0.75)))
    assert "a banana" not in {q.text for q in bench.generate(scene, FROM_SOUTH, 0)}
