"""The query model on test_spatial's hand-made room (four mugs, a lemon, a table and a shelf, two cameras
facing each other): relations resolved in 3D, plurals, counts, negation and absence, each answer following
from the construction; an answer computed from text alone (or with the anchor) picks another instance."""

from __future__ import annotations

import numpy as np
import pytest

from saaf.query.compose import QueryModel
from test_spatial import _field


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> QueryModel:
    return QueryModel(_field(tmp_path_factory.mktemp("compose")))


@pytest.mark.parametrize(
    ("text", "view", "expected"),
    [
        ("the mug next to the lemon", 0, 1),
        ("the mug closest to the lemon", 0, 1),
        ("the mug farthest from the lemon", 0, 4),
        ("the biggest mug", 0, 3),
        ("the smallest mug", 0, 2),
        ("the leftmost mug", 0, 1),  # view 0 looks along +y: left is -x
        ("the leftmost mug", 1, 4),  # view 1 looks along -y: left is +x
        ("the mug on the left", 1, 4),
        ("the mug on the table that isn't blue", 0, 1),
        ("the blue mug on the shelf", 0, 3),
        ("the mug on the shelf left of the green mug", 0, 3),
        ("the mug nearest to me", 0, 2),
    ],
)
def test_relations_pick_in_3d(model, text, view, expected):
    ans = model.answer(text, view=view)
    assert ans.kind == "answer", (text, ans.say)
    assert ans.track_ids == [expected], (text, ans.say)
    assert ans.instances[0].result.mask is not None


def test_relational_query_is_never_answered_with_its_anchor(model):
    ans = model.answer("the thing closest to the lemon", view=0)
    assert ans.kind == "answer" and ans.track_ids == [1]
    ans = model.answer("the lemon", view=0)
    assert ans.kind == "answer" and ans.track_ids == [5]
    assert "— the one closest to the lemon." in model.answer("the mug closest to the lemon").say
    assert model.answer("the biggest mug").say == "Here is a blue mug — the biggest one."


def test_plurals_and_counts_answer_every_instance_without_a_question(model):
    ans = model.answer("all the mugs", view=0)
    assert ans.kind == "set" and sorted(ans.track_ids) == [1, 2, 3, 4]
    assert ans.mask is not None and ans.mask.shape == (48, 64)
    assert np.array_equal(ans.mask, np.any([i.result.mask for i in ans.instances], axis=0))
    assert sorted(model.answer("both blue mugs").track_ids) == [2, 3]
    count = model.answer("how many mugs are there?")
    assert count.kind == "count" and count.count == 4
    assert model.answer("How many mugs are on the shelf").count == 2
    assert model.answer("how many mugs are not on the shelf").count == 2
    d = model.answer("every mug on the table", view=0).to_dict()
    assert d["kind"] == "set" and sorted(i["track_id"] for i in d["instances"]) == [1, 2]
    assert d["relation"] == "on" and d["anchor"] == "table" and d["head"] == "mug"


def test_on_or_in_the_heads_own_instance_is_a_description(model):
    # "in red" names the red mug itself: the text is a noun phrase, answered as the field answers it.
    ans = model.answer("the mug in red", view=0)
    assert ans.kind == "answer" and ans.track_ids == [1] and ans.relation is None


def test_unsatisfied_relation_is_said_not_guessed(model):
    ans = model.answer("the green mug on the table")
    assert ans.kind == "none" and ans.track_ids == []
    assert ans.say == "No green mug is on the table."


def test_several_satisfying_a_filter_are_asked_about(model):
    ans = model.answer("the mug on the shelf")
    assert ans.kind == "question" and ans.about == "head"
    assert sorted(c.track_id for c in ans.candidates) == [3, 4]


def test_negation_drops_what_the_attribute_names(model):
    ans = model.answer("the mug that is not blue")
    assert ans.kind == "question" and sorted(c.track_id for c in ans.candidates) == [1, 4]
    assert model.answer("the other mug", context=[1, 2, 3]).track_ids == [4]


def test_ambiguous_anchor_is_asked_about_when_it_changes_the_answer(model):
    ans = model.answer("the mug next to the blue mug", view=0)
    assert ans.kind == "question" and ans.about == "blue mug"
    assert sorted(c.track_id for c in ans.candidates) == [2, 3]
    # Fixing the anchor answers: next to the small blue mug on the table is the red mug.
    assert model.answer("the mug next to the blue mug", anchors={"blue mug": [2]}).track_ids == [1]
    assert model.answer("the mug next to the blue mug", anchors={"blue mug": [3]}).track_ids == [4]
    # An anchor whose every reading gives the same answer needs no question.
    ans = model.answer("the lemon next to a mug")
    assert ans.kind == "answer" and ans.track_ids == [5]


def test_absent_things_are_said_absent(model):
    ans = model.answer("a banana", view=0)
    assert ans.kind == "absent" and ans.say.startswith("I don't see a banana here.")
    d = ans.to_dict()
    assert d["absent"] is True and d["track_id"] is None and d["candidates"] == [] and not d["ambiguous"]
    assert "mask" not in d and len(d["nearest"]) == model.nearest
    assert model.answer("how many bananas are there").count == 0
    assert model.answer("the lemon").kind == "answer"


def test_plain_query_is_the_fields_answer(model):
    lf = model.field
    for text in ("red mug", "mug", "the shelf", "lemon"):
        ans = model.answer(text, view=0)
        res = lf.query(text, view=0)
        assert ans.result.track_id == res.track_id and ans.result.ambiguous == res.ambiguous
        assert ans.kind == ("question" if res.ambiguous else "answer")
        if res.mask is not None and ans.kind == "answer":
            assert np.array_equal(ans.instances[0].result.mask, res.mask)


def test_dialogue_answers_through_the_model(model):
    from saaf.query import Dialogue

    d = Dialogue(model.field, view=0, model=model)
    turn = d.say("all the mugs")
    assert turn.kind == "answer" and turn.answer.kind == "set"
    assert sorted(c.track_id for c in turn.candidates) == [1, 2, 3, 4]
    assert turn.result.track_id is None and turn.result.mask.any() and turn.result.box is not None
    turn = d.say("a banana")
    assert turn.kind == "none" and turn.answer.kind == "absent" and turn.result is None
    # A question about the anchor, answered by the reply, then the query is answered with that anchor.
    turn = d.say("the mug next to the blue mug")
    assert turn.kind == "question" and turn.answer.about == "blue mug"
    turn = d.say("the second one")
    assert turn.kind == "answer" and turn.result.track_id == 4
    assert d.say("the other one").kind == "question"  # three mugs besides the green one
    # "not the red one" narrows a pending question about the mugs.
    assert d.say("the mug on the table").kind == "question"
    turn = d.say("not the red one")
    assert turn.kind == "answer" and turn.result.track_id == 2
    turn = d.say("the other mug on the table")
    assert turn.kind == "answer" and turn.result.track_id == 1


def test_json_api_shows_the_parse_and_the_answer(model):
    from fastapi.testclient import TestClient

    from saaf.app.server import create_app

    client = TestClient(create_app(model.field))
    body = client.post("/query", json={"text": "every mug on the shelf", "view": 0}).json()
    assert body["kind"] == "answer" and body["answer_kind"] == "set" and body["session_id"] is None
    assert (body["head"], body["relation"], body["anchor"]) == ("mug", "on", "shelf")
    assert sorted(i["track_id"] for i in body["instances"]) == [3, 4] and body["mask"] is not None
    body = client.post("/query", json={"text": "a banana"}).json()
    assert body["answer_kind"] == "absent" and body["absent"] is True
    assert body["track_id"] is None and body["question"] is None and body["session_id"] is None
    body = client.post("/query", json={"text": "the mug next to the blue mug", "view": 0}).json()
    assert body["kind"] == "question" and body["about"] == "blue mug" and body["session_id"]
    reply = client.post("/clarify", json={"session_id": body["session_id"], "reply": "1"}).json()
    assert reply["kind"] == "answer" and reply["track_id"] == 1


def test_queries_file_kinds_are_validated(tmp_path):
    from saaf.errors import SaafError
    from saaf.eval.kinds import has_kinds, load_kind_queries
    from saaf.io import write_json

    good = [
        {"text": "green apple", "ids": [2], "ambiguous": False},
        {"text": "all the apples", "ids": [1, 2], "ambiguous": False, "kind": "plural"},
        {"text": "how many apples are there", "ids": [1, 2], "kind": "count", "count": 2},
        {"text": "the apple closest to the lemon", "ids": [1], "kind": "relational", "anchor_ids": [5]},
        {"text": "a banana", "ids": [], "kind": "absent"},
    ]
    write_json(tmp_path / "q.json", good)
    qs = load_kind_queries(tmp_path / "q.json")
    assert has_kinds(qs) and [q.kind for q in qs] == ["plain", "plural", "count", "relational", "absent"]
    assert qs[1].ambiguous is False and qs[2].count == 2 and qs[3].anchor_ids == [5]
    for bad, problem in [
        ({"text": "x", "ids": [1], "kind": "sideways"}, "not one of"),
        ({"text": "x", "ids": [1, 2], "kind": "count"}, "needs 'count'"),
        ({"text": "x", "ids": [1], "kind": "absent"}, "no ids"),
        ({"text": "x", "ids": [1, 2], "kind": "relational"}, "one instance"),
    ]:
        write_json(tmp_path / "bad.json", [bad])
        with pytest.raises(SaafError, match=problem):
            load_kind_queries(tmp_path / "bad.json")


def test_query_config_chooses_the_llm_parser(model, monkeypatch):
    from dataclasses import replace

    from saaf.query.parse import LlmParser

    monkeypatch.setenv("OPENAI_BASE_URL", "http://127.0.0.1:9/v1")  # built, never asked here
    lf = model.field.with_config(replace(model.field.config, parser="llm"))
    assert isinstance(QueryModel(lf).parser, LlmParser)
    assert QueryModel(model.field).parser is not None and not isinstance(model.parser, LlmParser)


def test_lexical_witness_relates_query_nouns_to_the_labels_in_wordnet():
    from saaf.calibration.absence import LexicalWitness

    w = LexicalWitness(
        [("a shiny red apple", "specific"), ("apple", "category"), ("fruit", "supercategory"),
         ("round fruit", "attribute"), ("rubber duck", "specific"), ("toy", "supercategory"),
         ("blue ceramic coffee mug", "specific"), ("container", "attribute")]
    )  # fmt: skip
    # Equal, more general ("fruit", "container", "toy"), more specific than a kind ("granny smith").
    for text in ("the crimson apple", "fruit", "a container", "the little toy for the bath", "granny smith"):
        assert w.related(text) is True, text
    # Close relatives of what is there: a banana is a fruit and a teddy bear a toy, but neither a kind here;
    # a compound is read whole (the "wine" of a wine bottle is no colour of the labels).
    for text in ("a banana", "a pineapple", "a teddy bear", "a wine bottle", "a toothbrush"):
        assert w.related(text) is False, text
    # A generic head or a word WordNet lacks is no evidence.
    for text in ("something to drink from", "the one on the left", "a zorblax"):
        assert w.related(text) is None, text
    assert LexicalWitness([]).related("a banana") is None


def test_absent_on_lexical_evidence_only_under_its_cut(tmp_path):
    from test_spatial import _field

    field = _field(tmp_path)
    # The text cut pinned below every score: only the lexical witness can make a phrase absent.
    lexical = QueryModel(field, absence=float("-inf"), lexical_absence=1.0)
    assert lexical.answer("a teddy bear").kind == "absent"
    assert lexical.answer("how many teddy bears are there").count == 0
    for text in ("the lemon", "a fruit", "the mug next to the lemon", "something to drink from"):
        assert lexical.answer(text, view=0).kind != "absent", text
    assert (
        QueryModel(field, absence=float("-inf"), lexical_absence=-1.0).answer("a teddy bear").kind != "absent"
    )
    # Calibrated: the lexical cut is never below the text cut.
    calibrated = QueryModel(field)
    assert calibrated.lexical_absence >= calibrated.absence


def test_lexical_witness_without_wordnet_gives_no_evidence(monkeypatch):
    from saaf.calibration import absence

    caches = (absence._synsets, absence._ancestors, absence._label_senses)
    for c in caches:
        c.cache_clear()
    monkeypatch.setattr(absence, "_wordnet", lambda: None)
    try:
        w = absence.LexicalWitness([("apple", "category"), ("fruit", "supercategory")])
        assert w.related("a banana") is None and w.related("apple") is None
    finally:
        for c in caches:
            c.cache_clear()
