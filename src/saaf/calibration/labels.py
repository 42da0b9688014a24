"""The label bank: which instances a query may mean, scored against each instance's own labels, and the
bank's own calibration (candidate margin, witness cut and spread), done once by the calibration stage.

The paper offers the instances whose codes point along the query code. Measured on the built-in scene's
held-out paraphrases, that recovers only ~25 % of the true objects of an ambiguous query with saaf's default
space: an ambiguous code is pulled towards the origin, where its direction says little. Each instance's
labels (the labeller's ~60-100 texts, shared ones included) are a better witness: a query's candidates are
the instances with a label close to it in the text encoder's space (recall 1.0, precision 0.97 there). The
cut below the best instance is calibrated from the labels themselves (leave one label text out, recover its
instances), never from evaluation queries.

The bank is also a second witness of ambiguity (:meth:`LabelBank.witness`, fused with the space's
scorer in saaf.calibration.decision): how far the best instance's labels lead the runner-up's. Its cut is
calibrated the same way, leave one label text out: a text of one instance is a specific query, a shared
one an ambiguous query.

Background tracks (table, floor, walls: labels.json ``kind`` "background") are candidates only of a query
that a background track answers best: an object query never offers the table, and a background track's
copy of an object's label (a labeller's error) is no row of the bank, so it cannot pull the table in.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from saaf.autoencoder.calibrate import Threshold, calibrate_threshold
from saaf.errors import SaafError
from saaf.labels import LEVELS

MARGINS = np.round(np.arange(0.0, 0.41, 0.01), 2)
# A calibration sample: a label text, the instances that own it, the instances' scores with it left out.
LeftOut = tuple[str, set[int], np.ndarray]


@dataclass
class LabelBank:
    """Text features of every (instance, label) pair.

    feats:  [B, D] L2-normalised text features.
    texts:  [B] label texts.
    owner:  [B] index into ``track_ids`` of the instance each row belongs to.
    track_ids: [T] instance (track) ids.
    margin: a candidate's score may be at most this far below the best instance's (the calibrated one,
            calibration.json ``decision.candidate_margin``; :meth:`calibrate_margin` chooses it).
    background: [T] bool, the instances that are background surfaces (None: none are).
    """

    feats: np.ndarray
    texts: np.ndarray
    owner: np.ndarray
    track_ids: np.ndarray
    margin: float = 0.1
    background: np.ndarray | None = None

    @classmethod
    def build(
        cls,
        track_ids: np.ndarray,
        texts_of: dict[int, list[str]],
        feature_of: dict[str, np.ndarray],
        background: set[int] | frozenset[int] = frozenset(),
        margin: float = 0.1,
    ) -> LabelBank:
        """The bank of ``texts_of`` {track id: label texts}; ``background``: the background tracks, whose
        copies of an object track's label are left out (saaf.labels.base.label_owners). Nothing is
        calibrated here: ``margin`` is the stored one (:func:`saaf.calibration.decision.calibrate_decision`
        chooses it)."""
        object_texts = {t for tid, ts in texts_of.items() if tid not in background for t in ts}
        rows, texts, owner = [], [], []
        for k, t in enumerate(track_ids):
            for text in texts_of.get(int(t), []):
                if int(t) in background and text in object_texts:
                    continue
                rows.append(feature_of[text])
                texts.append(text)
                owner.append(k)
        return cls(
            np.asarray(rows, np.float32).reshape(len(rows), -1),
            np.asarray(texts),
            np.asarray(owner, np.int64),
            np.asarray(track_ids, np.int64),
            margin=float(margin),
            background=np.isin(np.asarray(track_ids, np.int64), sorted(background)),
        )

    def scores(self, feature: np.ndarray, exclude: str | None = None) -> np.ndarray:
        """[T] per instance, the best cosine of ``feature`` [D] to one of its labels (``exclude``: a label
        text left out, for calibration)."""
        sims = self.feats @ (feature / max(float(np.linalg.norm(feature)), 1e-12))
        if exclude is not None:
            sims = np.where(self.texts == exclude, -np.inf, sims)
        out = np.full(len(self.track_ids), -np.inf, np.float32)
        np.maximum.at(out, self.owner, sims.astype(np.float32))
        return np.where(np.isfinite(out), out, -1.0)

    @staticmethod
    def _order(scores: np.ndarray, tiebreak: np.ndarray | None) -> np.ndarray:
        """Instances by score, best first; equal scores (instances sharing their best label text, as
        "a kind of container" on every object) by ``tiebreak`` [T] (higher first), else by index."""
        if tiebreak is None:
            return np.argsort(-scores, kind="stable")
        return np.lexsort((-np.asarray(tiebreak, np.float64), -np.asarray(scores, np.float64)))

    def select(
        self, scores: np.ndarray, margin: float | None = None, tiebreak: np.ndarray | None = None
    ) -> np.ndarray:
        """Indices into ``track_ids`` of the instances within ``margin`` of the best, best first (ties by
        ``tiebreak``); when the best is an object, objects only."""
        margin = self.margin if margin is None else margin
        order = self._order(scores, tiebreak)
        keep = order[scores[order] >= scores[order[0]] - margin]
        if self.background is not None and not self.background[order[0]]:
            keep = keep[~self.background[keep]]
        return keep

    def tied_surfaces(self, scores: np.ndarray, k: int) -> np.ndarray:
        """Indices into ``track_ids`` of the background instances tied with background instance ``k`` on
        their best label score for a query with instance ``scores`` [T], ``k`` first: one surface split
        into several tracks, the same surface label written on each (one "sage green wall" per wall
        plane). Exact ties, as :meth:`select`'s ties: a label text scores the same on every track that
        carries it, and the labels cannot tell those tracks apart; a surface merely within the margin (the
        table and the floor, 0.06 below the walls for "the walls of the room") is another surface."""
        bg = self._is_background()
        if not bg[k]:
            return np.asarray([k], np.int64)
        tied = np.flatnonzero(bg & (scores == scores[k]))
        return np.concatenate([[k], tied[tied != k]]).astype(np.int64)

    def _is_background(self) -> np.ndarray:
        return np.zeros(len(self.track_ids), bool) if self.background is None else self.background

    def witness(self, scores: np.ndarray) -> float:
        """The labels' ambiguity score of a query with instance ``scores`` [T] (higher = more ambiguous):
        minus the lead of the best instance over the runner-up.

        As :meth:`select` offers them: an object query competes with objects only; a query a background
        surface answers best competes with the best object, every surface counting as one (a surface split
        into several tracks, one per wall, is answered with all of them, never asked about).
        """
        bg = self._is_background()
        objects = np.sort(scores[~bg])[::-1]
        if bg.any() and (len(objects) == 0 or scores[bg].max() > objects[0]):
            return float(-(scores[bg].max() - objects[0])) if len(objects) else -2.0
        return float(-(objects[0] - objects[1])) if len(objects) > 1 else -2.0  # nothing to confuse it with

    def left_out(self) -> Iterator[LeftOut]:
        """Per label text: the text, the instances that own it, and the instances' scores of its feature
        with the text left out of the bank (the calibration samples of the margin and the witness)."""
        owners: dict[str, set[int]] = {}
        first: dict[str, int] = {}
        for i, (text, k) in enumerate(zip(self.texts, self.owner, strict=True)):
            owners.setdefault(str(text), set()).add(int(k))
            first.setdefault(str(text), i)
        for text, true in owners.items():
            yield text, true, self.scores(self.feats[first[text]], exclude=text)

    def calibrate_witness(self, samples: list[LeftOut] | None = None) -> tuple[Threshold, float] | None:
        """The cut on :meth:`witness` (balanced accuracy) and its spread on the left-out label texts:
        shared by two or more instances (background surfaces counting as one) = ambiguous.

        None, and the witness unused, when the bank has no text of one group (all shared or none shared)
        or fewer than two instances.
        """
        if len(self.track_ids) < 2 or len(self.feats) == 0:
            return None
        bg = self._is_background()
        scores, shared = [], []
        for _, true, s in self.left_out() if samples is None else samples:
            scores.append(self.witness(s))
            shared.append(len({-1 if bg[k] else k for k in true}) > 1)
        y = np.asarray(shared, bool)
        if y.all() or not y.any():
            return None
        x = np.asarray(scores, np.float64)
        return calibrate_threshold(x, y), float(max(x.std(), 1e-6))

    def calibrate_margin(self, samples: list[LeftOut] | None = None) -> float:
        """The margin that best recovers each label's own instances with that label text left out.

        Mean F1 over label texts, shared (several instances) and single-instance texts weighted equally, so
        that a wide margin (good for shared labels) pays for the specific ones it would blur.
        """
        if len(self.track_ids) < 2 or len(self.feats) == 0:
            return 0.1
        f1 = {True: np.zeros(len(MARGINS)), False: np.zeros(len(MARGINS))}
        count = {True: 0, False: 0}
        for _, true, s in self.left_out() if samples is None else samples:
            shared = len(true) > 1
            count[shared] += 1
            for j, m in enumerate(MARGINS):
                keep = set(self.select(s, m).tolist())
                hit = len(keep & true)
                f1[shared][j] += 2 * hit / (len(keep) + len(true))
        parts = [f1[k] / count[k] for k in (True, False) if count[k]]
        return float(MARGINS[int(np.argmax(np.mean(parts, axis=0)))])


def most_specific_label(labels: list[dict[str, str]], track_id: int) -> str:
    """The first label of the most specific level present, or "object <id>" for an unlabelled track."""
    for level in LEVELS:
        for lab in labels:
            if lab.get("level") == level and lab.get("text"):
                return str(lab["text"])
    return labels[0]["text"] if labels else f"object {track_id}"


def bank_texts(track_ids: Iterable[int], labels: dict[int, list[dict[str, str]]]) -> dict[int, list[str]]:
    """{track id: its label texts}, its name (:func:`most_specific_label`) for a track without any: the
    rows of the bank, the same at calibration and at every field load."""
    out = {}
    for t in track_ids:
        texts = [lab["text"] for lab in labels.get(int(t), []) if lab.get("text")]
        out[int(t)] = texts or [most_specific_label(labels.get(int(t), []), int(t))]
    return out


def complete_features(
    texts: Iterable[str],
    features: dict[str, np.ndarray],
    encode: Callable[[list[str]], Any] | None,
) -> dict[str, np.ndarray]:
    """``features`` {text: [D]} with every text of ``texts`` in it: the features stage's text table, and
    a text it lacks (an unlabelled track's name) encoded once with ``encode``."""
    out = dict(features)
    missing = list(dict.fromkeys(t for t in texts if t not in out))
    if missing:
        if encode is None:
            raise SaafError(
                "features/text.npz", f"has no feature for {missing[0]!r} and no text encoder is given"
            )
        out.update(zip(missing, np.asarray(encode(missing), np.float32), strict=True))
    return out
