"""The ambiguity decision of a text query: the space's scorer fused with the label bank's witness.

The space's scorer (saaf.autoencoder.Space.decide; the paper's test ``|z| < mu`` by default) reads the query's
code. It is calibrated on the training labels the autoencoder was fitted on, where it separates shared from
single-instance texts almost perfectly (AUROC ~1.0), but a wording no stage has seen can land anywhere:
on the scene suite's held-out paraphrases (seed 11, full preset) it calls "a carton or a box" and "a fizzy
drink" specific although the label bank names exactly their objects, neck and neck. The bank's witness
(saaf.query.candidates.LabelBank.witness: how far the best instance's labels lead the runner-up's) reads
the text encoder's space directly and is calibrated on texts it has not seen (leave one label text out).

The fused score is the sum of both scores, each measured from its own calibrated cut in units of its own
spread on its calibration texts; ``score > 0`` is ambiguous. Equal weights: neither witness's calibration
data can rank the other (the scorer's are in-sample), so none is learned. When the bank's witness cannot be
calibrated (every text shared, or none) the scorer decides alone. The paper's decision, the scorer alone,
is ``LanguageField(decision="scorer")``.

Measured against other rules calibrated on the same left-out label texts (benchmarks/decision_ab.py, 18
suite scenes, full preset, paraphrases, seeds 11 / 12): fused AUROC 0.965 / 0.944, accuracy 0.912 / 0.885,
SaaF mIoU 0.850 / 0.828; the scorer alone 0.933 / 0.900, 0.914 / 0.869; the labels alone 0.950 / 0.938,
0.893 / 0.874; the bank's count of offered objects as the witness 0.950 / 0.938, 0.881 / 0.864, mIoU
0.814 / 0.813; weights fitted by logistic regression on the left-out texts 0.959 / 0.936, 0.894 / 0.887,
mIoU 0.835 / 0.841. The fit is spoilt by the scorer's in-sample bias: on the bank's texts it separates
better (AUROC 0.973) than the left-out labels (0.943), so the fit weights it 1.7x the labels (median over
the scenes), yet on unseen wordings it is the weaker witness (0.917 vs 0.944).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DECISIONS = ("fused", "scorer")


@dataclass(frozen=True)
class CodeWitness:
    """The space's scorer as one witness: its threshold and its spread (std of its scores on the label
    bank's texts' codes)."""

    threshold: float
    scale: float

    @classmethod
    def of(cls, space, feats: np.ndarray) -> CodeWitness:
        """Measure the active scorer of ``space`` on the text features ``feats`` [N, D]."""
        d = space.decide(np.asarray(space.encode(np.asarray(feats, np.float32)), np.float32))
        return cls(float(d.threshold), float(max(np.std(d.score), 1e-6)))


def fused_score(
    code_score: float, code: CodeWitness, label_score: float, label_threshold: float, label_scale: float
) -> float:
    """Each witness's distance above its own cut in units of its own spread, summed (> 0 = ambiguous)."""
    return (code_score - code.threshold) / code.scale + (label_score - label_threshold) / label_scale
