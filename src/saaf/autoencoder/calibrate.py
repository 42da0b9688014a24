"""Threshold calibration: pick the cut on a score that best separates two groups, and report the curve.

Used for the ambiguity thresholds (training labels shared by several instances = ambiguous, labels of
one instance = specific) and for the retrieval threshold tau (cosine of a specific label's code to its own
instance's image codes vs to other instances'). Balanced accuracy is maximised by default; its argmax is
also the argmax of Youden's J (= 2 * balanced accuracy - 1), which the curve records too.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

CRITERIA = ("balanced_accuracy", "accuracy")


def auroc(scores: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve of ``scores [N]`` for ``positive [N] bool`` (higher = positive), ties
    counted half (Mann-Whitney U). NaN when one group is empty."""
    scores = np.asarray(scores, np.float64)
    positive = np.asarray(positive, bool)
    pos, neg = scores[positive], scores[~positive]
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    from scipy.stats import rankdata  # here, not at import: scipy.stats costs ~0.7 s of every CLI start

    r = rankdata(np.concatenate([pos, neg]))  # average ranks: ties count half
    u = r[: len(pos)].sum() - len(pos) * (len(pos) + 1) / 2.0
    return float(u / (len(pos) * len(neg)))


@dataclass
class Threshold:
    """A calibrated cut: ``score > threshold`` means positive (ambiguous / a match)."""

    threshold: float
    criterion: str
    value: float  # criterion at the threshold on the calibration data
    auroc: float
    n_positive: int
    n_negative: int
    curve: dict[str, list[float]] = field(default_factory=dict)  # thresholds, tpr, fpr, balanced_accuracy

    def to_dict(self) -> dict[str, Any]:
        return {
            "threshold": self.threshold,
            "criterion": self.criterion,
            "value": self.value,
            "auroc": self.auroc,
            "n_positive": self.n_positive,
            "n_negative": self.n_negative,
            "curve": self.curve,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Threshold:
        return cls(
            threshold=float(d["threshold"]),
            criterion=str(d.get("criterion", "manual")),
            value=float(d.get("value", float("nan"))),
            auroc=float(d.get("auroc", float("nan"))),
            n_positive=int(d.get("n_positive", 0)),
            n_negative=int(d.get("n_negative", 0)),
            curve=dict(d.get("curve", {})),
        )


def calibrate_threshold(
    scores: np.ndarray, positive: np.ndarray, criterion: str = "balanced_accuracy", max_curve: int = 200
) -> Threshold:
    """Choose the threshold on ``scores [N]`` that maximises ``criterion`` for ``positive [N] bool``.

    Candidate cuts are the midpoints between consecutive distinct scores (plus one below and one above
    all), so the chosen cut never sits on a sample. The stored curve is subsampled to ``max_curve`` points.
    """
    if criterion not in CRITERIA:
        raise ValueError(f"criterion must be one of {CRITERIA}, got {criterion!r}")
    s = np.asarray(scores, np.float64)
    y = np.asarray(positive, bool)
    if len(s) != len(y) or len(s) == 0:
        raise ValueError("scores and labels must be non-empty and of equal length")
    u, inv = np.unique(s, return_inverse=True)
    cuts = np.concatenate([[u[0] - 1e-6], (u[:-1] + u[1:]) / 2.0, [u[-1] + 1e-6]])
    # Counts above each cut from cumulative sums over the sorted distinct scores: O(N log N) memory-light
    # (a [cuts x samples] comparison needs gigabytes for the ~1e5 pair cosines of the tau calibration).
    pos_at = np.bincount(inv, weights=y, minlength=len(u))
    neg_at = np.bincount(inv, weights=~y, minlength=len(u))
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    tp = n_pos - np.concatenate([[0.0], np.cumsum(pos_at)])  # [C] positives with score > cut
    fp = n_neg - np.concatenate([[0.0], np.cumsum(neg_at)])
    tpr = tp / max(n_pos, 1)
    fpr = fp / max(n_neg, 1)
    acc = (tp + (n_neg - fp)) / len(s)
    bacc = 0.5 * (tpr + 1.0 - fpr) if n_pos and n_neg else acc
    objective = bacc if criterion == "balanced_accuracy" else acc
    best = int(np.argmax(objective))
    keep = np.unique(np.linspace(0, len(cuts) - 1, min(max_curve, len(cuts))).round().astype(int))
    curve = {
        "thresholds": cuts[keep].tolist(),
        "tpr": tpr[keep].tolist(),
        "fpr": fpr[keep].tolist(),
        "balanced_accuracy": bacc[keep].tolist(),
        "youden_j": (tpr - fpr)[keep].tolist(),
    }
    return Threshold(
        threshold=float(cuts[best]),
        criterion=criterion,
        value=float(objective[best]),
        auroc=auroc(s, y),
        n_positive=n_pos,
        n_negative=n_neg,
        curve=curve,
    )


def calibration_stage(space: str) -> str:
    """The run stage (and folder) holding the calibration of the space in stage ``space``:
    ``autoencoder`` -> ``calibration``, ``autoencoder_<suffix>`` -> ``calibration_<suffix>``."""
    return (
        "calibration" + space[len("autoencoder") :]
        if space.startswith("autoencoder")
        else f"{space}_calibration"
    )
