"""When a query names nothing in the scene: the cut on the label bank's best score below which the head of
a query is answered "I don't see one here", calibrated from the pipeline's own labels, never from queries.

The samples are the bank's label texts, each scored against the bank as the query side scores a text
(the best cosine of its feature to any instance's labels), with every label that shares a content word with
it left out, so that a sample is a wording no label repeats (as a held-out paraphrase is; with its
near-copies in the bank, "red apple" against "a red apple", every present sample scores ~0.9 and the cut
lands above most paraphrases: on a suite scene 8 of 12 held-out paraphrases fell below it):

- *present*: the instance the text names keeps its other labels;
- *absent*: the text's instance and its look-alikes are left out too (every instance that carries the
  text, or a category-level text of the instance: both apples for "apple" and for "red apple"), so only
  other kinds of thing remain, as for a query about a banana in a scene without one.

The cut maximises balanced accuracy between the two (saaf.autoencoder.calibrate.calibrate_threshold); a
query whose best bank score is at most the cut is absent. Supercategory-level texts ("fruit",
"kitchenware") are no samples: they name a class that other kinds of thing in the scene share.
"""

from __future__ import annotations

import re
from typing import Any

import numpy as np

from saaf.autoencoder.calibrate import calibrate_threshold

# Words that say nothing of what a thing is: a label sharing only these with a text is no near-copy of it.
_FILLER = frozenset(
    "a an the of on in at to for with and or some kind type sort photo item thing object something".split()
)


def content_words(text: str) -> frozenset[str]:
    return frozenset(re.findall(r"[a-z0-9]+", str(text).lower())) - _FILLER


def absence_samples(
    feats: np.ndarray,
    texts: np.ndarray,
    owner: np.ndarray,
    levels: dict[str, str] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(scores [S], present [S] bool) over the bank's rows (``feats`` [B, D] L2-normalised, ``texts`` [B],
    ``owner`` [B] instance index per row); ``levels`` maps a text to its label level, so that
    supercategory texts are left out and category texts define look-alikes (None: every text is a sample
    and look-alikes are the instances sharing the text)."""
    feats = np.asarray(feats, np.float32)
    texts = np.asarray(texts).astype(str)
    owner = np.asarray(owner, np.int64)
    levels = levels or {}
    words = [content_words(t) for t in texts]
    owners: dict[str, set[int]] = {}
    first: dict[str, int] = {}
    for i, (t, k) in enumerate(zip(texts, owner, strict=True)):
        owners.setdefault(str(t), set()).add(int(k))
        first.setdefault(str(t), i)
    category_of: dict[int, set[str]] = {}
    for t, ks in owners.items():
        if levels.get(t) == "category":
            for k in ks:
                category_of.setdefault(k, set()).add(t)
    scores, present = [], []
    for t, ks in owners.items():
        if levels.get(t) == "supercategory":
            continue
        i = first[t]
        row = feats @ feats[i]
        # No label sharing a content word with the text (a text of fillers alone keeps every other text).
        unseen = np.array([not (w & words[i]) for w in words]) & (texts != t)
        alike = set(ks)
        for k in ks:
            for c in category_of.get(k, ()):
                alike |= owners[c]
        rest = unseen & ~np.isin(owner, sorted(alike))
        if unseen.any() and rest.any():
            scores += [float(row[unseen].max()), float(row[rest].max())]
            present += [True, False]
    return np.asarray(scores, np.float64), np.asarray(present, bool)


def calibrate_absence(
    feats: np.ndarray,
    texts: np.ndarray,
    owner: np.ndarray,
    levels: dict[str, str] | None = None,
) -> dict[str, Any] | None:
    """The absence cut on the bank's best score, with its balanced accuracy and AUROC on the samples of
    :func:`absence_samples`; None when either kind of sample is missing (one kind of thing in the scene)."""
    scores, present = absence_samples(feats, texts, owner, levels)
    if present.all() or not present.any():
        return None
    thr = calibrate_threshold(scores, present)
    return {
        "threshold": thr.threshold,
        "criterion": thr.criterion,
        "balanced_accuracy": thr.value,
        "auroc": thr.auroc,
        "n_present": int(present.sum()),
        "n_absent": int((~present).sum()),
    }


def bank_absence(bank: Any, labels: dict[int, list[dict[str, str]]] | None = None) -> dict[str, Any] | None:
    """:func:`calibrate_absence` of a label bank (saaf's LabelBank: ``feats``, ``texts``, ``owner``);
    ``labels`` {track id: [{text, level}]} give the texts' levels."""
    from saaf.labels import LEVELS

    levels: dict[str, str] = {}
    for labs in (labels or {}).values():
        for lab in labs:
            text, level = lab.get("text"), lab.get("level")
            if not text or level not in LEVELS:
                continue
            # A text at several levels on different instances counts at its most specific one.
            if text not in levels or LEVELS.index(level) < LEVELS.index(levels[text]):
                levels[str(text)] = str(level)
    return calibrate_absence(bank.feats, bank.texts, bank.owner, levels)


def calibrate_run_absence(
    space: Any,
    labels: dict[str, Any],
    text_features: dict[str, np.ndarray],
    encode: Any = None,
) -> dict[str, Any] | None:
    """calibration.json's ``absence`` from labels.json content ``labels`` and the features stage's text
    table, over the label bank a field load builds (saaf.calibration.decision.bank_inputs)."""
    from saaf.calibration.decision import bank_inputs
    from saaf.calibration.labels import LabelBank
    from saaf.labels import labels_by_track

    by_track = labels_by_track(labels)
    background = {int(i["track_id"]) for i in labels["instances"] if i.get("kind") == "background"}
    track_ids, texts_of, feats = bank_inputs(space, by_track, text_features, encode)
    return bank_absence(LabelBank.build(track_ids, texts_of, feats, background=background), by_track)
