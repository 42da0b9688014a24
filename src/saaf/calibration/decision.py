"""The one ambiguity decision of a text query, every threshold it reads calibrated by the calibration stage.

The space's scorer (saaf.autoencoder.scorers; the paper's test ``|z| < mu`` by default) reads the query's
code. It is calibrated on the training labels the autoencoder was fitted on, where it separates shared from
single-instance texts almost perfectly (AUROC ~1.0), but a wording no stage has seen can land anywhere:
on the scene suite's held-out paraphrases (seed 11, full preset) it calls "a carton or a box" and "a fizzy
drink" specific although the label bank names exactly their objects, neck and neck. The bank's witness
(saaf.calibration.labels.LabelBank.witness: how far the best instance's labels lead the runner-up's) reads
the text encoder's space directly and is calibrated on texts it has not seen (leave one label text out).

The fused rule (``"fused"``, the default) sums both scores, each measured from its own calibrated cut in
units of its own spread on its calibration texts; ``score > 0`` is ambiguous. Equal weights: neither
witness's calibration data can rank the other (the scorer's are in-sample), so none is learned. When the
bank's witness cannot be calibrated (every text shared, or none) the scorer decides alone. The paper's
decision, the scorer alone, is the rule ``"scorer"``.

Measured against other rules calibrated on the same left-out label texts (benchmarks/decision_ab.py, 18
suite scenes, full preset, paraphrases, seeds 11 / 12): fused AUROC 0.965 / 0.944, accuracy 0.912 / 0.885,
SaaF mIoU 0.850 / 0.828; the scorer alone 0.933 / 0.900, 0.914 / 0.869; the labels alone 0.950 / 0.938,
0.893 / 0.874; the bank's count of offered objects as the witness 0.950 / 0.938, 0.881 / 0.864, mIoU
0.814 / 0.813; weights fitted by logistic regression on the left-out texts 0.959 / 0.936, 0.894 / 0.887,
mIoU 0.835 / 0.841. The fit is spoilt by the scorer's in-sample bias: on the bank's texts it separates
better (AUROC 0.973) than the left-out labels (0.943), so the fit weights it 1.7x the labels (median over
the scenes), yet on unseen wordings it is the weaker witness (0.917 vs 0.944).

Calibration (:func:`calibrate_decision`, run by the calibration stage) writes calibration.json's
``decision``: the bank's candidate margin, the witness's cut and spread, and each scorer's spread on the
bank's texts. :meth:`Decision.of` reads them back; a field load calibrates nothing.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from saaf.calibration.labels import LabelBank, bank_texts, complete_features
from saaf.errors import SaafError

DecisionRule = Literal["fused", "scorer"]
DECISIONS: tuple[str, ...] = ("fused", "scorer")


@dataclass(frozen=True)
class Witness:
    """One witness of ambiguity as the fused rule reads it: its calibrated cut and its spread."""

    threshold: float
    scale: float

    def standardised(self, score: Any) -> Any:
        """How far ``score`` lies above the cut, in units of the spread."""
        return (score - self.threshold) / self.scale


@dataclass(frozen=True)
class Verdict:
    """The decision on ``N`` queries: the scorer's name (``"<scorer>+labels"`` when fused), the threshold
    the score is compared with, tau, and per query the score and ``ambiguous = score > threshold``."""

    scorer: str
    threshold: float
    tau: float
    score: np.ndarray = field(repr=False)
    ambiguous: np.ndarray = field(repr=False)

    def __len__(self) -> int:
        return len(self.score)

    def at(self, i: int) -> dict[str, Any]:
        """The verdict on query ``i`` as JSON-ready scalars: scorer, threshold, tau, score, ambiguous."""
        return {
            "scorer": self.scorer,
            "threshold": float(self.threshold),
            "tau": float(self.tau),
            "score": float(self.score[i]),
            "ambiguous": bool(self.ambiguous[i]),
        }


@dataclass(frozen=True)
class Decision:
    """The calibrated ambiguity decision: the rule and every value it reads, none computed at a load.

    rule:          "fused" (the space's scorer and the label bank's witness) or "scorer" (the scorer alone).
    scorer:        the space's active scorer; ``threshold`` its calibrated (or hand-set) threshold.
    tau:           the retrieval threshold on cos(code, feature).
    margin:        the label bank's candidate margin.
    code_witness:  the scorer as a witness (its threshold, its spread on the bank's texts).
    label_witness: the bank's witness, None where it could not be calibrated (the scorer decides alone).
    """

    rule: str
    scorer: str
    threshold: float
    tau: float
    margin: float = 0.1
    code_witness: Witness | None = None
    label_witness: Witness | None = None

    def __post_init__(self) -> None:
        if self.rule not in DECISIONS:
            raise SaafError("--decision", f"{self.rule!r}: choose one of {', '.join(DECISIONS)}")

    @property
    def fuses(self) -> bool:
        """Whether a query with label scores is decided by the fused rule."""
        return self.rule == "fused" and self.label_witness is not None and self.code_witness is not None

    @property
    def name(self) -> str:
        """The scorer a text query's verdict names: ``"<scorer>+labels"`` when fused."""
        return f"{self.scorer}+labels" if self.fuses else self.scorer

    @property
    def cut(self) -> float:
        """The threshold a text query's score is compared with: 0 when fused, else the scorer's."""
        return 0.0 if self.fuses else self.threshold

    def decide(self, code_score: Any, label_score: Any | None = None) -> Verdict:
        """The verdict on scorer scores ``[N]`` (the space's active scorer on the queries' codes) and, where
        the queries' texts are known, the bank's witness scores ``[N]`` (LabelBank.witness)."""
        s = np.atleast_1d(np.asarray(code_score, np.float64))
        if label_score is None or not self.fuses:
            return Verdict(self.scorer, self.threshold, self.tau, s, s > self.threshold)
        w = np.atleast_1d(np.asarray(label_score, np.float64))
        fused = self.code_witness.standardised(s) + self.label_witness.standardised(w)
        return Verdict(self.name, self.cut, self.tau, fused, fused > self.cut)

    @classmethod
    def of(cls, space: Any, rule: str = "fused", stored: dict[str, Any] | None = None) -> Decision:
        """The decision of ``space`` (saaf.autoencoder.Space) under ``rule``: its active scorer and the
        values its calibration.json ``decision`` holds (or ``stored``, what :func:`calibrate_decision`
        returned). A SaafError naming the file when they are missing (a calibration written before the
        decision was stored: rerun the calibration stage)."""
        if rule not in DECISIONS:
            raise SaafError("--decision", f"{rule!r}: choose one of {', '.join(DECISIONS)}")
        where = getattr(space, "calibration_path", None) or "calibration.json"
        if stored is None:
            stored = (getattr(space, "calibration", None) or {}).get("decision")
        if not isinstance(stored, dict):
            raise SaafError(
                where,
                "stores no decision thresholds (written by an older saaf); "
                "rerun 'saaf calibration RUN --force'",
            )
        name = space.scorer.name
        threshold = float(space.threshold)
        try:
            scales = stored["code_witness_scale"]
            if name not in scales:
                raise SaafError(where, f"has no code witness spread for the scorer {name!r}")
            label = stored["label_witness"]
            return cls(
                rule=rule,
                scorer=name,
                threshold=threshold,
                tau=float(space.tau),
                margin=float(stored["candidate_margin"]),
                code_witness=Witness(threshold, float(scales[name])),
                label_witness=None
                if label is None
                else Witness(float(label["threshold"]), float(label["scale"])),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise SaafError(
                where,
                f"has a malformed decision ({type(e).__name__}: {e}); rerun 'saaf calibration RUN --force'",
            ) from None


def code_scorer_scales(space: Any, feats: np.ndarray) -> dict[str, float]:
    """Each calibrated scorer's spread (std) over the codes of the text features ``feats`` [N, D]."""
    codes = np.asarray(space.encode(np.asarray(feats, np.float32)), np.float32)
    names = sorted((getattr(space, "calibration", None) or {}).get("scorers", {})) or [space.scorer.name]
    out = {}
    for name in names:
        score = np.asarray(space.scorer_named(name).score(codes), np.float64)
        out[name] = float(max(np.std(score), 1e-6))
    return out


def calibrate_decision(space: Any, bank: LabelBank) -> dict[str, Any]:
    """calibration.json's ``decision``: the candidate margin and the witness's cut and spread on the bank's
    left-out label texts (one leave-one-out pass for both), and each scorer's spread on the bank's texts
    (each distinct text once, in the order of the bank)."""
    samples = list(bank.left_out())
    witness = bank.calibrate_witness(samples)
    _, first = np.unique(bank.texts, return_index=True)
    return {
        "candidate_margin": bank.calibrate_margin(samples),
        "label_witness": None
        if witness is None
        else {"threshold": witness[0].threshold, "scale": witness[1], "auroc": witness[0].auroc},
        "code_witness_scale": code_scorer_scales(space, bank.feats[np.sort(first)]),
    }


def bank_inputs(
    space: Any,
    labels: dict[int, list[dict[str, str]]],
    text_features: dict[str, np.ndarray],
    encode: Callable[[list[str]], Any] | None = None,
) -> tuple[np.ndarray, dict[int, list[str]], dict[str, np.ndarray]]:
    """The rows of ``space``'s label bank: its track ids, {track id: label texts} from ``labels``
    {track id: [{text, level}]} (saaf.labels.labels_by_track), and {text: float32 feature [D]} from the
    features stage's text table (a text it lacks encoded with ``encode``); a calibration and a field load
    read them alike."""
    track_ids = np.asarray(space.prototypes.track_ids, np.int64)
    texts_of = bank_texts(track_ids, labels)
    feats = complete_features((t for ts in texts_of.values() for t in ts), text_features, encode)
    return track_ids, texts_of, {t: np.asarray(f, np.float32) for t, f in feats.items()}


def calibrate_labels(
    space: Any,
    labels: dict[str, Any],
    text_features: dict[str, np.ndarray],
    encode: Callable[[list[str]], Any] | None = None,
) -> dict[str, Any]:
    """calibration.json's ``decision`` for ``space`` from labels.json content ``labels`` and the features
    stage's text table (what the calibration stage reads), through the bank a field load builds."""
    from saaf.labels import labels_by_track

    background = {int(i["track_id"]) for i in labels["instances"] if i.get("kind") == "background"}
    track_ids, texts_of, feats = bank_inputs(space, labels_by_track(labels), text_features, encode)
    return calibrate_decision(space, LabelBank.build(track_ids, texts_of, feats, background=background))
