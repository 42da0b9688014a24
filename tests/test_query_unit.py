"""Query logic on hand-made inputs: Gaussian selection and clustering, RLE, candidates, the dialogue."""

from __future__ import annotations

import numpy as np
import pytest

from saaf.errors import SaafError
from saaf.query import Dialogue, QueryConfig, clarification_question, mask_to_rle, rle_to_mask
from saaf.query.boxes import dominant_cluster, locate, robust_box
from saaf.query.field import Candidate
from test_query_fakes import CENTRES, fake_field, fake_gaussians


def test_rle_round_trip_and_layout():
    rng = np.random.default_rng(0)
    for first in (False, True):
        m = rng.random((7, 9)) > 0.6
        m[0, 0] = first
        rle = mask_to_rle(m)
        assert rle["size"] == [7, 9]
        assert sum(rle["counts"]) == 63
        assert (rle["counts"][0] == 0) == first
        np.testing.assert_array_equal(rle_to_mask(rle), m)


def test_dominant_cluster_keeps_heaviest_group():
    rng = np.random.default_rng(1)
    a = rng.normal(0, 0.01, (200, 3))
    b = rng.normal(0, 0.01, (50, 3)) + [1.0, 0, 0]
    pts = np.concatenate([a, b])
    keep = dominant_cluster(pts, np.ones(len(pts)), voxel=0.02)
    assert keep[:200].all() and not keep[200:].any()
    # Weight decides, not count: the small group made heavy wins.
    w = np.concatenate([np.ones(200), np.full(50, 10.0)])
    keep = dominant_cluster(pts, w, voxel=0.02)
    assert keep[200:].all() and not keep[:200].any()


def test_robust_box_ignores_a_few_outliers():
    rng = np.random.default_rng(2)
    pts = rng.uniform(-1, 1, (1000, 3))
    pts[:3] = 50.0
    box = robust_box(pts, np.ones(1000), trim=0.01)
    assert np.all(box[1] < 1.01) and np.all(box[0] > -1.01)
    assert np.all(box[1] > 0.9) and np.all(box[0] < -0.9)


def test_locate_finds_object_box_and_drops_strays():
    gs = fake_gaussians(seed=3)
    sel = locate(
        gs["means"].numpy(), gs["features"].numpy(), gs["opacities"].numpy(), np.eye(3)[0], 0.8, voxel=0.01
    )
    assert len(sel.indices) > 250 and sel.indices.max() < 300  # red-apple cloud only, strays dropped
    assert np.linalg.norm(sel.centroid - CENTRES[1]) < 0.005
    assert np.all(sel.box[1] - sel.box[0] < 0.07)


def test_query_specific_and_ambiguous(tmp_path):
    lf = fake_field(tmp_path)
    res = lf.query("the green apple")
    assert not res.ambiguous
    assert res.target.track_id == 2 and res.target.label == "green apple"
    assert np.linalg.norm(res.centroid - CENTRES[2]) < 0.01
    assert set(res.timings) >= {"encode", "compress", "score", "render", "locate"}
    amb = lf.query("apple")
    assert amb.ambiguous and amb.box is None and len(amb.gaussians) == 0
    # Candidates by label: both apples carry the label "apple" itself; the duck's labels are far off.
    assert {c.track_id for c in amb.candidates} == {1, 2}
    assert amb.scores[1] == pytest.approx(1.0, abs=1e-5) and amb.scores[2] == pytest.approx(1.0, abs=1e-5)
    # The paper's reading (codes pointing along q) finds the same two, at cos 1/sqrt(2) each.
    by_code = fake_field(tmp_path, config=QueryConfig(candidate_source="codes")).query("apple")
    assert {c.track_id for c in by_code.candidates} == {1, 2}
    assert by_code.scores[1] == pytest.approx(by_code.scores[2]) and by_code.scores[1] == pytest.approx(
        0.5**0.5, abs=1e-5
    )
    assert abs(amb.norm - 1.0) < 1e-5
    with pytest.raises(SaafError):
        lf.query("   ")
    with pytest.raises(SaafError):
        lf.query("duck", view=5)


def test_query_whose_candidates_are_all_surfaces_is_answered(tmp_path):
    """Surfaces are answered, never asked about: "apple" with both apple tracks marked background is answered
    with them; with only one marked, its copy of the object label "apple" is no candidate row, the only
    candidate is the object, and one candidate is answered, not asked about."""
    both = fake_field(tmp_path, background_tracks=(1, 2)).query("apple")
    assert not both.ambiguous and {c.track_id for c in both.candidates} == {1, 2}
    assert both.track_id == 1 and both.reason == "surfaces"
    # The answer is the union of the surfaces it names: the query's code lies between their prototypes
    # (cos 0.71 < tau 0.8 to each, as "wall" between four walls' prototypes) and alone selects nothing.
    assert len(both.retrieval_codes) == 2 and np.allclose(both.retrieval_code, [1.0, 0.0, 0.0], atol=1e-5)
    near = [np.linalg.norm(both.centroid - CENTRES[t]) for t in (1, 2)]
    assert both.box is not None and min(near) > 0.05 and max(near) < 0.15  # between the two, not one
    assert np.all(both.box[0] <= np.minimum(CENTRES[1], CENTRES[2]) + 1e-3)
    assert np.all(both.box[1] >= np.maximum(CENTRES[1], CENTRES[2]) - 1e-3)
    assert len(both.gaussians) >= 500  # both clouds of 300, the strays 0.5 m away dropped
    one = fake_field(tmp_path, background_tracks=(1,)).query("apple")
    assert not one.ambiguous and {c.track_id for c in one.candidates} == {2}
    assert one.track_id == 2 and one.reason == "one candidate" and one.score > one.threshold


def test_query_instance_closed_set(tmp_path):
    lf = fake_field(tmp_path)
    res = lf.query_instance(3)
    assert res.track_id == 3 and not res.ambiguous
    assert np.linalg.norm(res.centroid - CENTRES[3]) < 0.01
    with pytest.raises(SaafError):
        lf.query_instance(42)


def test_question_wording():
    two = [Candidate(1, "red apple", 0.9), Candidate(2, "green apple", 0.9)]
    assert clarification_question(two) == "I see a red apple and a green apple — which one?"
    three = two + [Candidate(3, "orange", 0.85)]
    q = clarification_question(three)
    assert "(3) an orange" in q and "3 candidates" in q


@pytest.mark.parametrize(
    "reply,expected",
    [("the green one", 2), ("green", 2), ("2", 2), ("1", 1), ("the first one", 1), ("red apple", 1),
     ("the crimson one", 1)],
)  # fmt: skip
def test_dialogue_reply_narrows_to_candidate(tmp_path, reply, expected):
    d = Dialogue(fake_field(tmp_path))
    first = d.say("apple")
    assert first.kind == "question" and "which one" in first.text
    assert d.pending is not None
    turn = d.say(reply)
    assert turn.kind == "answer", turn.text
    assert turn.result.track_id == expected
    assert np.linalg.norm(turn.result.centroid - CENTRES[expected]) < 0.01
    assert d.pending is None


def test_dialogue_out_of_range_number_asks_again_and_new_query_starts_over(tmp_path):
    d = Dialogue(fake_field(tmp_path))
    d.say("apple")
    again = d.say("7")
    assert again.kind == "question" and again.text.startswith("Sorry")
    new = d.say("yellow duck")  # names an object outside the candidates: a fresh specific query
    assert new.kind == "answer" and new.result.track_id == 3
    d.say("apple")
    assert d.say("cancel").kind == "none" and d.pending is None


def test_specific_query_answers_directly(tmp_path):
    d = Dialogue(fake_field(tmp_path))
    turn = d.say("red apple")
    assert turn.kind == "answer" and turn.result.track_id == 1 and d.pending is None
    assert turn.text == "Here is a red apple."
