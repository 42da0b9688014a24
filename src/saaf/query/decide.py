"""The decide part of a query model: a text's code, its candidates and the calibrated ambiguity decision.

:class:`Decider` reads every threshold from the run's calibration (saaf.calibration.decision.Decision:
the scorer's threshold, the fused witness's cut and spread, the code witness's spread, the candidate
margin, tau) and calibrates nothing; what it adds are the query-time rules a user may set (QueryConfig):
where candidates come from, answering a single offered object, and which codes a specific answer
retrieves with.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from saaf.calibration.decision import Decision, Verdict
from saaf.calibration.labels import LabelBank, most_specific_label
from saaf.query.boxes import cosine_to
from saaf.query.config import QueryConfig


@dataclass
class Candidate:
    """An instance a query may mean: its track id, its most specific label, and its score (the best cosine
    of the query to one of its labels, or cos(q, its prototype) when scored by codes)."""

    track_id: int
    label: str
    score: float


@dataclass
class Judgement:
    """What the decide part says about one query code: the decision's verdict (score, threshold, scorer),
    the final ``ambiguous`` and its ``reason`` (QueryResult says which), the candidates best first, the
    target (None when ambiguous) and the codes [k, d] a mask and Gaussians are selected with."""

    score: float
    threshold: float
    scorer: str
    ambiguous: bool
    reason: str
    candidates: list[Candidate]
    target: Candidate | None
    retrieval_codes: np.ndarray


class Decider:
    """The feature space (encoder, prototypes, scorer), the text encoder, the instances' labels in their
    bank, and the calibrated :class:`Decision`; ``config`` holds the query-time rules.

    ``background`` (labels.json kind "background": table, floor, walls) are never an object's candidate;
    ``label_features`` {track id: [L, D]} are the text features of each track's labels.
    """

    def __init__(
        self,
        space: Any,
        encoder: Any,
        labels: dict[int, list[dict[str, str]]],
        bank: LabelBank,
        decision: Decision,
        config: QueryConfig | None = None,
        background: frozenset[int] = frozenset(),
        label_features: dict[int, np.ndarray] | None = None,
    ) -> None:
        self.space = space
        self.encoder = encoder
        self.labels = labels
        self.bank = bank
        self.decision = decision
        self.config = config or QueryConfig()
        self.background = frozenset(int(t) for t in background)
        # [L, D] per track: every label text of it, background copies included (dialogue replies read them).
        self.label_features = dict(label_features or {})
        self.track_ids = np.asarray(space.prototypes.track_ids, np.int64)
        # The codes the space's own scorers compare against (best-frame or mean prototypes).
        self.prototypes = np.asarray(space.reference_codes, np.float32)
        self.names = {int(t): most_specific_label(labels.get(int(t), []), int(t)) for t in self.track_ids}

    def encode(self, text: str) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
        """Text feature [D] and code [d] of ``text``, and the ms spent encoding and compressing it."""
        t0 = time.perf_counter()
        feat = np.asarray(self.encoder.encode_texts([text]), np.float32)
        t1 = time.perf_counter()
        q = np.asarray(self.space.encode(feat), np.float32)[0]
        t2 = time.perf_counter()
        return feat[0], q, {"encode": (t1 - t0) * 1e3, "compress": (t2 - t1) * 1e3}

    def prototype(self, track_id: int) -> np.ndarray:
        """The prototype code [d] of the instance (track) ``track_id``."""
        return self.prototypes[int(np.flatnonzero(self.track_ids == int(track_id))[0])]

    def code_candidates(self, q: np.ndarray) -> list[Candidate]:
        """The paper's reading: instances whose prototypes point along the code ``q`` [d].

        Kept: prototypes with ``cos >= candidate_ratio * best cos`` (and cos > 0), at least the best one and
        at most ``max_candidates``. An ambiguous code sits between its candidates, often below tau for each,
        so tau itself would miss them. The relative cut was chosen over a natural-break cut (largest drop
        between sorted cosines) on held-out paraphrases of the built-in scene (benchmarks/paraphrases.json,
        16 ambiguous wordings): recall of the true objects 0.94 vs 0.87 at precision 0.98 vs 1.0.
        """
        cos = cosine_to(self.prototypes, q)
        order = np.argsort(-cos)
        best = float(cos[order[0]])
        ratio = self.config.candidate_ratio
        keep = [k for k in order if cos[k] > 0 and cos[k] >= ratio * best] or [int(order[0])]
        return [
            Candidate(int(self.track_ids[k]), self.names[int(self.track_ids[k])], float(cos[k]))
            for k in keep[: self.config.max_candidates]
        ]

    def bank_candidates(self, scores: np.ndarray, q: np.ndarray) -> list[Candidate]:
        """The label bank's candidates (LabelBank.select) for instance ``scores`` [T], at most
        ``max_candidates`` unless the cut falls inside a tie. Instances tied on their label scores (one
        label text on each of them, "a kind of container" on every object) are ranked by the code ``q``'s
        cosine to their prototypes and never split by the cap: the labels cannot tell them apart."""
        bank = self.bank
        keep = bank.select(scores, tiebreak=cosine_to(self.prototypes, q))
        n = min(self.config.max_candidates, len(keep))
        while n < len(keep) and scores[keep[n]] == scores[keep[n - 1]]:
            n += 1
        return [
            Candidate(int(bank.track_ids[k]), self.names[int(bank.track_ids[k])], float(scores[k]))
            for k in keep[:n]
        ]

    def candidates_for(self, q: np.ndarray, feature: np.ndarray | None = None) -> list[Candidate]:
        """Instances the query may mean, best first: with the query's text ``feature`` [D] and
        candidate_source "labels" (the default) the bank's (saaf.calibration.labels says why), else the
        codes'."""
        if feature is not None and self.config.candidate_source == "labels":
            return self.bank_candidates(self.bank.scores(feature), q)
        return self.code_candidates(q)

    def verdict(self, q: np.ndarray, label_scores: np.ndarray | None) -> Verdict:
        """The calibrated decision on the code ``q`` [d] (fused with the bank's witness on the query's
        instance ``label_scores`` [T] when given)."""
        witness = None if label_scores is None else self.bank.witness(label_scores)
        return self.decision.decide(self.space.scorer.score(q[None]), witness)

    def judge(
        self, q: np.ndarray, feature: np.ndarray | None = None, force_specific: bool = False
    ) -> Judgement:
        """Decide the code ``q`` [d] (of the text feature ``feature`` [D], when known); ``force_specific``
        skips the ambiguity test (closed-set retrieval of one instance)."""
        cfg = self.config
        by_labels = feature is not None and cfg.candidate_source == "labels"
        label_scores = self.bank.scores(feature) if by_labels else None
        v = self.verdict(q, label_scores)
        score, threshold, scorer, ambiguous = (
            float(v.score[0]),
            float(v.threshold),
            v.scorer,
            bool(v.ambiguous[0]),
        )
        cands = self.bank_candidates(label_scores, q) if by_labels else self.code_candidates(q)
        ambiguous = ambiguous and not force_specific
        objects = [c for c in cands if c.track_id not in self.background]
        reason = "scorer"
        if ambiguous and cands and not objects:
            # A surface split into several background tracks (one per wall plane, a table's top and edge)
            # looks ambiguous between near-identical prototypes; clarification is for objects, so a query
            # whose every candidate is a background surface is answered with them instead of asked about.
            ambiguous, reason = False, "surfaces"
        elif ambiguous and by_labels and len(objects) == 1 and not cfg.ask_one:
            # The labels name one object within the calibrated margin: a question would offer one choice.
            # On the suite's held-out paraphrases (12 background-as-0 scenes) 6 of the 17 specific ones
            # the norm scorer flagged had a single candidate, none of the 52 ambiguous ones did.
            ambiguous, reason = False, "one candidate"
        target = cands[0] if cands and not ambiguous else None
        codes = self._retrieval_codes(q, target, cands, objects, reason, label_scores, force_specific)
        return Judgement(score, threshold, scorer, ambiguous, reason, cands, target, codes)

    def _retrieval_codes(
        self,
        q: np.ndarray,
        target: Candidate | None,
        cands: list[Candidate],
        objects: list[Candidate],
        reason: str,
        label_scores: np.ndarray | None,
        force_specific: bool,
    ) -> np.ndarray:
        """[k, d] the codes the answer's mask and Gaussians are the union over, the first the one it
        retrieves with (QueryResult.retrieval_code)."""
        cfg = self.config
        by_labels = label_scores is not None
        r = q
        by_target = target is not None and by_labels and cfg.retrieve_with == "target" and not force_specific
        if by_target and target.track_id not in self.background:
            r = self.prototype(target.track_id)
        rs = r[None]
        # A surface named alike on several planes ("wall": one background track per wall) is the union
        # of their prototypes: the query's own code, shrunk as ambiguous between them, points at none
        # (cos 0.99 of wall pixels to their own wall's prototype; "wall" was at IoU 0 on 5 of the 6 suite
        # scenes with background written as instances). The same when the verdict is specific (the fused
        # decision calls "the walls of the room" specific: one surface, several tracks).
        on_surface = target is not None and target.track_id in self.background
        if cfg.surfaces == "tied" and on_surface and by_labels and (by_target or reason == "surfaces"):
            # The tracks tied with the target on its best label, as LabelBank.witness counts every surface
            # as one: "the walls of the room" is the four walls, not the table and floor 0.06 below them.
            k = int(np.flatnonzero(self.bank.track_ids == target.track_id)[0])
            rs = np.stack([self.prototypes[j] for j in self.bank.tied_surfaces(label_scores, k)])
        elif cfg.surfaces == "candidates" and (reason == "surfaces" or (by_target and cands and not objects)):
            rs = np.stack([self.prototype(c.track_id) for c in cands])
        return rs
