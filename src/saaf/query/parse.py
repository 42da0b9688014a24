"""What a query asks for, before any phrase is looked up: a head phrase, a quantifier, relations to anchor
phrases, and negated attributes ("the mug that isn't blue", "all the apples", "how many mugs are on the
shelf", "the apple closest to the lemon").

The default parser is a small hand-written grammar over the phrases people use with a robot; it needs no
network and no model. A generic parser library (Lark, pyparsing) was not taken: the language is a few
dozen fixed cue phrases around free noun phrases, which a longest-match scan over tokens covers in fewer
lines than a grammar with a catch-all noun-phrase rule, and it keeps saaf's dependencies as they are.
Plural nouns are made singular with WordNet (the offline labeller's corpus, saaf.labels.wordnet); without
WordNet files a suffix rule does it.

An optional LLM parser (:class:`LlmParser`) asks an OpenAI-compatible chat endpoint, the same client as the
VLM labeller's, for the same parse; its answer is validated against :data:`PARSE_SCHEMA`, as the grammar's
own parses are (``Parse.from_dict``), so every reader sees one shape.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

from saaf.errors import SaafError

QUANTIFIERS = ("one", "all", "count")
# Relation name -> kind. Binary relations take an anchor phrase, the others compare the head's instances.
RELATIONS: dict[str, str] = {
    "near": "proximity",
    "far": "proximity",
    "on": "support",
    "in": "support",
    "left_of": "view",
    "right_of": "view",
    "in_front_of": "view",
    "behind": "view",
    "leftmost": "view",
    "rightmost": "view",
    "frontmost": "view",
    "backmost": "view",
    "biggest": "superlative",
    "smallest": "superlative",
    "tallest": "superlative",
    "shortest": "superlative",
    "highest": "superlative",
    "lowest": "superlative",
}
BINARY = frozenset({"near", "far", "on", "in", "left_of", "right_of", "in_front_of", "behind"})
# How the answer names the relation that picked it: "the one closest to the lemon".
PHRASES = {
    "near": "closest to",
    "far": "farthest from",
    "on": "on",
    "in": "in",
    "left_of": "left of",
    "right_of": "right of",
    "in_front_of": "in front of",
    "behind": "behind",
    "leftmost": "leftmost",
    "rightmost": "rightmost",
    "frontmost": "nearest to the camera",
    "backmost": "farthest from the camera",
    "biggest": "biggest",
    "smallest": "smallest",
    "tallest": "tallest",
    "shortest": "shortest",
    "highest": "highest",
    "lowest": "lowest",
}

PARSE_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "saaf query parse",
    "type": "object",
    "required": ["head", "quantifier", "relations", "negations", "other"],
    "additionalProperties": False,
    "properties": {
        "text": {"type": "string"},
        "parser": {"type": "string"},
        "head": {"type": ["string", "null"], "description": "what is wanted, singular; null: any object"},
        "quantifier": {"enum": list(QUANTIFIERS)},
        "plural": {"type": "boolean"},
        "relations": {
            "type": "array",
            "items": {
                "type": "object",
                "required": ["name"],
                "additionalProperties": False,
                "properties": {
                    "kind": {"enum": sorted(set(RELATIONS.values()))},
                    "name": {"enum": list(RELATIONS)},
                    "anchor": {"type": ["string", "null"]},
                    "negated": {"type": "boolean"},
                },
            },
        },
        "negations": {"type": "array", "items": {"type": "string"}},
        "other": {"type": "boolean", "description": "'the other one': not the instance last answered"},
        "quantified": {"type": "boolean", "description": "the quantifier was said, not read off a plural"},
    },
}


@dataclass(frozen=True)
class Relation:
    """One relation of the head to an ``anchor`` phrase (binary: near, on, left_of...) or among the head's
    own instances (anchor None: leftmost, biggest...); ``negated``: "not on the shelf"."""

    name: str
    anchor: str | None = None
    negated: bool = False

    @property
    def kind(self) -> str:
        return RELATIONS[self.name]

    def describe(self) -> str:
        """ "closest to the lemon", "not on the shelf", "biggest"."""
        words = PHRASES[self.name] + (f" the {self.anchor}" if self.anchor else "")
        return ("not " if self.negated else "") + words

    def the_one(self) -> str:
        """How an answer names it: "the one closest to the lemon", "the leftmost one", "the one not on the
        shelf"."""
        if self.name in BINARY or self.negated or " " in PHRASES[self.name]:
            return f"the one {self.describe()}"
        return f"the {self.describe()} one"

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "name": self.name, "anchor": self.anchor, "negated": self.negated}


@dataclass(frozen=True)
class Parse:
    """A parsed query. ``head``: the wanted thing, its noun singular ("red mug"; None: any object, as in
    "the one on the left"); ``quantifier``: "one", "all" (plurals, every, both) or "count" (how many);
    ``negations``: attribute phrases the answer must not have ("blue"); ``other``: "the other one"."""

    text: str
    head: str | None
    quantifier: str = "one"
    relations: tuple[Relation, ...] = ()
    negations: tuple[str, ...] = ()
    other: bool = False
    plural: bool = False
    parser: str = "grammar"
    quantified: bool = False  # the quantifier was said ("all", "both", "how many"), not read off a plural

    @property
    def anchors(self) -> list[str]:
        return [r.anchor for r in self.relations if r.anchor]

    @property
    def plain(self) -> bool:
        """A noun phrase alone: answered as the language field answers it."""
        return self.quantifier == "one" and not (self.relations or self.negations or self.other)

    @property
    def plain_plural(self) -> bool:
        """A plural noun phrase alone ("the apples"): a set when the field finds it ambiguous, else the
        field's answer (a plural form is no proof of several: "scissors", "the walls of the room")."""
        return (
            self.quantifier == "all"
            and not self.quantified
            and not (self.relations or self.negations or self.other)
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "text": self.text,
            "parser": self.parser,
            "head": self.head,
            "quantifier": self.quantifier,
            "plural": self.plural,
            "relations": [r.to_dict() for r in self.relations],
            "negations": list(self.negations),
            "other": self.other,
            "quantified": self.quantified,
        }

    @classmethod
    def from_dict(cls, obj: Any, text: str = "", parser: str = "grammar") -> Parse:
        """The parse an object conforming to :data:`PARSE_SCHEMA` describes; ValueError naming the first
        field that does not."""
        validate_parse(obj)
        head = obj["head"]
        head = head.strip().lower() or None if isinstance(head, str) else None
        rels = tuple(
            Relation(
                r["name"],
                (r.get("anchor") or "").strip().lower() or None,
                bool(r.get("negated", False)),
            )
            for r in obj["relations"]
        )
        return cls(
            text=str(obj.get("text", text)),
            head=head,
            quantifier=obj["quantifier"],
            relations=rels,
            negations=tuple(n.strip().lower() for n in obj["negations"] if n.strip()),
            other=bool(obj["other"]),
            plural=bool(obj.get("plural", obj["quantifier"] != "one")),
            parser=str(obj.get("parser", parser)),
            quantified=bool(obj.get("quantified", obj["quantifier"] != "one")),
        )


def validate_parse(obj: Any) -> None:
    """Check ``obj`` against :data:`PARSE_SCHEMA` (the subset of JSON Schema it uses; jsonschema is no
    dependency of saaf). Raises ValueError naming the first offending field."""
    _check(obj, PARSE_SCHEMA, "parse")
    for k, r in enumerate(obj["relations"]):
        name = r["name"]
        if "kind" in r and r["kind"] != RELATIONS[name]:
            kind = RELATIONS[name]
            raise ValueError(f"relations[{k}].kind is {r['kind']!r}; {name!r} is a {kind} relation")
        if name in BINARY and not r.get("anchor"):
            raise ValueError(f"relations[{k}]: {name!r} needs an anchor")
        if name not in BINARY and r.get("anchor"):
            raise ValueError(f"relations[{k}]: {name!r} takes no anchor")


_TYPES = {"string": str, "boolean": bool, "array": list, "object": dict, "null": type(None)}


def _check(value: Any, schema: dict[str, Any], where: str) -> None:
    if "enum" in schema and value not in schema["enum"]:
        raise ValueError(f"{where} is {value!r}, not one of {', '.join(map(str, schema['enum']))}")
    if "type" in schema:
        types = schema["type"] if isinstance(schema["type"], list) else [schema["type"]]
        if not any(isinstance(value, _TYPES[t]) for t in types):
            raise ValueError(f"{where} must be {' or '.join(types)}, got {type(value).__name__}")
    if isinstance(value, dict):
        props = schema.get("properties", {})
        for key in schema.get("required", []):
            if key not in value:
                raise ValueError(f"{where} has no {key!r}")
        if schema.get("additionalProperties") is False:
            extra = sorted(set(value) - set(props))
            if extra:
                raise ValueError(f"{where} has unknown field {extra[0]!r}")
        for key, sub in props.items():
            if key in value:
                _check(value[key], sub, f"{where}.{key}")
    if isinstance(value, list) and "items" in schema:
        for k, item in enumerate(value):
            _check(item, schema["items"], f"{where}[{k}]")


# ---- the grammar ------------------------------------------------------------------------------------
_CONTRACTIONS = {
    "isn't": "is not",
    "aren't": "are not",
    "doesn't": "does not",
    "don't": "do not",
    "that's": "that is",
    "which's": "which is",
    "what's": "what is",
    "where's": "where is",
    "it's": "it is",
    "there's": "there is",
    "here's": "here is",
    "i'd": "i would",
    "wasn't": "was not",
}
# Said before what is wanted and carrying nothing ("please show me the red mug").
_LEADING = [
    "please", "can you", "could you", "would you", "will you", "show me", "show", "find me", "find",
    "give me", "get me", "get", "grab", "pick up", "take", "fetch", "bring me", "bring", "point to",
    "point at", "highlight", "select", "locate", "where is", "where are", "which is", "what is",
    "i want", "i need", "i would like", "i mean", "i meant", "look for", "is there", "are there",
    "do you see", "can you see", "segment", "hand me", "pass me",
]  # fmt: skip
# Said after it and carrying nothing ("how many mugs are there", "a banana in the scene").
_TRAILING = [
    "are there", "is there", "there are", "there is", "do you see", "can you see", "you see", "in total",
    "in the scene", "in this scene", "in the picture", "in the image", "in view", "here", "please",
    "altogether", "for me", "at all",
]  # fmt: skip
_COUNT = ["how many", "count the", "count", "number of", "the number of"]
# "One of the apples": a single one of several, a question when they are alike, never the set.
_ONE_OF = ["one of the", "one of", "any one of the", "either of the", "either", "any of the"]
_ALL = ["all of the", "all the", "all", "every", "each of the", "each", "both of the", "both the", "both"]
_ARTICLES = {
    "the", "a", "an", "any", "some", "this", "that", "these", "those", "my", "which", "what", "two",
    "three", "four", "five", "several",
}  # fmt: skip
_GENERIC = {
    "one", "ones", "thing", "things", "object", "objects", "item", "items", "stuff", "something", "anything",
    "everything",
}  # fmt: skip
_CONNECT = [
    "that is", "which is", "that are", "which are", "who is", "that", "which", "is", "are", "sitting",
    "standing", "lying", "placed", "located", "resting", "kept", "put", "and",
]  # fmt: skip
_NEGATE = ["but not", "other than", "except for", "except", "apart from", "not", "non", "no"]
_SELF = {"me", "you", "us", "camera", "robot", "viewer", "myself"}
# Binary cues: an anchor phrase follows. Longest first at each position.
_BINARY_CUES: list[tuple[str, str]] = [
    ("to the left of", "left_of"), ("on the left of", "left_of"), ("on the left side of", "left_of"),
    ("left of", "left_of"), ("to the right of", "right_of"), ("on the right of", "right_of"),
    ("on the right side of", "right_of"), ("right of", "right_of"), ("in front of", "in_front_of"),
    ("in the front of", "in_front_of"), ("in back of", "behind"), ("behind", "behind"),
    ("at the back of", "behind"), ("in the back of", "behind"),
    ("next to", "near"), ("closest to", "near"), ("nearest to", "near"), ("nearest", "near"),
    ("closest", "near"), ("near to", "near"), ("near", "near"), ("close to", "near"), ("by", "near"),
    ("beside", "near"), ("alongside", "near"), ("adjacent to", "near"), ("touching", "near"),
    ("farthest from", "far"), ("furthest from", "far"), ("farthest away from", "far"),
    ("furthest away from", "far"), ("far from", "far"), ("away from", "far"), ("besides", "near"),
    ("on top of", "on"), ("on", "on"), ("atop", "on"),
    ("upon", "on"), ("inside of", "in"), ("inside", "in"), ("within", "in"), ("into", "in"), ("in", "in"),
]  # fmt: skip
# Unary cues: a comparison among the head's instances.
_UNARY_CUES: list[tuple[str, str]] = [
    ("on the far left", "leftmost"), ("on the left", "leftmost"), ("to the left", "leftmost"),
    ("furthest left", "leftmost"), ("farthest left", "leftmost"), ("left most", "leftmost"),
    ("leftmost", "leftmost"), ("left", "leftmost"), ("on the far right", "rightmost"),
    ("on the right", "rightmost"), ("to the right", "rightmost"), ("furthest right", "rightmost"),
    ("farthest right", "rightmost"), ("right most", "rightmost"), ("rightmost", "rightmost"),
    ("right", "rightmost"), ("in the front", "frontmost"), ("at the front", "frontmost"),
    ("in front", "frontmost"), ("frontmost", "frontmost"), ("front", "frontmost"),
    ("nearest", "frontmost"), ("closest", "frontmost"), ("in the back", "backmost"),
    ("at the back", "backmost"), ("backmost", "backmost"), ("back", "backmost"),
    ("farthest away", "backmost"), ("furthest away", "backmost"), ("farthest", "backmost"),
    ("furthest", "backmost"), ("biggest", "biggest"), ("largest", "biggest"), ("bigger", "biggest"),
    ("larger", "biggest"), ("big", "biggest"), ("large", "biggest"), ("smallest", "smallest"),
    ("smaller", "smallest"), ("tiniest", "smallest"), ("littlest", "smallest"), ("small", "smallest"),
    ("tallest", "tallest"), ("taller", "tallest"), ("tall", "tallest"), ("shortest", "shortest"),
    ("shorter", "shortest"), ("highest", "highest"), ("topmost", "highest"), ("lowest", "lowest"),
    ("bottommost", "lowest"),
]  # fmt: skip
# Unary cues that become binary when "to"/"from" + a phrase follows later ("the nearest mug to the lemon").
_OPEN_PROXIMITY = {"frontmost": "near", "backmost": "far"}
# Size words before a noun describe it ("a small box") rather than compare several.
_WEAK_UNARY = {"big", "large", "small", "tall"}


def _phrases(items: list[str] | list[tuple[str, str]]) -> list[tuple[tuple[str, ...], str]]:
    """A cue table: (words, value) pairs, longest first (a bare string is its own value)."""
    pairs = [(i, i) if isinstance(i, str) else i for i in items]
    return sorted(((tuple(p.split()), v) for p, v in pairs), key=lambda pv: -len(pv[0]))


_P_LEADING = _phrases(_LEADING)
_P_TRAILING = _phrases(_TRAILING)
_P_COUNT = _phrases(_COUNT)
_P_ONE_OF = _phrases(_ONE_OF)
_P_ALL = _phrases(_ALL)
_P_CONNECT = _phrases(_CONNECT)
_P_NEGATE = _phrases(_NEGATE)
_P_BINARY = _phrases(_BINARY_CUES)
_P_UNARY = _phrases(_UNARY_CUES)


def _match(toks: list[str], i: int, table: list[tuple[tuple[str, ...], Any]]) -> tuple[int, Any] | None:
    """(length, value) of the longest phrase of ``table`` at ``toks[i:]``."""
    for words, value in table:
        if tuple(toks[i : i + len(words)]) == words:
            return len(words), value
    return None


def tokens(text: str) -> list[str]:
    """Lower-case words with contractions spelt out and punctuation dropped ("that's" -> "that is")."""
    low = text.lower().replace("\u2019", "'")
    low = re.sub(r"[a-z]+'[a-z]+", lambda m: _CONTRACTIONS.get(m.group(0), m.group(0).replace("'", "")), low)
    low = low.replace("-", " ")
    return re.findall(r"[a-z0-9]+", low)


@lru_cache(maxsize=1)
def _wordnet() -> Any:
    import warnings

    try:
        from saaf.labels.wordnet import wordnet

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # nltk: "multilingual functions not available"
            return wordnet()
    except (SaafError, LookupError, OSError):
        return None


@lru_cache(maxsize=4096)
def singular(word: str) -> tuple[str, bool]:
    """(singular form, was it plural) of a noun: WordNet's morphology when its files are there ("knives"
    -> "knife", "glass" stays), else the English suffix rules."""
    wn = _wordnet()
    if wn is not None:
        forms = [f for f in wn._morphy(word, "n") if f != word]
        if forms:
            return min(forms, key=len), True
        if wn.synsets(word, "n"):
            return word, False
    for suffix, repl in (("ies", "y"), ("ves", "f"), ("ches", "ch"), ("shes", "sh"), ("xes", "x"), ("s", "")):
        if word.endswith(suffix) and len(word) > len(suffix) + 2 and not word.endswith("ss"):
            return word[: -len(suffix)] + repl, True
    return word, False


# Words after a phrase's head noun ("bottles of wine", "a cup for hot drinks").
_POST = {"of", "for", "with", "from", "to", "at", "made", "full", "that", "which", "you", "i"}


_NO_CUT = _ARTICLES | _POST | {"in", "on", "by", "near", "and", "or"}


def _singular_phrase(words: list[str]) -> tuple[list[str], bool]:
    """The phrase with its head noun singular: the word before the first of _POST ("bottles of wine",
    "a cup for hot drinks"), else the last."""
    if not words:
        return words, False
    k = next((j - 1 for j, w in enumerate(words) if j > 0 and w in _POST), len(words) - 1)
    if k < 0:
        return words, False
    one, plural = singular(words[k])
    return [*words[:k], one, *words[k + 1 :]], plural


def _strip_phrase(words: list[str]) -> list[str]:
    """Articles and generic nouns off a phrase ("the red one" -> "red")."""
    words = [w for w in words if w not in _ARTICLES]
    while words and words[-1] in _GENERIC:
        words = words[:-1]
    words = [w for w in words if w not in _GENERIC or len(words) == 1]
    while len(words) > 1 and words[0] == "of":  # "the largest of the boxes"
        words = words[1:]
    return words


def parse(text: str) -> Parse:
    """The grammar's parse of ``text`` (see the module docstring; every kind in docs/QUERIES.md)."""
    if not isinstance(text, str) or not text.strip():
        raise SaafError("query", "empty query text")
    toks = tokens(text)
    quantifier, quantified = "one", False
    # Leading commands and the quantifier, in any order ("please count all the mugs").
    changed = True
    while changed and toks:
        changed = False
        for table, q in ((_P_COUNT, "count"), (_P_ONE_OF, "one"), (_P_ALL, "all"), (_P_LEADING, "")):
            m = _match(toks, 0, table)
            if m and len(toks) > m[0]:
                toks = toks[m[0] :]
                if q == "count" or (q in ("all", "one") and quantifier == "one" and not quantified):
                    quantifier, quantified = q, True
                changed = True
                break
    changed = True
    while changed and toks:
        changed = False
        for words, _ in _P_TRAILING:
            if len(toks) > len(words) and tuple(toks[-len(words) :]) == words:
                toks = toks[: -len(words)]
                changed = True
                break
    head: list[str] = []  # the noun phrase said before any clause
    after: list[str] = []  # attributes said in a clause ("the mug that is blue")
    relations: list[Relation] = []
    negations: list[str] = []
    other = False
    open_prox: int | None = None  # index in relations of a "nearest" that a later "to X" anchors
    i, in_clause, negate = 0, False, False
    while i < len(toks):
        w = toks[i]
        m = _match(toks, i, _P_NEGATE)
        if m and (m[1] != "no" or i > 0) and i + m[0] < len(toks):
            i += m[0]
            if m[1] == "non":  # "the non-blue mug": one word denied
                negations.append(toks[i])
                i += 1
                continue
            negate, in_clause = True, True
            continue
        if w == "other" and not in_clause:
            other, i = True, i + 1
            continue
        if open_prox is not None and w in ("to", "from") and i + 1 < len(toks):
            anchor, i = _phrase_at(toks, i + 1, singular_noun=True)
            r = relations[open_prox]
            relations[open_prox] = Relation(_OPEN_PROXIMITY[r.name], anchor, r.negated) if anchor else r
            open_prox = None
            continue
        b = _match(toks, i, _P_BINARY)
        u = _match(toks, i, _P_UNARY)
        if b and (not u or b[0] >= u[0]) and _anchor_follows(toks, i, b[0]):
            anchor, j = _phrase_at(toks, i + b[0], singular_noun=True)
            if anchor:
                relations.append(Relation(b[1], anchor, negate))
                negate, in_clause, i = False, True, j
                continue
        if u and not _adjective_here(toks, i, u[0]):
            relations.append(Relation(u[1], None, negate))
            if u[1] in _OPEN_PROXIMITY and w in ("nearest", "closest", "farthest", "furthest"):
                open_prox = len(relations) - 1
            negate, i = False, i + u[0]
            continue
        m = _match(toks, i, _P_CONNECT)
        if m and (head or in_clause):
            in_clause, i = True, i + m[0]
            continue
        if negate:
            phrase, i = _phrase_at(toks, i)
            if phrase:
                negations.append(phrase)
            negate = False
            continue
        (after if in_clause else head).append(w)
        i += 1
    # An article after the first word starts a clause of its own ("something a child plays with").
    cut = next(
        (j for j in range(1, len(head)) if head[j] in ("a", "an", "the") and head[j - 1] not in _NO_CUT), None
    )
    head = head if cut is None else head[:cut]
    words, plural = _singular_phrase(_strip_phrase(head))
    words = [*_strip_phrase(after), *words]
    if quantifier == "one" and plural and not quantified:
        quantifier = "all"
    return Parse(
        text=text.strip(),
        head=" ".join(words) or None,
        quantifier=quantifier,
        relations=tuple(_self_relation(r) for r in relations),
        negations=tuple(negations),
        other=other,
        plural=plural or quantifier != "one",
        quantified=quantified,
    )


def _anchor_follows(toks: list[str], i: int, n: int) -> bool:
    """Whether a binary cue of ``n`` words at ``i`` has its anchor after it: some word follows, and a bare
    "nearest" / "closest" is followed by an article ("nearest the lemon"; "the nearest mug to the lemon"
    is the unary cue whose anchor comes later)."""
    if i + n >= len(toks):
        return False
    if n == 1 and toks[i] in ("nearest", "closest"):
        return toks[i + 1] in _ARTICLES
    return True


def _adjective_here(toks: list[str], i: int, n: int) -> bool:
    """ "big", "large", "small", "tall" before a noun describe it ("a small box"); alone ("the small
    one") or as comparatives and superlatives they compare the head's instances. "left", "right",
    "front", "back" compare in either place ("the left mug")."""
    return toks[i] in _WEAK_UNARY and i + n < len(toks) and toks[i + n] not in _GENERIC


def _self_relation(r: Relation) -> Relation:
    """ "closest to me / the camera" is the frontmost, "farthest from me" the backmost."""
    if r.anchor is not None and set(r.anchor.split()) <= _SELF:
        name = {"near": "frontmost", "far": "backmost", "in_front_of": "frontmost", "behind": "backmost"}
        if r.name in name:
            return Relation(name[r.name], None, r.negated)
    return r


def _stop(toks: list[str], j: int) -> bool:
    """Whether a phrase ends before ``toks[j]``: a connective, a negation or another relation."""
    if toks[j] in ("and", "that", "which", "but", "who", "is", "are", "not", "except", "or"):
        return True
    return _match(toks, j, _P_BINARY) is not None or _match(toks, j, _P_UNARY) is not None


def _phrase_at(toks: list[str], i: int, singular_noun: bool = False) -> tuple[str | None, int]:
    """The phrase at ``toks[i:]`` up to a connective or the next relation, without articles ("the red
    one" -> "red"; an anchor's noun made singular), and the index after it."""
    j = i + 1
    while j < len(toks) and not _stop(toks, j):
        j += 1
    words = _strip_phrase(toks[i:j])
    if singular_noun:
        words, _ = _singular_phrase(words)
    return (" ".join(words) or None), j


# ---- the optional LLM parser ------------------------------------------------------------------------
LLM_PROMPT = (
    "You parse a person's request to a robot about objects in a scene into JSON. Answer with one JSON "
    "object and nothing else, matching this JSON schema:\n{schema}\n"
    "head: the wanted thing as a short singular noun phrase with its attributes ('red mug'), null when "
    "only a pronoun or 'one' names it. quantifier: 'one' for a single thing, 'all' for plurals, every, "
    "each, both; 'count' for how many. relations: binary ones (near, far, on, in, left_of, right_of, "
    "in_front_of, behind) have the anchor phrase (singular, no article); leftmost, rightmost, frontmost, "
    "backmost, biggest, smallest, tallest, shortest, highest, lowest have anchor null. negated: the "
    "relation is denied ('not on the shelf'). negations: attribute phrases the thing must not have "
    "('blue' for 'the mug that isn't blue'). other: true for 'the other one'."
)


@dataclass
class LlmParserConfig:
    """The LLM parser's endpoint: any OpenAI-compatible chat server (as the VLM labeller's, VlmConfig);
    None values read the same environment variables ($OPENAI_BASE_URL, $SAAF_VLM_MODEL)."""

    base_url: str | None = None
    model: str | None = None
    api_key_env: str = "OPENAI_API_KEY"
    timeout: float = 30.0
    retries: int = 2
    json_mode: bool = True
    extra: dict[str, Any] = field(default_factory=dict)


class LlmParser:
    """Parses with a chat model; its answer must satisfy :data:`PARSE_SCHEMA` (a malformed answer is retried
    by the client, then one SaafError naming the endpoint)."""

    def __init__(self, cfg: LlmParserConfig | None = None, api_key: str | None = None) -> None:
        from saaf.labels.vlm import ChatClient, HttpConfig, VlmConfig

        self.cfg = cfg or LlmParserConfig()
        vlm = VlmConfig(base_url=self.cfg.base_url, model=self.cfg.model, api_key_env=self.cfg.api_key_env)
        key = api_key or vlm.api_key() or "none"
        http = HttpConfig(timeout=self.cfg.timeout, retries=self.cfg.retries)
        self.client = ChatClient(vlm.endpoint(), vlm.model_name(), key, http)

    def messages(self, text: str) -> list[dict[str, str]]:
        return [
            {"role": "system", "content": LLM_PROMPT.format(schema=json.dumps(PARSE_SCHEMA))},
            {"role": "user", "content": text},
        ]

    def __call__(self, text: str) -> Parse:
        if not isinstance(text, str) or not text.strip():
            raise SaafError("query", "empty query text")
        extra = {"response_format": {"type": "json_object"}} if self.cfg.json_mode else {}

        def read(content: str | None) -> Parse:
            return parse_llm_answer(content, text.strip())

        return self.client.complete(self.messages(text), read, f"parse {text!r}", temperature=0.0, **extra)


def parse_llm_answer(content: str | None, text: str) -> Parse:
    """The :class:`Parse` in a chat answer (one markdown fence tolerated); ValueError when it is not JSON
    or not :data:`PARSE_SCHEMA`."""
    from saaf.labels.vlm import read_json_answer

    obj = read_json_answer(content)
    if isinstance(obj, dict):
        obj = {**obj, "text": text}
        obj.pop("parser", None)
    return Parse.from_dict(obj, text=text, parser="llm")
