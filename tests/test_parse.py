"""The query grammar: wording variants of every kind parse alike, the parse round-trips through its JSON
schema, and the optional LLM parser's answers are validated against the same schema (a local stand-in
speaking OpenAI's chat protocol, no network)."""

from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from saaf.errors import SaafError
from saaf.query.parse import (
    PARSE_SCHEMA,
    LlmParser,
    LlmParserConfig,
    Parse,
    parse,
    parse_llm_answer,
    singular,
    validate_parse,
)


def _rels(p: Parse) -> list[tuple[str, str | None, bool]]:
    return [(r.name, r.anchor, r.negated) for r in p.relations]


@pytest.mark.parametrize(
    ("text", "head", "quantifier", "relations"),
    [
        ("the apple closest to the lemon", "apple", "one", [("near", "lemon", False)]),
        ("The apple that's next to the lemon.", "apple", "one", [("near", "lemon", False)]),
        ("apple which is nearest the Lemon!", "apple", "one", [("near", "lemon", False)]),
        ("the nearest apple to the lemon", "apple", "one", [("near", "lemon", False)]),
        ("an apple by the lemon", "apple", "one", [("near", "lemon", False)]),
        ("the mug beside the loaf of bread", "mug", "one", [("near", "loaf of bread", False)]),
        ("the apple farthest from the lemon", "apple", "one", [("far", "lemon", False)]),
        ("the mug on the shelf", "mug", "one", [("on", "shelf", False)]),
        ("a cup sitting on top of the counter", "cup", "one", [("on", "counter", False)]),
        ("the sponge in the sink", "sponge", "one", [("in", "sink", False)]),
        ("the mug left of the lemon", "mug", "one", [("left_of", "lemon", False)]),
        ("the mug to the right of the duck", "mug", "one", [("right_of", "duck", False)]),
        ("the mug in front of the lemon", "mug", "one", [("in_front_of", "lemon", False)]),
        ("the mug behind the loaf", "mug", "one", [("behind", "loaf", False)]),
        ("the leftmost mug", "mug", "one", [("leftmost", None, False)]),
        ("the mug on the far left", "mug", "one", [("leftmost", None, False)]),
        ("the left mug", "mug", "one", [("leftmost", None, False)]),
        ("the one on the right", None, "one", [("rightmost", None, False)]),
        ("the mug closest to me", "mug", "one", [("frontmost", None, False)]),
        ("the mug at the back", "mug", "one", [("backmost", None, False)]),
        ("the biggest apple", "apple", "one", [("biggest", None, False)]),
        ("the largest of the boxes", "box", "all", [("biggest", None, False)]),
        ("the smallest one", None, "one", [("smallest", None, False)]),
        ("the tallest bottle", "bottle", "one", [("tallest", None, False)]),
        ("all the mugs", "mug", "all", []),
        ("every apple", "apple", "all", []),
        ("both apples", "apple", "all", []),
        ("the knives", "knife", "all", []),
        ("how many mugs are there?", "mug", "count", []),
        ("How many mugs are on the shelf", "mug", "count", [("on", "shelf", False)]),
        ("count the apples", "apple", "count", []),
        ("the mugs that are not on the shelf", "mug", "all", [("on", "shelf", True)]),
        ("please show me the red mug that's on the table", "red mug", "one", [("on", "table", False)]),
        ("a small box", "small box", "one", []),
        ("the green apple", "green apple", "one", []),
        ("is there a banana here?", "banana", "one", []),
        ("a cup for hot drinks", "cup for hot drinks", "one", []),
        ("something a child plays with", None, "one", []),
        ("a bottle of the wine", "bottle of wine", "one", []),
        ("the bottles of wine", "bottle of wine", "all", []),
        ("the apple next to the red mug and on the table", "apple", "one",
         [("near", "red mug", False), ("on", "table", False)]),
    ],
)  # fmt: skip
def test_grammar_reads_each_kind_and_its_wordings(text, head, quantifier, relations):
    p = parse(text)
    assert (p.head, p.quantifier, _rels(p)) == (head, quantifier, relations)
    assert not p.negations and not p.other
    validate_parse(p.to_dict())
    assert Parse.from_dict(p.to_dict()) == p


@pytest.mark.parametrize(
    ("text", "head", "negations"),
    [
        ("the mug that isn't blue", "mug", ("blue",)),
        ("the mug that is not blue", "mug", ("blue",)),
        ("the mug, not the blue one", "mug", ("blue",)),
        ("not the red one", None, ("red",)),
        ("a mug other than the white one", "mug", ("white",)),
        ("the non-blue mug", "mug", ("blue",)),
    ],
)
def test_negated_attributes(text, head, negations):
    p = parse(text)
    assert (p.head, p.negations, p.relations) == (head, negations, ())


def test_other_plain_and_plural_flags():
    assert parse("the other mug").other and parse("the other one").head is None
    assert parse("the green apple").plain and not parse("the apples").plain
    assert parse("the apples").plain_plural and not parse("all the apples").plain_plural
    one_of = parse("one of the apples")  # a single one of several: asked about, never the set
    assert (one_of.head, one_of.quantifier, one_of.plain) == ("apple", "one", True)
    assert parse("the mug that is blue").head == "blue mug"
    assert singular("glass") == ("glass", False) and singular("boxes") == ("box", True)
    with pytest.raises(SaafError):
        parse("  ")


@pytest.mark.parametrize(
    ("obj", "problem"),
    [
        ({"head": "mug", "quantifier": "several", "relations": [], "negations": [], "other": False},
         "quantifier"),
        ({"head": "mug", "quantifier": "one", "relations": [{"name": "on"}], "negations": [], "other": False},
         "needs an anchor"),
        ({"head": "mug", "quantifier": "one", "relations": [{"name": "biggest", "anchor": "x"}],
          "negations": [], "other": False}, "takes no anchor"),
        ({"head": "mug", "quantifier": "one", "negations": [], "other": False,
          "relations": [{"name": "on", "anchor": "table", "kind": "view"}]}, "support relation"),
        ({"head": 3, "quantifier": "one", "relations": [], "negations": [], "other": False}, "head"),
        ({"head": "mug", "quantifier": "one", "relations": [], "negations": [], "other": False, "x": 1},
         "unknown field"),
        ({"head": "mug", "quantifier": "one", "relations": [], "negations": []}, "'other'"),
    ],
)  # fmt: skip
def test_schema_rejects_what_it_does_not_describe(obj, problem):
    with pytest.raises(ValueError, match=problem):
        validate_parse(obj)


def test_schema_agrees_with_jsonschema_where_installed():
    jsonschema = pytest.importorskip("jsonschema")
    for text in ("the apple closest to the lemon", "how many mugs are not on the shelf", "not the red one"):
        jsonschema.validate(parse(text).to_dict(), PARSE_SCHEMA)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"head": "mug", "quantifier": "several"}, PARSE_SCHEMA)


LLM_GOOD = {
    "head": "apple",
    "quantifier": "one",
    "relations": [{"kind": "proximity", "name": "near", "anchor": "lemon", "negated": False}],
    "negations": [],
    "other": False,
}


class StandIn(BaseHTTPRequestHandler):
    def log_message(self, *args) -> None:
        pass

    def do_POST(self) -> None:
        srv = self.server
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        srv.requests.append(body)
        content = srv.script[min(len(srv.requests) - 1, len(srv.script) - 1)]
        data = json.dumps(
            {
                "id": "x",
                "object": "chat.completion",
                "created": 0,
                "model": body["model"],
                "choices": [
                    {
                        "index": 0,
                        "finish_reason": "stop",
                        "message": {"role": "assistant", "content": content},
                    }
                ],
            }
        ).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)


@pytest.fixture
def server():
    srv = ThreadingHTTPServer(("127.0.0.1", 0), StandIn)
    srv.requests, srv.script = [], []
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    yield srv
    srv.shutdown()
    t.join()


def _parser(srv, retries: int = 1) -> LlmParser:
    url = f"http://127.0.0.1:{srv.server_address[1]}/v1"
    return LlmParser(LlmParserConfig(base_url=url, model="stand-in", retries=retries, timeout=5.0))


def test_llm_parser_answer_is_validated_and_retried(server):
    server.script = ["Sure: the apple is near the lemon", "```json\n" + json.dumps(LLM_GOOD) + "\n```"]
    p = _parser(server)("Which apple is closest to the lemon?")
    assert (p.head, _rels(p), p.parser) == ("apple", [("near", "lemon", False)], "llm")
    assert len(server.requests) == 2  # the prose answer was rejected and asked again
    sent = server.requests[0]
    assert sent["messages"][-1]["content"] == "Which apple is closest to the lemon?"
    assert sent["response_format"] == {"type": "json_object"} and sent["temperature"] == 0.0


def test_llm_parser_gives_up_with_one_error(server):
    bad = dict(LLM_GOOD, relations=[{"name": "on"}])
    server.script = [json.dumps(bad)]
    with pytest.raises(SaafError, match="needs an anchor"):
        _parser(server, retries=1)("the mug on")
    assert len(server.requests) == 2


def test_parse_llm_answer_rejects_non_json():
    with pytest.raises(ValueError, match="not JSON"):
        parse_llm_answer("apple", "apple")
    with pytest.raises(ValueError, match="empty"):
        parse_llm_answer("", "apple")
