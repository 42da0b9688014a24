"""Candidates of an ambiguous query scored against each instance's labels, with a calibrated margin."""

from __future__ import annotations

import numpy as np

from saaf.calibration.labels import LabelBank
from saaf.query import QueryConfig


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _bank(seed: int = 0) -> tuple[LabelBank, dict[str, np.ndarray]]:
    """Four instances; "apple" is shared by 1 and 2, "mug" by 3 and 4; each has two specific labels."""
    rng = np.random.default_rng(seed)
    base = {name: _unit(rng.normal(size=32)) for name in ("apple", "mug")}
    feats: dict[str, np.ndarray] = dict(base)
    texts = {1: ["apple"], 2: ["apple"], 3: ["mug"], 4: ["mug"]}
    for t, group in ((1, "apple"), (2, "apple"), (3, "mug"), (4, "mug")):
        for k in range(2):
            text = f"{group} {t}.{k}"
            # Specific labels lean on their group's direction, as "red apple" leans on "apple".
            feats[text] = _unit(base[group] + 0.9 * _unit(rng.normal(size=32)))
            texts[t].append(text)
    bank = LabelBank.build(np.array([1, 2, 3, 4]), texts, feats)
    bank.margin = bank.calibrate_margin()
    return bank, feats


def test_scores_take_the_best_label_of_each_instance():
    bank, feats = _bank()
    s = bank.scores(feats["apple"])
    assert s[0] == s[1] == np.float32(1.0) and max(s[2], s[3]) < 0.9
    # Leaving the label itself out, the apples still lead through their specific labels.
    s_out = bank.scores(feats["apple"], exclude="apple")
    assert min(s_out[:2]) > max(s_out[2:])


def test_select_keeps_ties_within_the_margin_and_the_best_first():
    bank, feats = _bank()
    assert sorted(bank.track_ids[bank.select(bank.scores(feats["mug"]))]) == [3, 4]
    assert bank.track_ids[bank.select(bank.scores(feats["mug 3.0"]))[0]] == 3
    assert list(bank.select(np.array([0.5, 0.9, 0.85, 0.1]), margin=0.1)) == [1, 2]


def test_calibrated_margin_recovers_shared_and_specific_labels():
    bank, feats = _bank()
    assert 0.0 <= bank.margin <= 0.4
    keep = set(bank.track_ids[bank.select(bank.scores(feats["apple"], exclude="apple"))].tolist())
    assert keep == {1, 2}
    # A margin of 0 cannot recover a shared label once it is left out; the calibration must beat it.
    zero = set(bank.track_ids[bank.select(bank.scores(feats["apple"], exclude="apple"), margin=0.0)].tolist())
    assert len(zero) == 1


def test_background_tracks_are_no_candidates_of_an_object_query():
    rng = np.random.default_rng(1)
    feats = {t: _unit(rng.normal(size=32)) for t in ("apple", "red apple", "green apple", "surface", "table")}
    # Track 9 is the table; the labeller wrongly also called it "red apple".
    texts = {1: ["apple", "red apple"], 2: ["apple", "green apple"], 9: ["surface", "table", "red apple"]}
    ids = np.array([1, 2, 9])
    plain = LabelBank.build(ids, texts, feats)
    assert 9 in plain.track_ids[plain.select(plain.scores(feats["red apple"]), margin=0.05)]
    bank = LabelBank.build(ids, texts, feats, background={9})
    assert "red apple" not in bank.texts[bank.owner == 2]  # the copy is no row of the bank
    assert list(bank.track_ids[bank.select(bank.scores(feats["red apple"]), margin=0.05)]) == [1]
    # However wide the margin, an object query offers objects only; a surface query still gets the table.
    assert sorted(bank.track_ids[bank.select(bank.scores(feats["apple"]), margin=2.0)]) == [1, 2]
    assert bank.track_ids[bank.select(bank.scores(feats["table"]))[0]] == 9


def test_one_candidate_is_answered_and_retrieved_with_the_target_prototype(tmp_path):
    """ "red duck": the gap scorer flags the code (it sits between the red apple and the duck, 0.71 from
    each, below tau 0.8) but the labels name one object, the duck: answered with it, and the mask and the
    Gaussians come from the duck's prototype; the paper's reading (``retrieve_with="query"``) finds nothing
    with the query's own code, and ``ask_one`` keeps the scorer's verdict."""
    from test_query_fakes import fake_field

    res = fake_field(tmp_path).query("red duck", view=0)
    # The fused verdict (the gap scorer and the labels' witness), carried in the result.
    assert res.score > res.threshold and res.scorer == "gap+labels"
    assert not res.ambiguous and res.reason == "one candidate" and res.track_id == 3
    assert np.allclose(res.retrieval_code, [0.0, 0.0, 1.0]) and not np.allclose(res.code, res.retrieval_code)
    assert res.mask.sum() > 20 and len(res.gaussians) == 300
    d = res.to_dict(mask="none")
    assert (d["threshold"], d["scorer"], d["reason"]) == (0.0, "gap+labels", "one candidate")
    alone = fake_field(tmp_path, config=QueryConfig(decision="scorer"))  # the paper's decision
    d = alone.query("red duck", view=0).to_dict(mask="none")
    assert (d["threshold"], d["scorer"], d["reason"], d["track_id"]) == (-0.3, "gap", "one candidate", 3)
    paper = fake_field(tmp_path, config=QueryConfig(retrieve_with="query")).query("red duck", view=0)
    assert paper.track_id == 3 and paper.mask.sum() == 0 and np.allclose(paper.retrieval_code, paper.code)
    kept = fake_field(tmp_path, config=QueryConfig(ask_one=True)).query("red duck", view=0)
    assert kept.ambiguous and kept.reason == "scorer" and kept.track_id is None and len(kept.gaussians) == 0
