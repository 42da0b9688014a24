"""The clarification dialogue: an ambiguous query is answered with a question naming its candidates, and the
user's reply narrows the pending query among them."""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from saaf.errors import SaafError
from saaf.query.boxes import cosine_to
from saaf.query.field import Candidate, LanguageField, QueryResult

_ORDINALS = {"first": 1, "second": 2, "third": 3, "fourth": 4, "fifth": 5, "sixth": 6, "last": -1}
# Words that carry no choice in a reply ("the green one, please" -> "green").
_FILLER = {
    "the", "a", "an", "one", "ones", "please", "i", "mean", "meant", "want", "that", "this", "it", "is",
    "number", "no", "yes", "ok", "okay", "thanks", "thank", "you", "object", "thing",
}  # fmt: skip
_CANCEL = {"cancel", "never mind", "nevermind", "forget it", "stop"}


@dataclass
class Turn:
    """One answer of the system.

    kind:   "answer" (a specific result), "question" (clarification pending), "none" (nothing matched or
            the pending question was cancelled).
    text:   what the system says.
    result: the query result (the target's for an answer, the ambiguous query's for a question).
    """

    kind: str
    text: str
    result: QueryResult | None
    candidates: list[Candidate]


def _with_article(label: str) -> str:
    if label.lower().startswith(("the ", "a ", "an ")) or label[:1].isdigit():
        return label
    return ("an " if label[:1].lower() in "aeiou" else "a ") + label


def clarification_question(candidates: list[Candidate]) -> str:
    """ "I see a red apple and a green apple — which one?" for the candidates, numbered when there are more
    than two."""
    names = [_with_article(c.label) for c in candidates]
    if len(names) == 1:
        return f"Do you mean {names[0]}?"
    if len(names) == 2:
        return f"I see {names[0]} and {names[1]} — which one?"
    listed = ", ".join(f"({k}) {n}" for k, n in enumerate(names, 1))
    return f"I see {len(names)} candidates: {listed} — which one?"


def _words(text: str) -> list[str]:
    return re.findall(r"[a-z0-9]+", text.lower())


class Dialogue:
    """A conversation with one language field: ``say(text)`` returns a :class:`Turn`.

    A specific query is answered directly. An ambiguous one becomes *pending*: the next utterance is taken as
    the reply that picks a candidate — a number ("2", "the second one"), a candidate's label or words of it
    ("green"), or any description, scored against the candidates as the reply's code combined with the pending
    query's code, plus the reply's text similarity to each candidate's labels. A reply that clearly names an
    object outside the candidates starts a new query instead.
    """

    def __init__(self, field: LanguageField, view: int | None = None) -> None:
        self.field = field
        self.view = view
        self.pending: QueryResult | None = None

    def say(self, text: str) -> Turn:
        """Take one user utterance and answer it."""
        if not isinstance(text, str) or not text.strip():
            raise SaafError("reply", "empty text")
        text = text.strip()
        if self.pending is not None:
            if text.lower().strip(" .!") in _CANCEL:
                self.pending = None
                return Turn("none", "OK, never mind.", None, [])
            turn = self._narrow(text)
            if turn is not None:
                return turn
        return self._ask(text)

    def _ask(self, text: str) -> Turn:
        res = self.field.query(text, view=self.view)
        return self._answer_or_ask(res)

    def _answer_or_ask(self, res: QueryResult) -> Turn:
        if res.ambiguous and len(res.candidates) > 1:
            self.pending = res
            return Turn("question", clarification_question(res.candidates), res, res.candidates)
        self.pending = None
        if not res.candidates or (res.box is None and res.mask is not None and not res.mask.any()):
            return Turn("none", f"I could not find {res.text!r} here.", res, res.candidates)
        if res.ambiguous:  # a single candidate: answer with it
            return self._pick(res.candidates[0])
        target = res.candidates[0]
        return Turn("answer", f"Here is {_with_article(target.label)}.", res, res.candidates)

    def _pick(self, cand: Candidate) -> Turn:
        self.pending = None
        res = self.field.query_instance(cand.track_id, view=self.view)
        return Turn("answer", f"Here is {_with_article(cand.label)}.", res, [cand])

    def choose(self, reply: str, candidates: list[Candidate], pending_code: np.ndarray) -> int | None:
        """Index into ``candidates`` that ``reply`` picks, or None when it names none of them."""
        words = _words(reply)
        # A number or an ordinal picks directly.
        for w in words:
            if w.isdigit():
                k = int(w)
                return k - 1 if 1 <= k <= len(candidates) else None
            if w in _ORDINALS:
                k = _ORDINALS[w]
                return len(candidates) - 1 if k == -1 else (k - 1 if k <= len(candidates) else None)
        content = [w for w in words if w not in _FILLER]
        if not content:
            return None
        # Words found in exactly one candidate's label pick it.
        label_words = [set(_words(c.label)) for c in candidates]
        hits = [k for k, lw in enumerate(label_words) if set(content) <= lw]
        if len(hits) == 1:
            return hits[0]
        return self._score_reply(" ".join(content), candidates, pending_code)

    def _score_reply(self, reply: str, candidates: list[Candidate], pending_code: np.ndarray) -> int | None:
        f = self.field
        feat = np.asarray(f.encoder.encode_texts([reply]), np.float32)
        r = np.asarray(f.space.encode(feat), np.float32)[0]
        ids = [c.track_id for c in candidates]
        rows = np.array([int(np.flatnonzero(f.track_ids == t)[0]) for t in ids])
        protos = f.prototypes[rows]
        # Code space: the reply combined with the pending query (each unit length, so neither dominates).
        combined = r / max(np.linalg.norm(r), 1e-12) + pending_code / max(np.linalg.norm(pending_code), 1e-12)
        code_score = cosine_to(protos, combined)
        # Text space: the reply against each candidate's own labels (e.g. "green" vs "green apple").
        text_score = np.zeros(len(ids), np.float32)
        for k, t in enumerate(ids):
            text_score[k] = float(np.max(f.label_features(t) @ feat[0]))
        total = code_score + text_score
        return int(np.argmax(total))

    def _narrow(self, reply: str) -> Turn | None:
        pending = self.pending
        assert pending is not None
        # A reply that is itself a specific query for an object outside the candidates starts over.
        words = _words(reply)
        if not any(w.isdigit() or w in _ORDINALS for w in words):
            q, _ = self.field.encode_text(reply)
            if not bool(np.asarray(self.field.space.is_ambiguous(q[None]))[0]):
                best = self.field.candidates_for(q)[0]
                if (
                    best.track_id not in {c.track_id for c in pending.candidates}
                    and best.score > self.field.tau
                ):
                    return None
        k = self.choose(reply, pending.candidates, pending.code)
        if k is None:
            return Turn(
                "question",
                "Sorry, which one? " + clarification_question(pending.candidates),
                pending,
                pending.candidates,
            )
        return self._pick(pending.candidates[k])
