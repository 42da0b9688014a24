"""One decision, calibrated once: the calibration stage stores every value the query decision reads, a field
load computes none, and the stored decision is the one a load-time calibration of the same run (the rule
before the calibration stage stored it) would make, value for value and answer for answer."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from saaf.calibration import decision as decision_mod
from saaf.calibration.decision import Decision, Witness
from saaf.calibration.labels import LabelBank
from saaf.errors import SaafError
from saaf.pipeline import Run
from saaf.query import LanguageField, QueryConfig


def _load_time_decision(lf: LanguageField, rule: str) -> Decision:
    """The decision as LanguageField computed it at every load before the calibration stage stored it
    (written out here, not through saaf.calibration.decision): the bank's margin and witness calibrated
    on its left-out label texts, the scorer's spread over the codes of the bank's distinct texts."""
    bank = lf.label_bank
    samples = list(bank.left_out())
    margin = bank.calibrate_margin(samples)
    witness = bank.calibrate_witness(samples)
    _, first = np.unique(bank.texts, return_index=True)
    codes = lf.space.encode(bank.feats[np.sort(first)])
    scale = float(max(np.std(np.asarray(lf.space.scorer.score(codes), np.float64)), 1e-6))
    threshold = float(lf.space.threshold)
    return Decision(
        rule, lf.space.scorer.name, threshold, float(lf.space.tau), margin, Witness(threshold, scale),
        None if witness is None else Witness(witness[0].threshold, witness[1]),
    )  # fmt: skip


@pytest.fixture(scope="module")
def run(small_run):
    return Run.open(small_run)


def test_a_field_load_calibrates_nothing(run, monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("a field load calibrated")

    for owner, name in (
        (LabelBank, "calibrate_margin"),
        (LabelBank, "calibrate_witness"),
        (LabelBank, "left_out"),
        (decision_mod, "calibrate_decision"),
        (decision_mod, "code_scorer_scales"),
    ):
        monkeypatch.setattr(owner, name, refuse)
    lf = LanguageField.load(run)
    assert lf.decision.fuses and lf.label_bank.margin == lf.decision.margin
    assert lf.query("apple").scorer.endswith("+labels")


@pytest.mark.parametrize("rule", ["fused", "scorer"])
def test_the_stored_decision_is_the_load_time_one(run, rule):
    lf = QueryConfig(decision=rule).setup(run)
    assert lf.decision == _load_time_decision(lf, rule)  # every value equal, not close
    before = LanguageField.assemble(
        scene=lf.scene, gaussians=lf.gaussians, features=lf.features, space=lf.space, encoder=lf.encoder,
        labels=lf.labels, config=lf.config, decision=_load_time_decision(lf, rule),
        text_bank={t: f for t, f in zip(lf.label_bank.texts, lf.label_bank.feats, strict=True)},
        background_tracks=lf.background_tracks,
    )  # fmt: skip
    texts = sorted(set(lf.label_bank.texts.tolist())) + [q.text for q in lf.scene.queries]
    view = lf.scene.split()[1][0]
    for text in texts:
        a, b = lf.query(text, view=view), before.query(text, view=view)
        assert (a.score, a.threshold, a.scorer, a.ambiguous, a.reason) == (
            b.score, b.threshold, b.scorer, b.ambiguous, b.reason,
        ), text  # fmt: skip
        assert [dataclasses.astuple(c) for c in a.candidates] == [
            dataclasses.astuple(c) for c in b.candidates
        ]
        np.testing.assert_array_equal(a.mask, b.mask)
        np.testing.assert_array_equal(a.gaussians, b.gaussians)


def test_a_calibration_without_the_decision_is_named(run, tmp_path):
    import shutil

    from saaf.io import read_json, write_json

    copy = tmp_path / "run"
    shutil.copytree(run.path, copy)
    cal = read_json(copy / "calibration" / "calibration.json")
    del cal["decision"]
    write_json(copy / "calibration" / "calibration.json", cal)
    with pytest.raises(SaafError, match="stores no decision thresholds") as e:
        LanguageField.load(copy)
    assert "calibration.json" in str(e.value)
    with pytest.raises(SaafError, match="--decision"):
        QueryConfig(decision="vote")
