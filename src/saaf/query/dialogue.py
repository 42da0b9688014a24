"""The clarification dialogue: an ambiguous query is answered with a question naming its candidates, and the
user's reply narrows the pending query among them."""

from __future__ import annotations

import re
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from saaf.errors import SaafError
from saaf.query.boxes import cosine_to
from saaf.query.compose import Answer, QueryModel, clarification_question, union_of, union_result
from saaf.query.compose import with_article as _with_article
from saaf.query.field import Candidate, LanguageField, QueryResult
from saaf.query.parse import parse
from saaf.query.spatial import (
    ORDINAL_WORDS,
    Places,
    distinguish,
    ordinal_word,
    parse_reply,
    places_for,
    resolve,
)

# Positions a reply can name: ordinal words ("tenth"), digits with or without a suffix ("11th", "2"), a
# cardinal after "number" ("number twelve"); counted from the end: "last", "second last", "penultimate".
_ORDINALS = {w: k for k, w in enumerate(ORDINAL_WORDS, 1)}
_CARDINALS = {
    w: k
    for k, w in enumerate(
        "one two three four five six seven eight nine ten eleven twelve thirteen fourteen fifteen sixteen "
        "seventeen eighteen nineteen twenty".split(),
        1,
    )
}
_TENS = {"twenty": 20, "thirty": 30, "forty": 40, "fifty": 50}
_DIGITS = re.compile(r"^(\d+)(?:st|nd|rd|th)?$")
# A free-form reply must score its best candidate at least this much above the next (cosine) to pick it;
# one that fits several about equally tells nothing apart and is asked again.
REPLY_MARGIN = 0.01
# Words that carry no choice in a reply ("the green one, please" -> "green").
_FILLER = {
    "the", "a", "an", "one", "ones", "please", "i", "mean", "meant", "want", "that", "this", "it", "is",
    "number", "no", "yes", "ok", "okay", "thanks", "thank", "you", "object", "thing",
}  # fmt: skip
_CANCEL = {"cancel", "never mind", "nevermind", "forget it", "stop"}


@dataclass
class Turn:
    """One answer of the system.

    kind:   "answer" (a specific result; for a plural or a count, every instance as one result),
            "question" (clarification pending), "none" (nothing matched, nothing is there, a relation no
            candidate satisfies, or the pending question was cancelled).
    text:   what the system says.
    result: the query result (the target's for an answer, the ambiguous query's for a question).
    answer: the query model's answer (saaf.query.compose.Answer: its own kind, parse and instances), None
            for a reply's turn.
    """

    kind: str
    text: str
    result: QueryResult | None
    candidates: list[Candidate]
    answer: Any = None


def _words(text: str) -> list[str]:
    return re.findall(r"[a-z0-9]+", text.lower())


@dataclass
class Positions:
    """The positions a reply names, in the order said: 1-based, negative from the end (-1 "last"), and
    ``side`` "left" / "right" when counted from a side of the view ("the second from the left")."""

    numbers: list[int]
    side: str | None = None


def positions(text: str) -> Positions:
    """The positions in ``text`` ("the second and the fourth" -> [2, 4]; "the 11th one" -> [11];
    "number twelve" -> [12]; "the last one" -> [-1]; "the second last" -> [-2])."""
    words = _words(text)
    out: list[int] = []
    side = None
    k = 0
    while k < len(words):
        w, nxt = words[k], words[k + 1] if k + 1 < len(words) else ""
        n: int | None = None
        if w in _ORDINALS or w == "penultimate":
            n = -2 if w == "penultimate" else _ORDINALS[w]
            rest = words[k + 1 : k + 3]
            if rest[:1] == ["last"] or rest == ["to", "last"]:  # "second last", "second to last"
                n = -n
                k += len(rest) if rest == ["to", "last"] else 1
        elif w in _TENS and 0 < _ORDINALS.get(nxt, 0) < 10:  # "twenty first"
            n = _TENS[w] + _ORDINALS[nxt]
            k += 1
        elif w == "last":
            n = -1
        elif m := _DIGITS.match(w):
            n = int(m.group(1))
        elif w == "number" and (nxt in _CARDINALS or nxt in _TENS):  # "number twelve", "number twenty one"
            n = _CARDINALS.get(nxt) or _TENS[nxt]
            k += 1
            unit = words[k + 1] if k + 1 < len(words) else ""
            if nxt in _TENS and 0 < _CARDINALS.get(unit, 0) < 10:
                n += _CARDINALS[unit]
                k += 1
        if n is not None and n not in out:
            out.append(n)
        side_word = words[k + 2] if nxt == "the" and k + 2 < len(words) else nxt
        if w == "from" and side_word in ("left", "right"):  # "from the left", "from left"
            side = side_word
        k += 1
    return Positions(out, side)


class Dialogue:
    """A conversation with one language field: ``say(text)`` returns a :class:`Turn`.

    A specific query is answered directly. An ambiguous one becomes *pending* and is asked about; when the
    candidates' names do not tell them apart, the question says where each is (the surface it stands on,
    the object it is next to, left to right in the asked view: saaf.query.spatial). The next utterance is
    taken as the reply that picks a candidate: a number ("2", "the second one"); spatial words resolved in
    3-D ("the one on the left", "the biggest", "the one nearest to me", "the one by the sink", "the blue
    one on the shelf"); a candidate's label or words of it ("green"); or any description, scored against
    the candidates' labels in the text encoder's space (with ``candidate_source="codes"``, the paper's
    reading, also as the reply's code combined with the pending query's code). A reply that clearly names
    an object outside the candidates starts a new query instead. A spatial reply that leaves several
    candidates asks again about those. Left and right are those of the dialogue's ``view`` (view 0 when
    none is set).

    Every query goes through the query model (saaf.query.compose.QueryModel, ``model``): relations,
    plurals, counts, negation and absence; a plain noun phrase is asked about as before. A question about
    an ambiguous anchor ("which apple do you mean?") is pending too: the reply picks the anchor and the
    query is answered again. "The other one" is not what was answered last; "not the red one" narrows a
    pending question.
    """

    def __init__(
        self, field: LanguageField, view: int | None = None, model: QueryModel | None = None
    ) -> None:
        self.field = field
        self.view = view
        self.model = model or QueryModel(field)
        self.pending: QueryResult | None = None
        self._details: list[str] | None = None
        self._places: Places | None = None
        self._anchor: tuple[Answer, str] | None = None  # a pending question about an anchor phrase
        self._last: list[int] = []  # the instances answered last ("the other one")

    @property
    def places(self) -> Places:
        """Where every instance of the field is (located on first use)."""
        if self._places is None:
            self._places = places_for(self.field)
        return self._places

    def _w2c(self) -> np.ndarray:
        return self.field.scene.frames[0 if self.view is None else int(self.view)].camera.w2c

    def say(self, text: str) -> Turn:
        """Take one user utterance and answer it."""
        if not isinstance(text, str) or not text.strip():
            raise SaafError("reply", "empty text")
        text = text.strip()
        if self.pending is not None or self._anchor is not None:
            if text.lower().strip(" .!") in _CANCEL:
                self.pending, self._anchor = None, None
                return Turn("none", "OK, never mind.", None, [])
            turn = self._narrow_anchor(text) if self._anchor is not None else self._narrow(text)
            if turn is not None:
                return turn
        return self._ask(text)

    def _ask(self, text: str) -> Turn:
        self._anchor = None
        ans = self.model.answer(text, view=self.view, context=self._last)
        return self._turn(ans)

    def _turn(self, ans: Answer) -> Turn:
        """The turn of a query model's answer (a plain noun phrase's as the field's own answer)."""
        if ans.parse.plain and ans.kind in ("answer", "question", "none") and ans.result is not None:
            turn = self._answer_or_ask(ans.result)
            turn.answer = ans
            return turn
        self.pending = None
        if ans.kind == "question" and ans.about not in (None, "head"):
            self._anchor = (ans, str(ans.about))
            return Turn("question", ans.say, None, ans.candidates, ans)
        if ans.kind == "question":
            base = (
                ans.result
                if ans.result is not None
                else self.field.query_instance(ans.candidates[0].track_id)
            )
            turn = self._question(replace(base, ambiguous=True), ans.candidates)
            turn.answer = ans
            return turn
        if ans.kind in ("answer", "set", "count") and ans.instances:
            self._last = ans.track_ids
            res = ans.instances[0].result if len(ans.instances) == 1 else union_result(ans)
            cands = [Candidate(i.track_id, i.label, 1.0) for i in ans.instances]
            return Turn("answer", ans.say, res, cands, ans)
        return Turn("none", ans.say, None, ans.candidates if ans.kind == "absent" else [], ans)

    def _narrow_anchor(self, reply: str) -> Turn | None:
        """A reply to a question about an anchor: the anchor it picks, and the query answered with it."""
        assert self._anchor is not None
        ans, phrase = self._anchor
        cands = ans.candidates
        k = self.choose(reply, cands, np.zeros(self.field.prototypes.shape[1], np.float32))
        if k is None:
            return Turn("question", "Sorry, which one? " + ans.say, None, cands, ans)
        self._anchor = None
        anchors = {**ans.anchors, phrase: [cands[k].track_id]}
        again = self.model.answer_parse(ans.parse, self.view, context=self._last, anchors=anchors)
        return self._turn(again)

    def _question(self, res: QueryResult, candidates: list[Candidate], prefix: str = "") -> Turn:
        self.pending = res
        self._details = distinguish(
            self.places, [c.track_id for c in candidates], self.places.names(), self._w2c()
        )
        if candidates is not res.candidates:  # narrowed: the pending query keeps the remaining ones
            self.pending = replace(res, candidates=list(candidates))
        return Turn(
            "question", prefix + clarification_question(candidates, self._details), self.pending, candidates
        )

    def _answer_or_ask(self, res: QueryResult) -> Turn:
        if res.ambiguous and len(res.candidates) > 1:
            return self._question(res, res.candidates)
        self.pending = None
        if not res.candidates or (res.box is None and res.mask is not None and not res.mask.any()):
            return Turn("none", f"I could not find {res.text!r} here.", res, res.candidates)
        if res.ambiguous:  # a single candidate: answer with it
            return self._pick(res.candidates[0])
        target = res.candidates[0]
        self._last = [target.track_id]
        return Turn("answer", f"Here is {_with_article(target.label)}.", res, res.candidates)

    def _pick(self, cand: Candidate, detail: str = "") -> Turn:
        self.pending = None
        self._last = [cand.track_id]
        res = self.field.query_instance(cand.track_id, view=self.view)
        name = " ".join(filter(None, [_with_article(cand.label), detail]))
        return Turn("answer", f"Here is {name}.", res, [cand])

    def choose(
        self,
        reply: str,
        candidates: list[Candidate],
        pending_code: np.ndarray,
        feature: np.ndarray | None = None,
    ) -> int | None:
        """Index into ``candidates`` that ``reply`` picks, or None when it names none of them.

        ``feature``: the reply's text feature when the caller has encoded it already (never encoded twice).
        """
        words = _words(reply)
        said = positions(reply)
        if said.numbers:  # a number or an ordinal picks directly (the first said)
            picks, missing = _indices(said.numbers[:1], len(candidates))
            return None if missing is not None else picks[0]
        content = [w for w in words if w not in _FILLER]
        if not content:
            return None
        hits = _label_hits(content, candidates)
        if len(hits) == 1:
            return hits[0]
        return self._score_reply(
            " ".join(content) if feature is None else reply, candidates, pending_code, feature
        )

    def _score_reply(
        self,
        reply: str,
        candidates: list[Candidate],
        pending_code: np.ndarray,
        feature: np.ndarray | None = None,
        code: np.ndarray | None = None,
    ) -> int | None:
        """The candidate a free-form reply means: the best cosine of the reply's text feature to one of
        each candidate's labels; under ``candidate_source="codes"`` plus the cosine of the reply's code
        combined with the pending query's to each prototype. None when no candidate leads by
        REPLY_MARGIN. ``feature`` / ``code``: the reply's, when already encoded (they are not encoded
        again)."""
        f = self.field
        feat = np.asarray(f.encoder.encode_texts([reply]), np.float32)[0] if feature is None else feature
        ids = [c.track_id for c in candidates]
        # Text space: the reply against each candidate's own labels (e.g. "green" vs "green apple").
        total = np.array([float(np.max(f.label_features(t) @ feat)) for t in ids], np.float32)
        if f.config.candidate_source == "codes":
            # The paper's reading adds the code space: the reply combined with the pending query (each unit
            # length, so neither dominates) against the candidates' prototypes.
            r = np.asarray(f.space.encode(feat[None]), np.float32)[0] if code is None else code
            rows = np.array([int(np.flatnonzero(f.track_ids == t)[0]) for t in ids])
            combined = r / max(np.linalg.norm(r), 1e-12) + pending_code / max(
                np.linalg.norm(pending_code), 1e-12
            )
            total = total + cosine_to(f.prototypes[rows], combined)
        order = np.argsort(-total, kind="stable")
        if len(order) > 1 and total[order[0]] - total[order[1]] < REPLY_MARGIN:
            return None  # it fits several alike: it tells nothing apart
        return int(order[0])

    def _reference(self, phrase: str, exclude: set[int]) -> int | None:
        """The track a reference phrase ("lemon", "sink") names: one whose label holds its words, else the
        best by label score, never one of ``exclude``."""
        words = set(_words(phrase))
        for t in self.field.track_ids:
            if int(t) not in exclude and words <= set(_words(self.field.names[int(t)])):
                return int(t)
        feat, _, _ = self.field.encode(phrase)
        bank = self.field.label_bank
        scores = bank.scores(feat)
        for k in np.argsort(-scores):
            if int(bank.track_ids[k]) not in exclude:
                return int(bank.track_ids[k])
        return None

    def _narrow(self, reply: str) -> Turn | None:
        pending = self.pending
        assert pending is not None
        cands = pending.candidates
        words = _words(reply)
        said = parse(reply)
        if said.negations and said.head is None and not said.relations:
            # "not the red one": the candidates without the one the attribute names.
            ids = [c.track_id for c in cands]
            for neg in said.negations:
                ids = self.model.without(ids, neg)
            keep = [k for k, c in enumerate(cands) if c.track_id in ids]
            if len(keep) == 1:
                return self._pick(cands[keep[0]], self._detail(keep[0]))
            if keep and len(keep) < len(cands):
                return self._question(pending, [cands[k] for k in keep], "Which of these? ")
            return self._again(pending)
        said_positions = positions(reply)
        if said_positions.numbers:
            return self._by_position(pending, said_positions, words)
        ids = [c.track_id for c in cands]
        names = self.places.names()
        # Every surface of the scene, not only those the candidates stand on: "the one on the counter" when
        # none is there is an answer to say so, not a new query for the counter.
        spatial = parse_reply(reply, sorted({names[s] for s in self.places.surfaces}), _FILLER)
        if spatial.surface_words and not any(
            _on(names, self.places.get(t).support, spatial.surface_words) for t in ids
        ):
            named = [names[s] for s in self.places.surfaces if _on(names, s, spatial.surface_words)]
            surface = named[0] if named else " ".join(spatial.surface_words)
            return self._again(pending, f"None of them is on the {surface}. ")
        rest = " ".join(spatial.rest) if spatial.any else " ".join(w for w in words if w not in _FILLER)
        keep = list(range(len(cands)))
        feat = None
        if rest:
            # The reply's own words, encoded once: a query of its own when it clearly names an object
            # outside the candidates, else a filter or a pick among them.
            feat, q, timings = self.field.encode(rest)
            res = self.field.query_code(q, self.view, text=reply, timings=timings, feature=feat)
            if self._starts_over(res, spatial.rest or words, cands):
                return self._answer_or_ask(res)
            hits = _label_hits(rest.split(), cands)
            if hits:
                keep = hits
            elif not spatial.any:
                k = self._score_reply(rest, cands, pending.code, feat, q)
                return self._again(pending) if k is None else self._pick(cands[k], self._detail(k))
        if spatial.any:
            ref = None
            if spatial.reference is not None:
                ref = self._reference(spatial.reference, set(ids))
            sub = resolve(self.places, [ids[k] for k in keep], spatial, names, self._w2c(), ref)
            keep = [keep[k] for k in sub]
        if len(keep) == 1:
            return self._pick(cands[keep[0]], self._detail(keep[0]))
        if not keep:
            return self._again(pending)
        if len(keep) < len(cands):
            return self._question(pending, [cands[k] for k in keep], "Which of these? ")
        if spatial.any or feat is None:
            return self._again(pending)
        k = self._score_reply(rest, cands, pending.code, feat, q)
        return self._again(pending) if k is None else self._pick(cands[k], self._detail(k))

    def _by_position(self, pending: QueryResult, said: Positions, words: list[str]) -> Turn:
        """The candidates a reply's numbers name, in the order said: as the question numbered them, or
        counted from a side of the view among those the reply's other words name ("the second blue one
        from the left"). A number past the candidates asks again and says so."""
        cands = pending.candidates
        order = list(range(len(cands)))
        if said.side is not None:
            spoken = {w for w in words if w not in _FILLER and not positions(w).numbers}
            content = sorted(spoken - {"from", "left", "right", "to", "last"})
            order = _label_hits(content, cands) or order
            xs = [self.places.key(cands[k].track_id, "x", self._w2c()) for k in order]
            order = [order[i] for i in np.argsort(xs, kind="stable")]
            if said.side == "right":
                order = order[::-1]
        picks, missing = _indices(said.numbers, len(order))
        if missing is not None:
            return self._again(pending, f"Sorry, there is no {ordinal_word(abs(missing))} one. ")
        picks = [order[k] for k in picks]
        if len(picks) == 1:
            return self._pick(cands[picks[0]], self._detail(picks[0]))
        return self._pick_many([cands[k] for k in picks], [self._detail(k) for k in picks])

    def _pick_many(self, chosen: list[Candidate], details: list[str]) -> Turn:
        """Several candidates picked at once ("the second and the fourth"): one answer over all of them,
        listed in the order the reply named them."""
        self.pending = None
        self._last = [c.track_id for c in chosen]
        results = [self.field.query_instance(c.track_id, view=self.view) for c in chosen]
        res = union_of(
            results,
            [Candidate(c.track_id, c.label, 1.0) for c in chosen],
            " and ".join(r.text for r in results),
            np.concatenate([np.atleast_2d(r.retrieval_codes) for r in results]),
        )
        names = [
            " ".join(filter(None, [_with_article(c.label), d])) for c, d in zip(chosen, details, strict=True)
        ]
        return Turn("answer", f"Here are {', '.join(names[:-1])} and {names[-1]}.", res, list(chosen))

    def _detail(self, k: int) -> str:
        return self._details[k] if self._details is not None and k < len(self._details) else ""

    def _again(self, pending: QueryResult, why: str = "Sorry, which one? ") -> Turn:
        """The pending question asked again (never a pick and never a new query), after ``why``."""
        return Turn(
            "question",
            why + clarification_question(pending.candidates, self._details),
            pending,
            pending.candidates,
        )

    def _starts_over(self, res: QueryResult, words: list[str], candidates: list[Candidate]) -> bool:
        """Whether a reply's own query ``res`` names an object outside the candidates: specific (the decision
        the result carries), its target none of them and above the retrieval threshold, and its words not
        all words of one candidate's label ("blue" picks the blue mug, it is not a query for the blue can)."""
        if res.ambiguous or not res.candidates:
            return False
        best = res.candidates[0]
        if best.track_id in {c.track_id for c in candidates} or best.score <= self.field.tau:
            return False
        content = [w for w in words if w not in _FILLER]
        return not _label_hits(content, candidates)


def _indices(numbers: list[int], n: int) -> tuple[list[int], int | None]:
    """0-based indices of 1-based ``numbers`` (negative from the end) among ``n``, in order and each once;
    and the first number past them (None when all fit)."""
    out: list[int] = []
    for num in numbers:
        k = num - 1 if num > 0 else n + num
        if not 0 <= k < n:
            return out, num
        if k not in out:
            out.append(k)
    return out, None


def _on(names: dict[int, str], support: int | None, words: list[str]) -> bool:
    """Whether the surface ``support`` is the one a reply's surface ``words`` name."""
    return support is not None and set(words) <= set(names[support].split())


def _label_hits(content: list[str], candidates: list[Candidate]) -> list[int]:
    """Indices of the candidates whose label holds every word of ``content`` (none for no words)."""
    if not content:
        return []
    return [k for k, c in enumerate(candidates) if set(content) <= set(_words(c.label))]
