"""Clarification that scales: four look-alike mugs on a table and a shelf, told apart by colour, surface,
size and position, and replies resolved in 3-D (left / right in the asked view, nearest, biggest, on, by).

The field is hand-made: one-hot codes per track, a text encoder summing word vectors, Gaussian clouds at
known places, and two cameras facing each other across the room, so every expected answer follows from the
construction; a relation computed wrongly (left and right swapped, a wrong camera frame, "on" read from box
tops) picks another mug.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from saaf.io import write_png
from saaf.query import Dialogue
from saaf.query.boxes import support_of, to_camera
from saaf.query.config import QueryConfig
from saaf.query.field import LanguageField
from saaf.scene import Camera, Frame, Scene
from saaf.scene.camera import look_at_gl
from test_query_fakes import FakeSpace, gap_scorer, splats_at

# Tracks: 1 red mug (table, left), 2 small blue mug (table, right), 3 big blue mug (shelf), 4 green mug
# (shelf), 5 lemon (table, beside the red mug), 6 table, 7 shelf.
T = 7
TABLE_Z, SHELF_Z = 0.75, 1.2
OBJECTS = {  # centre xy, radius, surface height
    1: ((-0.3, 0.2), 0.04, TABLE_Z),
    2: ((0.3, -0.2), 0.03, TABLE_Z),
    3: ((1.15, 0.0), 0.06, SHELF_Z),
    4: ((1.5, 0.0), 0.04, SHELF_Z),
    5: ((-0.2, 0.32), 0.03, TABLE_Z),
}
LABELS = {
    1: ["red mug", "mug"],
    2: ["blue mug", "mug"],
    3: ["blue mug", "mug"],
    4: ["green mug", "mug"],
    5: ["lemon", "fruit"],
    6: ["a light wooden table", "table"],
    7: ["an open dark wooden shelf", "shelf"],
}
E = np.eye(T)
WORDS = {
    "mug": E[0] + E[1] + E[2] + E[3],
    "red": 2 * E[0],
    "blue": 1.4 * (E[1] + E[2]),
    "green": 2 * E[3],
    "lemon": E[4],
    "fruit": E[4],
    "table": E[5],
    "shelf": E[6],
}
# Two cameras looking at the middle of the room across it: from -y (view 0) and from +y (view 1), so that
# left in one is right in the other.
TARGET = np.array([0.6, 0.0, 0.9])
EYES = [np.array([0.6, -2.2, 1.6]), np.array([0.6, 2.2, 1.6])]


class WordEncoder:
    name = "words"
    dim = T
    simulated = True

    def __init__(self) -> None:
        self.calls = 0
        self.texts: list[str] = []

    def encode_texts(self, texts: list[str]) -> np.ndarray:
        self.calls += 1
        self.texts += list(texts)
        out = []
        for t in texts:
            v = sum((WORDS.get(w, np.zeros(T)) for w in t.lower().split()), np.zeros(T))
            out.append(v / max(np.linalg.norm(v), 1e-12))
        return np.asarray(out, np.float32)


class Prototypes:
    track_ids = np.arange(1, T + 1)
    codes = np.eye(T, dtype=np.float32)


class OneHotSpace(FakeSpace):
    """test_query_fakes' space (identity encoder, gap scorer: ambiguous when the two best prototype
    cosines are within 0.3) over T one-hot prototypes, counting its encodes."""

    code_dim = T

    def __init__(self) -> None:
        self.prototypes = Prototypes()
        self.reference_codes = Prototypes.codes
        self.scorer = gap_scorer(self.reference_codes, -0.3)
        self.encodes = 0

    def encode(self, feats):
        self.encodes += 1
        return super().encode(feats)


def _gaussians(rng: np.random.Generator) -> tuple[dict[str, torch.Tensor], np.ndarray]:
    means, feats = [], []
    for tid, ((x, y), r, z) in OBJECTS.items():
        d = rng.normal(size=(400, 3))
        means.append(np.array([x, y, z + r]) + r * d / np.linalg.norm(d, axis=1, keepdims=True))
        feats.append(np.tile(E[tid - 1], (400, 1)))
    # The table top (1.2 x 0.8 m) and the shelf board (0.8 x 0.4 m) as planes of Gaussians 1 cm apart, and the
    # shelf's posts reaching above the board (a "highest box top" reading of "on" would get the shelf wrong).
    gx, gy = np.meshgrid(np.linspace(-0.6, 0.6, 121), np.linspace(-0.4, 0.4, 81))
    means.append(np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, TABLE_Z)], 1))
    feats.append(np.tile(E[5], (gx.size, 1)))
    sx, sy = np.meshgrid(np.linspace(0.95, 1.75, 81), np.linspace(-0.2, 0.2, 41))
    board = np.stack([sx.ravel(), sy.ravel(), np.full(sx.size, SHELF_Z)], 1)
    posts = np.concatenate(
        [
            np.stack([np.full(181, px), np.full(181, py), np.linspace(0, 1.8, 181)], 1)
            for px in (0.95, 1.75)
            for py in (-0.2, 0.2)
        ]
    )
    means += [board, posts]
    feats += [np.tile(E[6], (len(board), 1)), np.tile(E[6], (len(posts), 1))]
    return splats_at(np.concatenate(means)), np.concatenate(feats)


def grey_scene(root, eyes: list[np.ndarray] = EYES, target: np.ndarray = TARGET) -> Scene:
    """A scene of grey 64x48 views from ``eyes`` looking at ``target`` (the fake fields need cameras only)."""
    w, h = 64, 48
    K = Camera.intrinsics(60.0, 60.0, w / 2, h / 2)
    frames = []
    for i, eye in enumerate(eyes):
        cam = Camera.from_c2w_gl(look_at_gl(eye, target), K, w, h)
        path = root / f"frame_{i:03d}.png"
        write_png(path, np.full((h, w, 3), 128, np.uint8))
        frames.append(Frame(index=i, name=path.name, image_path=path, camera=cam))
    return Scene(root=root, frames=frames, source_format="test")


def _field(root, candidate_source: str = "labels") -> LanguageField:
    gs, feats = _gaussians(np.random.default_rng(0))
    return LanguageField.assemble(
        scene=grey_scene(root),
        gaussians=gs,
        features=torch.tensor(feats, dtype=torch.float32),
        space=OneHotSpace(),
        encoder=WordEncoder(),
        labels={
            t: [{"text": x, "level": "specific" if k == 0 else "category"} for k, x in enumerate(ls)]
            for t, ls in LABELS.items()
        },
        config=QueryConfig(candidate_source=candidate_source),
        background_tracks=(6, 7),
    )


@pytest.fixture(scope="module")
def field(tmp_path_factory) -> LanguageField:
    return _field(tmp_path_factory.mktemp("spatial"))


def test_geometry_helpers():
    """The camera frame is OpenCV's (x right): seen from -y the +x side is on the right, from +y on the left;
    "on" is the surface with Gaussians just under the box, not the highest box."""
    cams = [
        Camera.from_c2w_gl(look_at_gl(e, TARGET), Camera.intrinsics(60, 60, 32, 24), 64, 48) for e in EYES
    ]
    pts = np.array([[-0.3, 0.0, 0.8], [1.5, 0.0, 0.8]])
    x0, x1 = to_camera(cams[0].w2c, pts)[:, 0], to_camera(cams[1].w2c, pts)[:, 0]
    assert x0[0] < x0[1] and x1[0] > x1[1]
    board = np.stack([np.linspace(1.0, 1.7, 50), np.zeros(50), np.full(50, 1.2)], 1)
    post = np.stack([np.full(30, 1.1), np.zeros(30), np.linspace(0, 1.8, 30)], 1)
    floor = np.stack([np.linspace(0.9, 1.8, 50), np.zeros(50), np.zeros(50)], 1)
    box = np.array([[1.1, -0.04, 1.2], [1.2, 0.04, 1.28]])
    assert support_of(box, {7: np.concatenate([board, post]), 9: floor}) == 7
    assert support_of(box + [0, 0, -1.2], {7: np.concatenate([board, post]), 9: floor}) == 9
    assert support_of(box + [0, 3.0, 0], {7: board}) is None


def test_question_names_where_each_look_alike_is(field):
    d = Dialogue(field, view=0)
    turn = d.say("mug")
    assert turn.kind == "question"
    assert {c.track_id for c in turn.candidates} == {1, 2, 3, 4}
    by_id = dict(zip([c.track_id for c in turn.candidates], d._details, strict=True))
    assert by_id == {1: "on the table", 2: "on the table", 3: "on the shelf", 4: "on the shelf"}
    assert "a blue mug on the table" in turn.text and "a blue mug on the shelf" in turn.text


@pytest.mark.parametrize(
    "view,reply,expected",
    [
        (0, "the one on the left", 1),  # seen from -y, the smallest x is on the left
        (1, "the one on the left", 4),  # seen from +y, the largest x is
        (0, "the rightmost one", 4),
        (1, "the one on the right", 1),
        (0, "the one nearest to me", 2),
        (1, "the one farthest from the camera", 2),
        (1, "the closest", 3),
        (0, "the biggest", 3),
        (0, "the smallest blue one", 2),
        (0, "the blue one on the shelf", 3),
        (0, "the one on the table on the right", 2),
        (0, "the one by the lemon", 1),
        (0, "the green one", 4),
        (0, "the red one", 1),
    ],
)
def test_spatial_and_colour_replies_resolve_in_3d(field, view, reply, expected):
    d = Dialogue(field, view=view)
    assert d.say("mug").kind == "question"
    turn = d.say(reply)
    assert turn.kind == "answer", turn.text
    assert turn.result.track_id == expected
    c = turn.result.centroid
    (x, y), r, z = OBJECTS[expected]
    assert np.linalg.norm(c - [x, y, z + r]) < 0.02


def test_spatial_reply_that_leaves_several_asks_about_those(field):
    d = Dialogue(field, view=0)
    d.say("mug")
    again = d.say("the blue one")  # two blue mugs: one on the table, one on the shelf
    assert again.kind == "question" and {c.track_id for c in again.candidates} == {2, 3}
    assert "a blue mug on the table and a blue mug on the shelf" in again.text
    turn = d.say("the one on the shelf")
    assert turn.kind == "answer" and turn.result.track_id == 3
    assert turn.text == "Here is a blue mug on the shelf."


def test_reply_is_encoded_once_and_labels_mode_never_narrows_by_codes(tmp_path):
    """Issue 13: one text encoding and one compression per reply; under candidate_source="labels" the
    prototypes play no part in choosing (scrambled, the answer stays)."""
    for source in ("labels", "codes"):
        lf = _field(tmp_path / source, candidate_source=source)
        d = Dialogue(lf, view=0)
        d.say("mug")
        labels = {x for ls in LABELS.values() for x in ls}
        seen, encodes = len(lf.encoder.texts), lf.space.encodes
        turn = d.say("the crimson red one")
        assert turn.result.track_id == 1
        replies = [t for t in lf.encoder.texts[seen:] if t not in labels]  # label texts are encoded once each
        assert len(replies) == 1 and "crimson" in replies[0], replies
        assert lf.space.encodes - encodes == 1
        assert d.say("mug").kind == "question"
        seen = len(lf.encoder.texts)
        assert d.say("the one on the left").result.track_id == 1
        assert lf.encoder.texts[seen:] == []  # a purely spatial reply encodes nothing
    lf = _field(tmp_path / "scrambled")
    d = Dialogue(lf, view=0)
    d.say("mug")
    lf.decide.prototypes = lf.prototypes[::-1].copy()  # codes now point at the wrong tracks
    assert d.say("the green one").result.track_id == 4
