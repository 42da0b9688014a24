"""The query model: a parsed query (saaf.query.parse) answered on a language field, one instance, a set, a
count, a question, "no mug is on the shelf", or "I don't see a banana here".

Each phrase (the head, each anchor) is resolved through the language field as a plain query is: its label
bank scores and its calibrated decision name the instances it means (one when specific, the candidates when
ambiguous, every tied track of a surface). A head whose best label score is at or below the absence cut
(saaf.calibration.absence, calibrated on the run's own labels) is absent. Relations are then resolved in 3D
from the instances' boxes and Gaussians (saaf.query.relations over saaf.query.spatial's places), never by
text, and the anchor's instances are never an answer. Negated attributes ("the mug that isn't blue") drop
the head's instance the attribute phrase names best. A plain noun phrase is answered exactly as
``LanguageField.query`` answers it (the figures of plain queries do not move), unless it is absent.

docs/QUERIES.md gives each kind's semantics.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from saaf.errors import SaafError
from saaf.query.field import Candidate, LanguageField, QueryResult, mask_to_rle
from saaf.query.parse import BINARY, Parse, Relation, parse
from saaf.query.relations import Ranked, negate, rank, union_box

KINDS = ("answer", "set", "count", "question", "none", "absent")
# Relations that filter the head's instances (a candidate may fail them); the others pick the best.
_FILTERS = frozenset({"on", "in", "left_of", "right_of", "in_front_of", "behind"})


@dataclass
class Instance:
    """One instance of an answer: its track, name, and its closed-set result (mask in the asked view,
    Gaussians, box, centroid)."""

    track_id: int
    label: str
    result: QueryResult

    def to_dict(self, mask: str = "rle") -> dict[str, Any]:
        r = self.result
        out: dict[str, Any] = {
            "track_id": self.track_id,
            "label": self.label,
            "num_gaussians": int(len(r.gaussians)),
            "box": None if r.box is None else np.round(r.box, 5).tolist(),
            "centroid": None if r.centroid is None else np.round(r.centroid, 5).tolist(),
        }
        if mask == "rle" and r.mask is not None:
            out["mask"] = mask_to_rle(r.mask)
        return out


@dataclass
class Answer:
    """What the query model says.

    kind:       one of KINDS: "answer" (one instance), "set" (every instance of a plural), "count" (how
                many, with the instances), "question" (clarification about the head or an anchor, see
                ``about``), "none" (no candidate satisfies a relation: "No mug is on the shelf."),
                "absent" (the head, or an anchor, names nothing in the scene).
    say:        the sentence for a person.
    parse:      the parse the answer followed.
    instances:  the answered instances (one for "answer"; every one for "set" and "count").
    candidates: a question's choices; for "absent" the nearest things the scene does have.
    about:      a question's subject: "head" or the anchor phrase it asks about.
    relation:   the relation that picked the answer (None for a plain one).
    anchors:    anchor phrase -> the track ids it resolved to.
    result:     the head phrase's own query result (the plain answer of a plain query).
    """

    kind: str
    say: str
    parse: Parse
    instances: list[Instance] = field(default_factory=list)
    candidates: list[Candidate] = field(default_factory=list)
    about: str | None = None
    relation: Relation | None = None
    anchors: dict[str, list[int]] = field(default_factory=dict)
    result: QueryResult | None = None
    count: int | None = None

    @property
    def track_ids(self) -> list[int]:
        return [i.track_id for i in self.instances]

    @property
    def mask(self) -> np.ndarray | None:
        """The union of the instances' masks in the asked view (None without a view or instances)."""
        masks = [i.result.mask for i in self.instances if i.result.mask is not None]
        return np.any(masks, axis=0) if masks else None

    def retrieval_codes(self) -> np.ndarray | None:
        """[k, d] the codes the answer's masks are the union over (None when nothing is answered)."""
        codes = [np.atleast_2d(i.result.retrieval_codes) for i in self.instances]
        return np.concatenate(codes) if codes else None

    def to_dict(self, mask: str = "rle") -> dict[str, Any]:
        """JSON-ready: the head's (or the one instance's) QueryResult fields as before, with the answer's
        kind, sentence, parse (head, relation, anchor), instances, count and question subject."""
        one = self.instances[0].result if self.kind == "answer" and self.instances else None
        base = (one or self.result).to_dict(mask=mask) if (one or self.result) is not None else {}
        if self.kind != "answer" or one is None:
            base.pop("mask", None)
            base.update(track_id=None, box=None, centroid=None, num_gaussians=0)
        if self.kind in ("set", "count", "none", "absent"):
            base.update(ambiguous=False, candidates=[])
        if self.kind == "question":
            base["ambiguous"] = True
            base["candidates"] = [
                {"track_id": c.track_id, "label": c.label, "score": round(float(c.score), 4)}
                for c in self.candidates
            ]
        rel = self.relation
        base.update(
            text=self.parse.text,
            kind=self.kind,
            say=self.say,
            absent=self.kind == "absent",
            head=self.parse.head,
            relation=None if rel is None else rel.name,
            anchor=None if rel is None else rel.anchor,
            parse=self.parse.to_dict(),
            about=self.about,
            count=self.count,
            anchors={k: list(v) for k, v in self.anchors.items()},
            instances=[i.to_dict(mask) for i in self.instances],
        )
        if self.kind == "absent":
            base["nearest"] = [{"track_id": c.track_id, "label": c.label} for c in self.candidates]
        if self.kind in ("set", "count") and mask == "rle" and self.mask is not None:
            base["mask"] = mask_to_rle(self.mask)
        return base


@dataclass
class _Phrase:
    """A phrase resolved on the field: its result, the bank's scores, its best score, the ids it means."""

    text: str
    result: QueryResult
    scores: np.ndarray
    best: float
    ids: list[int]
    absent: bool


def with_article(label: str) -> str:
    """ "a red apple", "an apple"; a label with its own article or a number stays as it is."""
    if label.lower().startswith(("the ", "a ", "an ")) or label[:1].isdigit():
        return label
    return ("an " if label[:1].lower() in "aeiou" else "a ") + label


def clarification_question(candidates: list[Candidate], details: list[str] | None = None) -> str:
    """ "I see a red apple and a green apple — which one?" for the candidates, numbered when there are more
    than two; ``details`` (one phrase per candidate, "" for none) follow the names: "a blue mug on the
    shelf", "a red mug next to the lemon"."""
    details = details or [""] * len(candidates)
    names = [
        " ".join(filter(None, [with_article(c.label), d])) for c, d in zip(candidates, details, strict=True)
    ]
    if len(names) == 1:
        return f"Do you mean {names[0]}?"
    if len(names) == 2:
        return f"I see {names[0]} and {names[1]} — which one?"
    listed = ", ".join(f"({k}) {n}" for k, n in enumerate(names, 1))
    return f"I see {len(names)} candidates: {listed} — which one?"


def _plural(noun: str) -> str:
    if noun.endswith(("s", "x", "ch", "sh")):
        return noun + "es"
    if noun.endswith("y") and noun[-2:-1] not in "aeiou":
        return noun[:-1] + "ies"
    return noun + "s"


def _listing(names: list[str]) -> str:
    names = [with_article(n) for n in names]
    if len(names) <= 1:
        return "".join(names)
    return ", ".join(names[:-1]) + " and " + names[-1]


class QueryModel:
    """One query model over a language field, for every entry point (query, chat, serve, view, eval).

    ``parser``: text -> Parse (None: the field's QueryConfig.parser, the grammar by default, or
    saaf.query.parse.LlmParser).
    ``absence``: the absence cut on the label bank's best score; None reads the run's calibration
    (calibration.json "absence") and, for a field without one, calibrates it on the field's own label
    bank (saaf.calibration.absence). A phrase whose nouns the lexical witness relates to no label noun
    is absent under the higher ``lexical_threshold`` of the same calibration (``lexical_absence`` pins
    it). ``nearest``: how many seen things an absent answer names.
    """

    def __init__(
        self,
        field: LanguageField,
        parser: Callable[[str], Parse] | None = None,
        absence: float | None = None,
        nearest: int = 3,
        lexical_absence: float | None = None,
    ) -> None:
        self.field = field
        if parser is None and getattr(getattr(field, "config", None), "parser", "grammar") == "llm":
            from saaf.query.parse import LlmParser

            parser = LlmParser()
        self.parser = parser or parse
        self._absence = absence
        self._lexical = lexical_absence
        self._witness = None
        self.nearest = nearest
        self._places = None

    @property
    def absence(self) -> float:
        """The absence cut (see the class docstring); -inf when it cannot be calibrated (nothing absent)."""
        return self._cuts()[0]

    @property
    def lexical_absence(self) -> float:
        """The cut for a phrase the lexical witness relates to nothing in the scene (class docstring)."""
        return self._cuts()[1]

    def _cuts(self) -> tuple[float, float]:
        if self._absence is None or self._lexical is None:
            stored = (getattr(self.field.space, "calibration", None) or {}).get("absence")
            if stored is None or "lexical_threshold" not in stored:
                from saaf.calibration.absence import bank_absence

                stored = bank_absence(self.field.label_bank, self.field.labels)
            cut = float("-inf") if stored is None else float(stored["threshold"])
            self._absence = cut if self._absence is None else self._absence
            if self._lexical is None:
                lexical = cut if stored is None else float(stored["lexical_threshold"])
                self._lexical = max(self._absence, lexical)
        return self._absence, self._lexical

    @property
    def witness(self) -> Any:
        """saaf.calibration.absence.LexicalWitness of the field's labels."""
        if self._witness is None:
            from saaf.calibration.absence import LexicalWitness

            self._witness = LexicalWitness.of_labels(self.field.labels, self.field.background_tracks)
        return self._witness

    @property
    def places(self) -> Any:
        if self._places is None:
            from saaf.query.spatial import places_for

            self._places = places_for(self.field)
        return self._places

    # ---- phrases -----------------------------------------------------------------------------------------
    def _phrase(self, text: str, view: int | None) -> _Phrase:
        lf = self.field
        feat, q, timings = lf.encode(text)
        res = lf.query_code(q, view, text=text, timings=timings, feature=feat)
        bank = lf.label_bank
        scores = bank.scores(feat)
        best = float(np.max(scores)) if len(scores) else float("-inf")
        bg = lf.background_tracks
        if res.ambiguous:
            ids = [int(bank.track_ids[k]) for k in bank.select(scores)]
            objects = [t for t in ids if t not in bg]
            ids = objects or ids
        elif res.track_id is not None and res.track_id in bg:
            k = int(np.flatnonzero(bank.track_ids == res.track_id)[0])
            ids = [int(bank.track_ids[j]) for j in bank.tied_surfaces(scores, k)]
        else:
            ids = [] if res.track_id is None else [int(res.track_id)]
        # A phrase the bank answers best with a background surface is absent only on lexical evidence: a
        # scene has its surfaces, and their labels are few and plain ("the ground underfoot" vs "a grey
        # tiled floor"); a phrase whose nouns relate to no label noun is absent under the higher cut.
        top = int(bank.track_ids[int(np.argmax(scores))]) if len(scores) else None
        absent = best <= self.absence and top not in bg
        absent = absent or (best <= self.lexical_absence and self.witness.related(text) is False)
        return _Phrase(text, res, scores, best, ids, absent)

    def _nearest_seen(self, ph: _Phrase) -> list[Candidate]:
        lf = self.field
        bank = lf.label_bank
        order = [int(k) for k in np.argsort(-ph.scores, kind="stable")]
        out = [
            Candidate(int(bank.track_ids[k]), lf.names[int(bank.track_ids[k])], float(ph.scores[k]))
            for k in order
            if int(bank.track_ids[k]) not in lf.background_tracks
        ]
        return out[: self.nearest]

    def _instance(self, track_id: int, view: int | None) -> Instance:
        lf = self.field
        return Instance(int(track_id), lf.names[int(track_id)], lf.query_instance(int(track_id), view=view))

    def _w2c(self, view: int | None, w2c: np.ndarray | None) -> np.ndarray:
        if w2c is not None:
            w2c = np.asarray(w2c, np.float64)
            if w2c.shape != (4, 4):
                raise SaafError("camera", f"a world-to-camera pose is 4 x 4, got {list(w2c.shape)}")
            return w2c
        return np.asarray(self.field.scene.frames[0 if view is None else int(view)].camera.w2c, np.float64)

    # ---- answering ---------------------------------------------------------------------------------------
    def answer(
        self,
        text: str,
        view: int | None = None,
        w2c: np.ndarray | None = None,
        context: list[int] | None = None,
        anchors: dict[str, list[int]] | None = None,
    ) -> Answer:
        """Answer ``text``. ``view``: where masks are cut and, with no ``w2c`` (a robot's world-to-camera
        pose [4, 4]), whose camera left and right are; ``context``: the instances answered last (what "the
        other one" is not); ``anchors``: anchor phrases already resolved (a reply to a question about an
        anchor)."""
        if not isinstance(text, str) or not text.strip():
            raise SaafError("query", "empty query text")
        p = self.parser(text.strip())
        return self.answer_parse(p, view, w2c, context, anchors)

    def answer_parse(
        self,
        p: Parse,
        view: int | None = None,
        w2c: np.ndarray | None = None,
        context: list[int] | None = None,
        anchors: dict[str, list[int]] | None = None,
    ) -> Answer:
        """:meth:`answer` of a parse made already."""
        lf = self.field
        if p.plain or p.plain_plural:
            ph = self._phrase(p.text, view)
            if ph.absent:
                return self._absent(p, ph, p.head or p.text)
            if p.plain or not ph.result.ambiguous:
                return self._plain(p, ph, view)
        head = self._phrase(p.head, view) if p.head else None
        if head is not None and head.absent:
            if p.quantifier == "count":
                return Answer(
                    "count", f"I don't see any {_plural(p.head)} here.", p, result=head.result, count=0
                )
            return self._absent(p, head, p.head)
        bg = lf.background_tracks
        if head is None:
            ids = [int(t) for t in lf.track_ids if int(t) not in bg]
        else:
            ids = list(head.ids)
        # Anchors first: an absent one is said, an ambiguous one asked about.
        resolved: dict[str, list[int]] = dict(anchors or {})
        for rel in p.relations:
            if rel.anchor is None or rel.anchor in resolved:
                continue
            ph = self._phrase(rel.anchor, None)
            # "On" / "in" an anchor that names the head's own instances, or nothing, is a description,
            # not a relation ("the cup in cobalt blue", "the pint of milk in a carton"): read as a whole.
            described = rel.kind == "support" and head is not None and set(ph.ids) & set(head.ids)
            if ph.absent or described:
                whole = self._phrase(p.text, view)
                if not whole.absent:
                    return self._plain(Parse(text=p.text, head=p.text, parser=p.parser), whole, view)
                return self._absent(p, ph, rel.anchor)
            resolved[rel.anchor] = ph.ids
        anchor_ids = {t for v in resolved.values() for t in v}
        ids = [t for t in ids if t not in anchor_ids]
        if p.other and context:
            ids = [t for t in ids if t not in set(context)]
        for neg in p.negations:
            ids = self.without(ids, f"{neg} {p.head}" if p.head else neg)
        for rel in p.relations:
            a_ids = resolved.get(rel.anchor or "", [])
            objects = [t for t in a_ids if t not in bg]
            if rel.anchor and len(objects) > 1:
                picks = {
                    tuple(self._apply(p, ids, {**resolved, rel.anchor: [t]}, view, w2c)[0]) for t in objects
                }
                if len(picks) > 1:
                    cands = [Candidate(t, lf.names[t], 1.0) for t in objects]
                    say = f"Which {rel.anchor} do you mean? " + _question(cands)
                    return Answer(
                        "question", say, p, candidates=cands, about=rel.anchor, anchors=resolved, result=None
                    )
        kept, picked_by = self._apply(p, ids, resolved, view, w2c)
        head_res = head.result if head is not None else None
        name = p.head or "object"
        if p.quantifier == "count":
            insts = [self._instance(t, view) for t in kept]
            say = f"I see {len(kept)} {name if len(kept) == 1 else _plural(name)}"
            if picked_by is not None:
                say += " " + picked_by.describe()
            say += (": " + _listing([i.label for i in insts]) + ".") if insts else "."
            return Answer(
                "count", say, p, insts, relation=picked_by, anchors=resolved, result=head_res, count=len(kept)
            )
        if not kept:
            rel = picked_by or (p.relations[0] if p.relations else None)
            if rel is not None:
                say = f"No {name} is {rel.describe()}."
            elif p.negations:
                say = f"Every {name} I see is {' or '.join(p.negations)}."
            else:
                say = f"I see no other {name}." if p.other else f"I could not find {with_article(name)} here."
            return Answer("none", say, p, relation=rel, anchors=resolved, result=head_res)
        if p.quantifier == "all":
            insts = [self._instance(t, view) for t in kept]
            say = f"Here {'is' if len(insts) == 1 else 'are'} " + _listing([i.label for i in insts])
            say += (" — " + picked_by.describe() if picked_by is not None else "") + "."
            return Answer("set", say, p, insts, relation=picked_by, anchors=resolved, result=head_res)
        if len(kept) > 1:
            cands = [Candidate(t, lf.names[t], 1.0) for t in kept]
            return Answer(
                "question", _question(cands), p, candidates=cands, about="head", relation=picked_by,
                anchors=resolved, result=head_res,
            )  # fmt: skip
        inst = self._instance(kept[0], view)
        say = f"Here is {with_article(inst.label)}"
        if picked_by is not None:
            say += f" — {picked_by.the_one()}"
        elif p.negations:
            say += " — the one that is not " + " or ".join(p.negations)
        return Answer("answer", say + ".", p, [inst], relation=picked_by, anchors=resolved, result=head_res)

    def _apply(
        self,
        p: Parse,
        ids: list[int],
        resolved: dict[str, list[int]],
        view: int | None,
        w2c: np.ndarray | None,
    ) -> tuple[list[int], Relation | None]:
        """The head's instances ``ids`` that the relations leave (filters first, then the picks), best
        first, and the relation that decided (the last one applied)."""
        rels = sorted(p.relations, key=lambda r: r.name not in _FILTERS and not r.negated)
        decided = None
        for rel in rels:
            placed = [t for t in ids if self.places.get(t).box is not None]
            if not placed:
                return [], rel
            boxes = np.stack([self.places.get(t).box for t in placed])
            a_box = a_pts = None
            if rel.name in BINARY:
                a_ids = [t for t in resolved.get(rel.anchor or "", []) if self.places.get(t).box is not None]
                if not a_ids:
                    return [], rel
                a_box = union_box([self.places.get(t).box for t in a_ids])
                a_pts = np.concatenate([self.places.get(t).points for t in a_ids])
            cam = self._w2c(view, w2c) if rel.kind == "view" else None
            ranked: Ranked = rank(rel.name, boxes, a_box, a_pts, cam)
            if rel.negated:
                ranked = negate(ranked)
            filters = rel.name in _FILTERS or rel.negated or (rel.name == "near" and p.quantifier != "one")
            # A filter keeps who satisfies it; a pick ("closest to", "biggest") the best, whatever the gap.
            ids = [placed[k] for k in ranked.kept()] if filters else [placed[int(ranked.order[0])]]
            decided = rel
            if not ids:
                return [], rel
        return ids, decided

    def without(self, ids: list[int], phrase: str) -> list[int]:
        """``ids`` without the instance ``phrase`` names best among them (and any tied with it)."""
        if len(ids) < 1:
            return ids
        lf = self.field
        feat, _, _ = lf.encode(phrase)
        bank = lf.label_bank
        scores = bank.scores(feat)
        row = {int(t): k for k, t in enumerate(bank.track_ids)}
        s = np.array([scores[row[t]] for t in ids])
        return [t for t, v in zip(ids, s, strict=True) if v < s.max()]

    def _plain(self, p: Parse, ph: _Phrase, view: int | None) -> Answer:
        """A plain noun phrase, answered as LanguageField.query answers it."""
        res = ph.result
        lf = self.field
        if res.ambiguous and len(res.candidates) > 1:
            cands = res.candidates
            return Answer("question", _question(cands), p, candidates=cands, about="head", result=res)
        if not res.candidates or res.track_id is None:
            return Answer("none", f"I could not find {p.text!r} here.", p, result=res)
        inst = Instance(int(res.track_id), lf.names[int(res.track_id)], res)
        return Answer("answer", f"Here is {with_article(inst.label)}.", p, [inst], result=res)

    def _absent(self, p: Parse, ph: _Phrase, what: str) -> Answer:
        seen = self._nearest_seen(ph)
        say = f"I don't see {with_article(what)} here."
        if seen:
            say += " The closest things I see are " + _listing([c.label for c in seen]) + "."
        count = 0 if p.quantifier == "count" else None
        return Answer("absent", say, p, candidates=seen, result=ph.result, count=count)


def union_result(ans: Answer) -> QueryResult:
    """One QueryResult for every instance of a plural or count answer (an entry point that shows one
    result: the viewer, the JSON API's top-level fields): the union of their masks and Gaussians, the box
    around their boxes; its ``candidates`` are the instances."""
    results = [i.result for i in ans.instances]
    candidates = [Candidate(i.track_id, i.label, 1.0) for i in ans.instances]
    return union_of(results, candidates, ans.parse.text, ans.retrieval_codes())


def union_of(
    results: list[QueryResult], candidates: list[Candidate], text: str, retrieval_codes: Any
) -> QueryResult:
    """One "set" QueryResult over ``results`` (one per instance, in order): the union of their masks and
    Gaussians, the box around their boxes and its centre; no single track."""
    from dataclasses import replace

    masks = [r.mask for r in results if r.mask is not None]
    boxes = [r.box for r in results if r.box is not None]
    box = union_box(boxes) if boxes else None
    return replace(
        results[0],
        text=text,
        ambiguous=False,
        candidates=candidates,
        mask=np.any(masks, axis=0) if masks else None,
        gaussians=np.unique(np.concatenate([r.gaussians for r in results])),
        box=box,
        centroid=None if box is None else box.mean(axis=0),
        track_id=None,
        reason="set",
        retrieval_codes=retrieval_codes,
    )


def _question(cands: list[Candidate]) -> str:
    return clarification_question(cands)
