"""The fused ambiguity decision (saaf.calibration.decision): the space's scorer and the label bank's witness.

A 4-instance fake (red apple, green apple, duck, table) whose "autoencoder" leans towards the red apple, as
a trained space can on a wording it never saw: its scorer calls a shared wording specific, and only the
labels (tied between the two apples) can catch it.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from saaf.errors import SaafError
from saaf.query import LanguageField, QueryConfig
from test_query_fakes import ScorerSpace, fake_scene, gap_scorer, splats_at

pytestmark = pytest.mark.numeric  # run again under each CPU kernel (Makefile)


def _unit(*v: float) -> np.ndarray:
    a = np.asarray(v, np.float32)
    return a / np.linalg.norm(a)


# Axis 0 = red apple, 1 = green apple, 2 = duck, 3 = table. Each label has a second wording close to it,
# as a labeller writes them ("red apple", "a red apple"); "apple" is shared by both apples.
TEXTS = {
    "red apple": _unit(1, 0.1, 0, 0),
    "a red apple": _unit(1, 0.12, 0.02, 0),
    "green apple": _unit(0.1, 1, 0, 0),
    "a green apple": _unit(0.12, 1, 0.02, 0),
    "apple": _unit(1, 1, 0, 0),
    "an apple": _unit(1, 1, 0.03, 0),
    "yellow duck": _unit(0, 0, 1, 0),
    "a yellow duck": _unit(0.02, 0, 1, 0),
    "table": _unit(0, 0, 0, 1),
    "a table": _unit(0, 0.02, 0, 1),
    # Held-out wordings (no label): an apple of either kind, and the red one.
    "some apple or other": _unit(1, 1, 0.05, 0.02),
    "the crimson apple": _unit(1, 0.12, 0.03, 0.01),
}
LABELS = {
    1: ["red apple", "a red apple", "apple", "an apple"],
    2: ["green apple", "a green apple", "apple", "an apple"],
    3: ["yellow duck", "a yellow duck"],
    9: ["table", "a table"],
}


class TableEncoder:
    name, dim, simulated = "table", 4, True

    def encode_texts(self, texts: list[str]) -> np.ndarray:
        return np.stack([TEXTS[t] for t in texts]).astype(np.float32)


class LeaningSpace(ScorerSpace):
    """A linear "autoencoder" that shrinks the green apple's axis, so codes lean towards the red apple; the
    gap scorer (minus the best-minus-second prototype cosine, ambiguous above -0.3) reads its codes and
    calls "some apple or other" specific (-0.32)."""

    code_dim, variant = 4, "saaf"
    lean = np.diag(np.array([1, 0.62, 1, 1], np.float32))

    def __init__(self) -> None:
        self.prototypes = type("P", (), {"track_ids": np.array([1, 2, 3, 9]), "codes": np.eye(4)})()
        self.reference_codes = np.eye(4, dtype=np.float32)
        self.scorer = gap_scorer(self.reference_codes, -0.3)

    def encode(self, feats) -> np.ndarray:
        return np.asarray(feats, np.float32) @ self.lean


def _field(tmp_path, labels=LABELS, background=(9,), **kw) -> LanguageField:
    """The fake's query model; ``kw``: QueryConfig settings."""
    rng = np.random.default_rng(0)
    centres = np.array([[0.1, 0, 0.04], [-0.1, 0, 0.04], [0, 0.15, 0.05], [0, 0, -0.02]])
    means = np.concatenate([c + 0.02 * rng.normal(size=(50, 3)) for c in centres])
    feats = np.repeat(np.eye(4, dtype=np.float32), 50, axis=0)
    gaussians = splats_at(means)
    return LanguageField.assemble(
        scene=fake_scene(tmp_path),
        gaussians=gaussians,
        features=torch.tensor(feats),
        space=LeaningSpace(),
        encoder=TableEncoder(),
        labels={t: [{"text": x, "level": "specific"} for x in ts] for t, ts in labels.items()},
        background_tracks=background,
        config=QueryConfig(**kw),
    )


def test_the_labels_catch_a_shared_wording_the_scorer_calls_specific(tmp_path):
    lf = _field(tmp_path)
    assert lf.decision.label_witness is not None and lf.decision.label_witness.scale > 0
    res = lf.query("some apple or other")
    # The leaning space alone: specific, answered with the red apple (the paper's decision).
    alone = _field(tmp_path, decision="scorer").query("some apple or other")
    assert not alone.ambiguous and alone.scorer == "gap" and alone.track_id == 1
    # Fused: the apples' labels tie, so the query is asked about, with both apples as the choices.
    assert res.ambiguous and res.reason == "scorer" and res.scorer == "gap+labels"
    assert res.score > res.threshold == 0.0
    assert sorted(c.track_id for c in res.candidates) == [1, 2] and len(res.gaussians) == 0
    # A specific wording stays specific: both witnesses agree.
    red = lf.query("the crimson apple")
    assert not red.ambiguous and red.track_id == 1 and red.score < 0.0


def test_a_wrong_label_on_a_background_track_does_not_flip_a_specific_query(tmp_path):
    """The labeller also called the table "red apple": with the table's kind (background) the copy is no
    row of the bank, so the labels' witness and the fused decision still answer the red apple; read as an
    object's label the same error ties the table with the red apple and the witness says ambiguous."""
    wrong = {**LABELS, 9: ["table", "a table", "red apple", "a red apple"]}

    def witness(lf: LanguageField) -> tuple[bool, list[int]]:
        bank = lf.label_bank
        s = bank.scores(TEXTS["the crimson apple"])
        cut = lf.decision.label_witness.threshold
        return bank.witness(s) > cut, sorted(bank.track_ids[bank.select(s)])

    lf = _field(tmp_path, labels=wrong)
    res = lf.query("the crimson apple")
    assert not res.ambiguous and res.track_id == 1 and res.reason == "scorer" and res.scorer == "gap+labels"
    assert witness(lf) == (False, [1])
    assert witness(_field(tmp_path, labels=wrong, background=())) == (True, [1, 9])


def test_the_scorer_decides_alone_when_the_labels_cannot_be_calibrated(tmp_path):
    # No label shared by two instances: the witness has no ambiguous example, so it is not used.
    lf = _field(tmp_path, labels={1: ["red apple"], 2: ["green apple"], 3: ["yellow duck"], 9: ["table"]})
    assert lf.decision.label_witness is None and not lf.decision.fuses
    res = lf.query("some apple or other")
    assert res.scorer == "gap" and res.threshold == -0.3
    with pytest.raises(SaafError, match="decision"):
        _field(tmp_path, decision="vote")


def test_tied_candidates_are_never_split_by_the_cap(tmp_path):
    # "an apple" on both apples ties them; a cap of one would keep an arbitrary one of the two.
    res = _field(tmp_path, max_candidates=1).query("some apple or other")
    assert sorted(c.track_id for c in res.candidates) == [1, 2]
    # Ties are ranked by the code's cosine to the prototypes: the leaning code points at the red apple.
    assert res.candidates[0].track_id == 1
