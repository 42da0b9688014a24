"""The clarification dialogue in a room (issue 23): twelve look-alike mugs on a table, a shelf and the floor,
a bowl alone on a counter. Questions name what tells the candidates apart (colour, the surface each stands
on, left / right in the asked view), numbers past ninth pick what the question numbered, several numbers
answer with several mugs in the order said, a surface no candidate stands on is said so with the question
again, and a reply that tells nothing apart asks again.

The field is hand-made as in test_spatial: one-hot codes per track, a text encoder summing word vectors,
Gaussian clouds at known places, so every expected answer follows from the construction. Two room-scale
traps are built in: one mug's Gaussians cover only its upper part (its box stops 10 cm above the shelf,
as a room's selections do; the floor is under the shelf too), and the floor is two pieces with a mug on
the smaller one.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from saaf.query import Dialogue
from saaf.query.config import QueryConfig
from saaf.query.dialogue import positions
from saaf.query.field import LanguageField
from saaf.query.spatial import ordinal_word, parse_reply
from test_query_fakes import gap_scorer, splats_at
from test_spatial import OneHotSpace, grey_scene

T = 17
TABLE, SHELF, FLOOR, COUNTER = 14, 15, 16, 17
HEIGHT = {TABLE: 0.75, SHELF: 1.2, FLOOR: 0.0, COUNTER: 0.9}
# id: (colour, surface, centre xy, radius)
MUGS = {
    1: ("red", TABLE, (-0.45, 0.0), 0.04),
    2: ("blue", TABLE, (-0.15, 0.0), 0.035),
    3: ("green", TABLE, (0.15, 0.0), 0.035),
    4: ("red", TABLE, (0.45, 0.0), 0.04),
    5: ("red", SHELF, (1.3, 0.0), 0.04),
    6: ("blue", SHELF, (1.5, 0.0), 0.07),  # the biggest
    7: ("green", SHELF, (1.7, 0.0), 0.04),  # tall, only its upper part has Gaussians
    8: ("blue", SHELF, (1.9, 0.0), 0.035),
    9: ("red", FLOOR, (-0.6, -1.0), 0.05),  # the biggest on the floor
    10: ("blue", FLOOR, (-0.2, -1.0), 0.04),
    11: ("green", FLOOR, (0.2, -1.0), 0.02),  # the smallest
    12: ("blue", FLOOR, (1.6, -1.0), 0.04),  # on the floor's smaller piece
}
BOWL = 13  # on the counter: no mug is
LABELS = {
    **{t: [f"{c} mug", "mug"] for t, (c, *_) in MUGS.items()},
    BOWL: ["white bowl", "bowl"],
    TABLE: ["a light wooden table", "table"],
    SHELF: ["a tall dark shelf", "shelf"],
    FLOOR: ["a grey tiled floor", "floor"],
    COUNTER: ["a white kitchen counter", "counter"],
}
E = np.eye(T)
WORDS = {
    "mug": sum(E[t - 1] for t in MUGS),
    **{c: 2 * sum(E[t - 1] for t, m in MUGS.items() if m[0] == c) for c in ("red", "blue", "green")},
    "bowl": E[BOWL - 1],
    "white": E[BOWL - 1],
    "table": E[TABLE - 1],
    "shelf": E[SHELF - 1],
    "floor": E[FLOOR - 1],
    "counter": E[COUNTER - 1],
}
TARGET = np.array([0.6, 0.0, 0.7])
EYES = [np.array([0.6, -3.5, 1.8]), np.array([0.6, 3.5, 1.8])]  # view 1 faces view 0: left is right


class WordEncoder:
    name = "words"
    dim = T
    simulated = True

    def encode_texts(self, texts: list[str]) -> np.ndarray:
        out = []
        for t in texts:
            v = sum((WORDS.get(w, np.zeros(T)) for w in t.lower().split()), np.zeros(T))
            out.append(v / max(np.linalg.norm(v), 1e-12))
        return np.asarray(out, np.float32)


class RoomSpace(OneHotSpace):
    code_dim = T

    def __init__(self) -> None:
        super().__init__()
        self.prototypes.track_ids = np.arange(1, T + 1)
        self.prototypes.codes = np.eye(T, dtype=np.float32)
        self.reference_codes = self.prototypes.codes
        self.scorer = gap_scorer(self.reference_codes, -0.3)


def _plane(x: tuple[float, float], y: tuple[float, float], z: float, step: float) -> np.ndarray:
    gx, gy = np.meshgrid(np.arange(x[0], x[1] + 1e-9, step), np.arange(y[0], y[1] + 1e-9, step))
    return np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], 1)


def _gaussians() -> tuple[dict[str, torch.Tensor], np.ndarray]:
    rng = np.random.default_rng(0)
    means, feats = [], []
    objects = {**{t: (s, xy, r) for t, (_, s, xy, r) in MUGS.items()}, BOWL: (COUNTER, (0.0, 1.2), 0.05)}
    for tid, (surface, (x, y), r) in objects.items():
        d = rng.normal(size=(400, 3))
        pts = np.array([x, y, HEIGHT[surface] + r]) + r * d / np.linalg.norm(d, axis=1, keepdims=True)
        if tid == 7:  # a tall one (30 cm) seen only from 10 cm up: its box stops well above the shelf
            a = rng.uniform(0, 2 * np.pi, 400)
            z = HEIGHT[surface] + rng.uniform(0.1, 0.3, 400)
            pts = np.stack([x + r * np.cos(a), y + r * np.sin(a), z], 1)
        means.append(pts)
        feats.append(np.tile(E[tid - 1], (len(pts), 1)))
    planes = {
        TABLE: [_plane((-0.6, 0.6), (-0.4, 0.4), HEIGHT[TABLE], 0.02)],
        SHELF: [_plane((1.15, 2.05), (-0.2, 0.2), HEIGHT[SHELF], 0.02)],
        # The floor in two pieces 30 cm apart (the bigger one under the table): one query keeps one piece.
        FLOOR: [_plane((-1.0, 0.9), (-1.5, 1.5), 0.0, 0.05), _plane((1.2, 2.2), (-1.5, 0.5), 0.0, 0.05)],
        COUNTER: [_plane((-0.6, 0.6), (1.0, 1.4), HEIGHT[COUNTER], 0.02)],
    }
    for sid, parts in planes.items():
        for p in parts:
            means.append(p)
            feats.append(np.tile(E[sid - 1], (len(p), 1)))
    return splats_at(np.concatenate(means)), np.concatenate(feats)


@pytest.fixture(scope="module")
def field(tmp_path_factory) -> LanguageField:
    gs, feats = _gaussians()
    return LanguageField.assemble(
        scene=grey_scene(tmp_path_factory.mktemp("room"), EYES, TARGET),
        gaussians=gs,
        features=torch.tensor(feats, dtype=torch.float32),
        space=RoomSpace(),
        encoder=WordEncoder(),
        labels={
            t: [{"text": x, "level": "specific" if k == 0 else "category"} for k, x in enumerate(ls)]
            for t, ls in LABELS.items()
        },
        config=QueryConfig(max_candidates=12),
        background_tracks=(TABLE, SHELF, FLOOR, COUNTER),
    )


def _ask(field: LanguageField, view: int = 0) -> tuple[Dialogue, list[int]]:
    d = Dialogue(field, view=view)
    turn = d.say("mug")
    assert turn.kind == "question", turn.text
    ids = [c.track_id for c in turn.candidates]
    assert sorted(ids) == list(MUGS)
    return d, ids


def test_positions_parse_past_ninth_in_the_order_said():
    assert positions("the tenth").numbers == [10]
    assert positions("the 11th one").numbers == [11]
    assert positions("number twelve").numbers == [12]
    assert positions("number twenty one").numbers == [21]
    assert positions("the twenty second").numbers == [22]
    assert positions("the second and the fourth").numbers == [2, 4]
    assert positions("the fourth and the second").numbers == [4, 2]
    assert positions("the last one").numbers == [-1]
    assert positions("the second to last").numbers == [-2]
    assert positions("the red one").numbers == []
    assert positions("the third from the right").side == "right"
    assert [ordinal_word(k) for k in (9, 12, 21, 22, 23, 111)] == [
        "ninth", "twelfth", "21st", "22nd", "23rd", "111th",
    ]  # fmt: skip


@pytest.mark.parametrize("view", [0, 1])
def test_question_names_colour_surface_and_side_per_candidate(field, view):
    d, ids = _ask(field, view)
    by_id = dict(zip(ids, d._details, strict=True))
    left, right = ("on the left", "on the right") if view == 0 else ("on the right", "on the left")
    surface = {TABLE: "on the table", SHELF: "on the shelf", FLOOR: "on the floor"}
    expected = {t: surface[s] for t, (_, s, _, _) in MUGS.items()}
    # Same colour on the same surface: told apart left to right in the asked view.
    for a, b in ((1, 4), (6, 8), (10, 12)):
        expected[a] += " " + left
        expected[b] += " " + right
    assert by_id == expected
    text = Dialogue(field, view=view).say("mug").text
    assert text.startswith("I see 12 candidates: (1) ") and "(12) " in text
    for t, (colour, *_) in MUGS.items():
        assert f"({ids.index(t) + 1}) a {colour} mug {expected[t]}" in text


@pytest.mark.parametrize(
    "reply,numbers",
    [
        ("the tenth", [10]),
        ("the 11th one", [11]),
        ("number twelve", [12]),
        ("12", [12]),
        ("the last one", [12]),
        ("the second to last", [11]),
        ("the second and the fourth", [2, 4]),
        ("the fourth and the second", [4, 2]),
        ("the ninth, the tenth and the first", [9, 10, 1]),
    ],
)
def test_numbers_pick_what_the_question_numbered_in_the_order_said(field, reply, numbers):
    d, ids = _ask(field)
    named = {t: f"a {MUGS[t][0]} mug {detail}" for t, detail in zip(ids, d._details, strict=True)}
    turn = d.say(reply)
    assert turn.kind == "answer", turn.text
    assert [c.track_id for c in turn.candidates] == [ids[n - 1] for n in numbers]
    if len(numbers) == 1:
        assert turn.result.track_id == ids[numbers[0] - 1]
    else:
        order = [turn.text.index(named[ids[n - 1]]) for n in numbers]
        assert order == sorted(order), turn.text
        want = np.unique(np.concatenate([field.query_instance(ids[n - 1]).gaussians for n in numbers]))
        assert np.array_equal(turn.result.gaussians, want)
    assert d.pending is None


def test_number_past_the_candidates_asks_again(field):
    d, ids = _ask(field)
    pending = d.pending
    turn = d.say("the thirteenth")
    assert turn.kind == "question" and turn.text.startswith("Sorry, there is no thirteenth one. I see 12")
    assert d.pending is pending
    assert d.say("the tenth").result.track_id == ids[9]


def test_numbers_after_narrowing_follow_the_new_question(field):
    d, _ = _ask(field)
    again = d.say("the blue one")
    blue = [t for t, m in MUGS.items() if m[0] == "blue"]
    assert again.kind == "question" and sorted(c.track_id for c in again.candidates) == blue
    narrowed = [c.track_id for c in again.candidates]
    assert again.text.startswith(f"Which of these? I see {len(blue)} candidates: (1) ")
    assert d.say("the fifth").result.track_id == narrowed[4]


@pytest.mark.parametrize(
    "view,reply,expected",
    [
        (0, "the second red one from the left", 1),
        (1, "the second red one from the left", 4),  # seen from the other side
        (0, "the first blue one from the right", 8),
    ],
)
def test_counted_from_a_side_of_the_view(field, view, reply, expected):
    d, _ = _ask(field, view)
    turn = d.say(reply)
    assert turn.kind == "answer" and turn.result.track_id == expected, turn.text


@pytest.mark.parametrize("reply", ["the one on the counter", "the red one on the counter", "on the counter"])
def test_surface_no_candidate_is_on_says_so_and_asks_again(field, reply):
    d, ids = _ask(field)
    pending = d.pending
    turn = d.say(reply)
    assert turn.kind == "question"
    assert turn.text.startswith("None of them is on the counter. I see 12 candidates: (1) "), turn.text
    assert d.pending is pending and turn.result is pending  # the same query, still open: no new query
    assert [c.track_id for c in turn.candidates] == ids
    assert d.say("the one on the shelf on the right").result.track_id == 8


@pytest.mark.parametrize("reply", ["hmm", "the mug", "that one please"])
def test_reply_that_tells_nothing_apart_asks_again(field, reply):
    d, ids = _ask(field)
    pending = d.pending
    turn = d.say(reply)
    assert turn.kind == "question" and turn.text.startswith("Sorry, which one? I see 12"), turn.text
    assert d.pending is pending and [c.track_id for c in turn.candidates] == ids


def test_size_reply_among_look_alikes_of_one_size_asks_about_those(field):
    """Two red mugs of one size on the table: "the biggest" of them is no choice, it asks again."""
    d, _ = _ask(field)
    turn = d.say("the biggest red one on the table")
    assert turn.kind == "question" and sorted(c.track_id for c in turn.candidates) == [1, 4], turn.text
    # Asked again about those two, each named by its nearest other object.
    assert turn.text.startswith("Which of these? I see a red mug next to the blue mug and a red mug next to")
    assert d.say("the one by the green mug").result.track_id == 4


@pytest.mark.parametrize(
    "reply,expected",
    [
        ("the biggest one", 6),
        ("the smallest one", 11),
        ("the biggest one on the floor", 9),
        ("the smallest one on the shelf", 8),
        ("the green one on the shelf", 7),  # its box stops 10 cm above the shelf
        ("the blue one on the floor on the right", 12),  # on the floor's smaller piece
        ("the one on the table on the left", 1),
    ],
)
def test_size_and_surface_replies_resolve_in_3d(field, reply, expected):
    d, _ = _ask(field)
    turn = d.say(reply)
    assert turn.kind == "answer" and turn.result.track_id == expected, turn.text


def test_a_surface_is_named_by_its_head_noun():
    """A surface's other words count only beside its noun: "light" alone is not the light wooden table."""
    names = ["light wooden table", "kitchen counter"]
    assert parse_reply("the light one", names, set()).surface_words == []
    assert parse_reply("the light one", names, set()).rest == ["light"]
    assert parse_reply("the one on the light wooden table", names, set()).surface_words == [
        "light", "wooden", "table",
    ]  # fmt: skip
    assert parse_reply("on the kitchen counter", names, set()).surface_words == ["kitchen", "counter"]
