"""Unit tests of the evaluation's metric functions and baseline scoring on hand-made arrays."""

from __future__ import annotations

import json

import numpy as np
import pytest

from saaf.arrays import box_iou, l2_normalise
from saaf.errors import SaafError
from saaf.eval import baselines as bl
from saaf.eval.metrics import accuracy, mask_iou, mean
from saaf.eval.protocol import closed_set, load_queries, view_mean
from saaf.scene.truth import dominant_id, majority_map, object_ids


def test_mask_iou_counts_overlap_over_union():
    a = np.zeros((4, 4), bool)
    b = np.zeros((4, 4), bool)
    a[:2] = True  # 8 px
    b[1:3] = True  # 8 px, 4 shared
    assert mask_iou(a, b) == pytest.approx(4 / 12)
    assert mask_iou(a, a) == 1.0
    assert mask_iou(a, ~a) == 0.0
    assert mask_iou(np.zeros((2, 2), bool), np.zeros((2, 2), bool)) == 1.0


def test_box_iou():
    a = np.array([[0, 0, 0], [2, 2, 2]], float)
    b = np.array([[1, 0, 0], [3, 2, 2]], float)  # half of a, volume 8 each, overlap 4
    assert box_iou(a, b) == pytest.approx(4 / 12)
    assert box_iou(a, a) == pytest.approx(1.0)
    assert box_iou(a, a + 5) == 0.0


def test_majority_map_sums_over_frames_and_drops_background():
    t1 = np.array([[1, 1, 2, 2], [1, 1, 3, 3]])
    g1 = np.array([[5, 5, 6, 0], [5, 7, 0, 0]])
    t2 = np.array([[2, 2, 2, 0]])
    g2 = np.array([[6, 6, 6, 9]])
    m = majority_map([(t1, g1), (t2, g2)], objects={5, 6, 7})
    assert m == {1: 5, 2: 6, 3: 0}


def test_majority_map_counts_background_pooled():
    # Track 1 lies on a table (id 0, no scene.json entry: 5 px) and a floor instance of kind background
    # (id 9: 2 px) with a small lemon (id 5: 4 px) on it: 7 of 11 px are background, so it is no lemon's.
    t = np.array([[1, 1, 1, 1, 1, 1], [1, 1, 1, 1, 1, 2]])
    g = np.array([[0, 0, 0, 0, 0, 9], [9, 5, 5, 5, 5, 5]])
    assert majority_map([(t, g)], objects={5}) == {1: 0, 2: 5}
    # The lemon (5 px) beats the table (3) and the floor (3) one by one, not the two together (6).
    g2 = np.array([[0, 0, 0, 9, 9, 9], [5, 5, 5, 5, 5, 5]])
    assert majority_map([(t, g2)], objects={5}) == {1: 0, 2: 5}
    assert dominant_id({0: 3, 9: 3, 5: 4}, {5}) == (0, 0.6)
    assert dominant_id({0: 2, 5: 5, 6: 3}, {5, 6}) == (5, 0.5)
    assert dominant_id({0: 5, 5: 5}, {5}) == (0, 0.5)  # a tie is background's
    assert dominant_id({}, {5}) == (0, 0.0)


def test_object_ids_leaves_background_kinds_out():
    from types import SimpleNamespace as NS

    scene = NS(instances=[NS(id=1, kind="object"), NS(id=4, kind="background"), NS(id=2, kind="object")])
    assert object_ids(scene) == {1, 2}


def test_mean_and_accuracy_ignore_nan():
    assert mean([1.0, float("nan"), 3.0]) == 2.0
    assert np.isnan(mean([]))
    assert accuracy([True, False, True], [True, True, True]) == pytest.approx(2 / 3)


def test_view_mean_averages_queries_per_view_then_views():
    per_query = {"a": {0: 1.0, 8: 0.0}, "b": {0: 0.5}}
    # view 0: mean(1, .5) = .75; view 8: 0; view 16: nothing visible -> left out
    assert view_mean(per_query, [0, 8, 16]) == pytest.approx(0.375)


def test_closed_set_gives_each_selected_pixel_to_best_query():
    scores = np.array([[[0.9, 0.2, 0.1]], [[0.5, 0.8, 0.1]]])  # [Q=2, H=1, W=3]
    opens = np.array([[[True, True, False]], [[True, True, False]]])
    closed = closed_set(scores, opens)
    assert closed[0].tolist() == [[True, False, False]]
    assert closed[1].tolist() == [[False, True, False]]
    # Synonyms (same ground-truth ids) share their pixels instead of splitting them.
    same = closed_set(scores, opens, groups=[0, 0])
    assert same[0].tolist() == same[1].tolist() == [[True, True, False]]


def test_relevancy_prefers_the_query_over_canonical_phrases():
    rng = np.random.default_rng(0)
    q = l2_normalise(rng.normal(size=8))
    canon = l2_normalise(rng.normal(size=(4, 8)))
    feats = np.stack([q, canon[0]])
    rel = bl.relevancy(feats, q, canon)
    assert rel[0] > 0.5 > rel[1]
    assert np.all((rel > 0) & (rel < 1))


def test_langsplat_mask_thresholds_the_normalised_smoothed_map():
    rel = np.zeros((40, 40))
    rel[10:20, 10:20] = 1.0
    m = bl.langsplat_mask(rel)
    assert m[15, 15] and not m[35, 35]
    assert 50 < m.sum() < 200


def test_instance_regions_label_pixels_by_nearest_prototype():
    protos = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    codes = np.array([[[2.0, 0.1, 0], [0.1, 3.0, 0], [0, 0, 1.0]]])  # [1, 3, 3]
    alpha = np.array([[1.0, 1.0, 1.0]])
    regions = bl.instance_regions(codes, alpha, protos, np.array([4, 7]), tau=0.5)
    assert regions.tolist() == [[4, 7, 0]]
    assert bl.instance_regions(codes, alpha * 0.1, protos, np.array([4, 7]), tau=0.5).max() == 0


def test_load_queries_from_any_path(tmp_path):
    f = tmp_path / "elsewhere" / "my_queries.json"
    f.parent.mkdir()
    f.write_text(
        json.dumps(
            [{"text": "green apple", "ids": [2], "ambiguous": False}, {"text": "apple", "ids": [1, 2]}]
        )
    )
    qs = load_queries(f)
    assert [(q.text, q.ids, q.ambiguous) for q in qs] == [
        ("green apple", [2], False),
        ("apple", [1, 2], True),
    ]
    f.write_text(json.dumps({"text": "x"}))
    with pytest.raises(SaafError, match="JSON list"):
        load_queries(f)
    f.write_text(json.dumps([{"ids": [1]}]))
    with pytest.raises(SaafError, match="entry 0"):
        load_queries(f)


def test_failures_name_the_background_track_that_caused_them():
    from saaf.eval.evaluate import _failures

    saaf = {
        "per_query_iou": {"lemon": 0.0, "red mug": 0.9, "bread": 0.01, "duck": float("nan")},
        "answers": [
            {"text": "lemon", "flagged": False, "track": 9},  # retrieved the table's track
            {"text": "red mug", "flagged": False, "track": 4},
            {"text": "bread", "flagged": True, "track": None},  # flagged ambiguous: no mask
        ],
    }
    rows = _failures(saaf, frozenset({9}), {9: 0, 4: 3})
    assert [(r["text"], r["background_track"], r["flagged"]) for r in rows] == [
        ("lemon", True, False),
        ("bread", False, True),
    ]
    # Without labels.json kinds, the ground-truth vote still names a track on no object as background.
    assert _failures(saaf, frozenset(), {9: 0})[0]["background_track"] is True


def test_latency_parts_are_timed_apart_and_total_is_their_sum(monkeypatch):
    """Each part of the latency is timed on its own and the total is text + compression + scoring
    (rendering apart): fakes that advance a fake clock by known costs give exactly those figures."""
    from types import SimpleNamespace as NS

    from saaf.eval import evaluate as ev

    clock = [0.0]

    def costs(ms, value):
        def fn(*args, **kwargs):
            clock[0] += ms / 1e3
            return value

        return fn

    monkeypatch.setattr(ev, "time", NS(perf_counter=lambda: clock[0]))
    codes = np.ones((2, 2, 3), np.float32)
    monkeypatch.setattr(
        ev.bl, "FieldRenderer", lambda run, name: NS(render=costs(50, (codes, codes[..., 0])))
    )
    space = NS(encode=costs(2, np.ones((1, 3))), ambiguity=costs(1, None), tau=0.5)
    lf = NS(
        encoder=NS(encode_texts=costs(3, np.ones((1, 4)))), space=space, decision=NS(decide=costs(0, None))
    )
    ls = NS(
        renderer=NS(render=costs(40, (codes, codes[..., 0]))),
        space=NS(decode=costs(7, np.ones((4, 4)))),
        canon=np.eye(4)[:2],
    )
    scene = NS(frames=[NS(camera=NS(width=2, height=2))])
    queries = [NS(text="red apple")]
    out = ev._latency(None, scene, 0, queries, [0], lf, ls, NS(latency_repeats=3, query=NS(field="field")))
    assert out["saaf"] == pytest.approx(
        {"text_encoding": 3.0, "compression": 2.0, "scoring": 1.0, "total": 6.0, "render": 50.0}
    )
    assert out["langsplat"] == pytest.approx(
        {"text_encoding": 3.0, "compression": 7.0, "scoring": 0.0, "total": 10.0, "render": 40.0}
    )
    assert out["ratio_langsplat_over_saaf"] == pytest.approx(10 / 6)
    assert out["ratio_without_text"] == pytest.approx(7 / 3)
