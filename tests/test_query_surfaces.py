"""A surface split into several background tracks (one per wall plane) answered as one, and the evaluation's
mapping of background tracks to the background instances a scene writes.

The fake: an apple (track 1), a wall split into three tracks (5, 6, 7, each labelled alike, as the
labeller names each wall plane) and a floor (8). Text features are 3-d (apple, wall, floor); codes 5-d,
one axis per track, so each track's prototype is its own axis and "wall" lies between the three walls.
"""

from __future__ import annotations

import numpy as np
import torch

from saaf.autoencoder.scorers import AmbiguityScorer
from saaf.calibration.labels import LabelBank
from saaf.eval.protocol import track_to_gt
from saaf.query import LanguageField, QueryConfig
from saaf.scene.scene import Instance
from test_query_fakes import ScorerSpace, fake_scene, splats_at


def _unit(*v: float) -> np.ndarray:
    a = np.asarray(v, np.float32)
    return a / np.linalg.norm(a)


TEXTS = {
    "red apple": _unit(1, 0, 0),
    "a red apple": _unit(1, 0.05, 0),
    "green wall": _unit(0, 1, 0.05),
    "a wall": _unit(0.02, 1, 0),
    "blue floor": _unit(0, 0.05, 1),
    "a floor": _unit(0.02, 0, 1),
    "the walls of the room": _unit(0, 1, 0.5),  # the walls best, the floor 0.4 below (a wide margin's)
}
LABELS = {
    1: ["red apple", "a red apple"],
    5: ["green wall", "a wall"],
    6: ["green wall", "a wall"],
    7: ["green wall", "a wall"],
    8: ["blue floor", "a floor"],
}
TRACKS = np.array([1, 5, 6, 7, 8])
CENTRES = np.array([[0, 0, 0.05], [0.5, 0, 0.3], [0, 0.5, 0.3], [-0.5, 0, 0.3], [0, 0, -0.05]])


class Encoder:
    name, dim, simulated = "table", 3, True

    def encode_texts(self, texts: list[str]) -> np.ndarray:
        return np.stack([TEXTS[t] for t in texts]).astype(np.float32)


class Specific(AmbiguityScorer):
    """Scores every code -1: specific at any threshold above it."""

    name = "stub"

    def _raw(self, z: np.ndarray) -> np.ndarray:
        return np.full(len(z), -1.0)


class SpecificSpace(ScorerSpace):
    """Text feature -> code: the apple's axis, the wall's spread over the three walls, the floor's axis;
    its scorer calls every code specific, so only the surface rule shapes the answer."""

    code_dim, variant = 5, "saaf"
    lift = np.array(
        [[1, 0, 0, 0, 0], [0, 1, 1, 1, 0], [0, 0, 0, 0, 1]], np.float32
    )  # [3, 5] text axis -> code axes

    def __init__(self) -> None:
        self.prototypes = type("P", (), {"track_ids": TRACKS, "codes": np.eye(5)})()
        self.reference_codes = np.eye(5, dtype=np.float32)
        self.scorer = Specific()
        self.scorer.set_threshold(0.0)

    def encode(self, feats) -> np.ndarray:
        return np.asarray(feats, np.float32) @ self.lift


def _field(tmp_path, surfaces: str = "tied") -> LanguageField:
    rng = np.random.default_rng(0)
    means = np.concatenate([c + 0.02 * rng.normal(size=(40, 3)) for c in CENTRES])
    feats = np.repeat(np.eye(5, dtype=np.float32), 40, axis=0)
    return LanguageField.assemble(
        scene=fake_scene(tmp_path),
        gaussians=splats_at(means),
        features=torch.tensor(feats),
        space=SpecificSpace(),
        encoder=Encoder(),
        labels={t: [{"text": x, "level": "specific"} for x in ts] for t, ts in LABELS.items()},
        background_tracks=(5, 6, 7, 8),
        config=QueryConfig(decision="scorer", surfaces=surfaces),
    )


def test_tied_surfaces_are_the_tracks_that_carry_the_best_label():
    bank = LabelBank.build(TRACKS, LABELS, TEXTS, background={5, 6, 7, 8})
    s = bank.scores(TEXTS["the walls of the room"])
    assert s[1] == s[2] == s[3] > s[4] > s[0]
    assert list(bank.tied_surfaces(s, 2)) == [2, 1, 3]  # the asked-about wall first, then its ties
    assert list(bank.tied_surfaces(s, 4)) == [4]  # the floor is another surface
    assert list(bank.tied_surfaces(s, 0)) == [0]  # an object is never a surface's union


def test_a_specific_surface_query_is_the_union_of_its_tied_tracks(tmp_path):
    lf = _field(tmp_path)
    lf.label_bank.margin = 0.45  # wide enough to offer the floor too (0.4 below the walls)
    res = lf.query("the walls of the room")
    assert not res.ambiguous and res.track_id in (5, 6, 7)
    assert {c.track_id for c in res.candidates} == {5, 6, 7, 8}
    # The three walls' prototypes, not the floor's, and all three walls' Gaussians.
    assert len(res.retrieval_codes) == 3 and res.retrieval_codes[:, 4].max() == 0.0
    for wall in range(1, 4):  # each wall's cloud (40 Gaussians) is selected, the floor's is not
        assert np.isin(np.arange(40 * wall, 40 * wall + 40), res.gaussians).mean() > 0.6
    assert not np.isin(np.arange(160, 200), res.gaussians).any()
    # The rule before: every candidate when all are surfaces, so the floor came too.
    old = _field(tmp_path, surfaces="candidates")
    old.label_bank.margin = 0.45
    before = old.query("the walls of the room")
    assert len(before.retrieval_codes) == 4 and np.isin(np.arange(160, 200), before.gaussians).any()
    # An object query is untouched: the apple's prototype alone.
    apple = lf.query("red apple")
    assert apple.track_id == 1 and len(apple.retrieval_codes) == 1


class _Tracks:
    """A TrackSet stand-in: one frame whose track-id map is given."""

    def __init__(self, id_map: np.ndarray) -> None:
        self.frames, self._m = [0], id_map

    def id_map(self, frame: int) -> np.ndarray:
        return self._m


class _Scene:
    def __init__(self, gt: np.ndarray, instances: list[Instance]) -> None:
        self.gt, self.instances, self.background_id, self.root, self.has_instances = (
            gt,
            instances,
            0,
            ".",
            True,
        )

    def load_instance(self, frame: int) -> np.ndarray:
        return self.gt


def test_background_tracks_map_to_the_background_instance_they_lie_on():
    # Ground truth: an apple (1) on a table (9) before a wall (11); row 3 is unlisted background (0).
    gt = np.array([[11, 11, 11, 11], [9, 1, 1, 9], [9, 9, 9, 9], [0, 0, 0, 0]])
    # Track 2 covers the table and the apple (table pixels outnumber the apple's), track 3 the wall,
    # track 4 the unlisted background, track 5 the apple.
    tracks = np.array([[3, 3, 3, 3], [2, 5, 2, 2], [2, 2, 2, 2], [4, 4, 4, 4]])
    kinds = [
        Instance(1, "apple"),
        Instance(9, "table", kind="background"),
        Instance(11, "wall", kind="background"),
    ]
    assert track_to_gt(_Scene(gt, kinds), _Tracks(tracks)) == {2: 9, 3: 11, 4: 0, 5: 1}
    # Without background instances (background written as 0) every background track is 0, as before.
    flat = np.where(np.isin(gt, [9, 11]), 0, gt)
    assert track_to_gt(_Scene(flat, kinds[:1]), _Tracks(tracks)) == {2: 0, 3: 0, 4: 0, 5: 1}


def test_an_iou0_surface_query_answered_with_its_own_surface_is_no_background_failure():
    from saaf.eval.evaluate import _failures
    from saaf.scene.scene import Query

    kinds = [Instance(1, "apple"), Instance(9, "table", kind="background")]
    scene = _Scene(np.zeros((2, 2), int), kinds)
    saaf = {
        "per_query_iou": {"the tabletop": 0.0, "the apple": 0.0},
        "answers": [
            {"text": "the tabletop", "flagged": False, "track": 2},  # the table's own track
            {"text": "the apple", "flagged": False, "track": 2},  # an object query on the table's track
        ],
    }
    queries = [Query("the tabletop", [9], False), Query("the apple", [1], False)]
    rows = {r["text"]: r["background_track"] for r in _failures(saaf, frozenset({2}), {2: 9}, queries, scene)}
    assert rows == {"the tabletop": False, "the apple": True}
