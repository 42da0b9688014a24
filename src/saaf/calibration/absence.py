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

Text similarity alone cannot tell a thing from its close relative ("a teddy bear" scores 0.62 against a
rubber duck's labels, "the little toy for the bath" 0.59), so a second, lexical witness
(:class:`LexicalWitness`) reads the nouns of a query against the nouns of the scene's labels in WordNet:
a query none of whose words is a label noun, none of whose nouns is a hypernym of one ("fruit",
"container" for a mug) or a hyponym of a noun naming a thing's own kind ("granny smith" for an apple; a
banana is a hyponym of "fruit", a label of the apples' class, and does not count) relates to nothing in
the scene. Such a query is absent under a second cut (``lexical_threshold``, never below the first): the
same balanced-accuracy cut over only those samples whose text the witness of the labels left in relates
to nothing, i.e. how high a lexically foreign wording of a present thing scores against how high one of
an absent thing does. A generic head ("something to drink from", "the one on the left") and words
WordNet does not know are no evidence either way.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from functools import lru_cache
from typing import Any

import numpy as np

from saaf.autoencoder.calibrate import calibrate_threshold

# Words that say nothing of what a thing is: a label sharing only these with a text is no near-copy of it.
_FILLER = frozenset(
    "a an the of on in at to for with and or some kind type sort photo item thing object something".split()
)


def content_words(text: str) -> frozenset[str]:
    return frozenset(re.findall(r"[a-z0-9]+", str(text).lower())) - _FILLER


# Words that name no kind of thing: never lexical evidence.
_GENERIC = frozenset(
    "one ones thing things object objects item items stuff something anything everything part".split()
)
# Label levels that name an instance's own kind: a query noun more specific than one of these is that kind.
_KIND_LEVELS = frozenset(("specific", "category"))


def nouns(text: str) -> tuple[list[str], list[str]] | None:
    """(units, words): the nouns of ``text`` as WordNet lemmas, a known compound of two neighbouring
    words as one unit ("teddy_bear", "remote", "drink" for "drinks") and every single word WordNet knows
    as a noun; fillers and generic words left out. None when the phrase's head is generic ("something you
    can eat", "the one on the left"): its other nouns say what it does, not what it is."""
    words = [w for w in re.findall(r"[a-z0-9]+", str(text).lower()) if w not in ("a", "an", "the")]
    if words and words[0] in _GENERIC:
        return None
    words = [w for w in words if w not in _FILLER | _GENERIC]
    units, j = [], 0
    while j < len(words):
        if j + 1 < len(words) and _synsets(f"{words[j]}_{words[j + 1]}"):
            units.append(f"{words[j]}_{words[j + 1]}")
            j += 2
            continue
        if _synsets(words[j]):
            units.append(words[j])
        j += 1
    return units, [w for w in words if _synsets(w)]


@lru_cache(maxsize=8192)
def _synsets(lemma: str) -> frozenset[Any]:
    """The noun senses of ``lemma``, of its singular when it is a plural WordNet knows; none without
    WordNet (Debian's wordnet-base): the witness then has no evidence and the lexical cut is the first."""
    wn = _wordnet()
    if wn is None:
        return frozenset()
    base = wn.morphy(lemma, "n")
    return frozenset(wn.synsets(base or lemma, "n"))


@lru_cache(maxsize=1)
def _wordnet() -> Any:
    from saaf.errors import SaafError
    from saaf.labels.wordnet import wordnet

    try:
        return wordnet()
    except SaafError:
        return None


@lru_cache(maxsize=8192)
def _ancestors(lemma: str) -> frozenset[Any]:
    return frozenset(h for s in _synsets(lemma) for h in s.closure(lambda x: x.hypernyms()))


class LexicalWitness:
    """Whether a query's nouns relate in WordNet to the nouns of a scene's labels (see the module
    docstring); ``labels``: (text, level) pairs, the labeller's, whatever names it uses."""

    @classmethod
    def of_labels(
        cls, labels: dict[int, list[dict[str, str]]], background: Iterable[int] = ()
    ) -> LexicalWitness:
        """The witness of labels.json's labels {track id: [{text, level}]}; a background surface's labels
        ("surface", "backdrop") name its kind, whatever their level, so "the tabletop" relates to them."""
        bg = {int(t) for t in background}
        return cls(
            (lab["text"], "category" if int(t) in bg else lab.get("level"))
            for t, labs in labels.items()
            for lab in labs
            if lab.get("text")
        )

    def __init__(self, labels: Iterable[tuple[str, str | None]]) -> None:
        self.any: set[Any] = set()
        self.kinds: set[Any] = set()
        self.above: set[Any] = set()  # every hypernym of a label noun: a query noun among them is general
        for text, level in labels:
            senses, above, kinds = _label_senses(text, level)
            self.any |= senses
            self.above |= above
            self.kinds |= kinds

    def related(self, text: str) -> bool | None:
        """True when a word of ``text`` is a label noun, or a unit of it (a compound taken whole: the
        "wine" of "wine bottle" is no colour) a hypernym of one or a hyponym of a kind; False when
        ``text`` has nouns and none is any of these; None when there is no evidence (no noun WordNet
        knows, a generic head, no labels)."""
        found = nouns(text)
        if not found or not found[0] or not self.any:
            return None
        return _relates(found, self.any, self.above, self.kinds)


def _relates(found: tuple[list[str], list[str]], senses: set[Any], above: set[Any], kinds: set[Any]) -> bool:
    units, words = found
    if any(_synsets(w) & senses for w in words):
        return True
    return any(_synsets(n) & (senses | above) or _ancestors(n) & kinds for n in units)


@lru_cache(maxsize=16384)
def _label_senses(text: str, level: str | None) -> tuple[frozenset, frozenset, frozenset]:
    """A label's noun senses, their hypernyms, and its senses again when its level names a kind."""
    found = nouns(text)
    lemmas = set(found[0] + found[1]) if found else set()
    senses = frozenset(s for n in lemmas for s in _synsets(n))
    above = frozenset(h for n in lemmas for h in _ancestors(n))
    return senses, above, senses if level in _KIND_LEVELS else frozenset()


def _foreign(texts: np.ndarray, levels: dict[str, str]) -> dict[str, np.ndarray]:
    """{text: [B] bool, the rows a text relates to} for every text with nouns: a text relates to a set of
    labels when it relates to one of them (:meth:`LexicalWitness.related` is an "or" over labels)."""
    names, row_of = np.unique(np.asarray(texts).astype(str), return_inverse=True)
    senses = [_label_senses(str(t), levels.get(str(t))) for t in names]
    out = {}
    for t in names:
        found = nouns(str(t))
        if found and found[0]:
            out[str(t)] = np.array([bool(r[0]) and _relates(found, *r) for r in senses])[row_of]
    return out


def absence_samples(
    feats: np.ndarray,
    texts: np.ndarray,
    owner: np.ndarray,
    levels: dict[str, str] | None = None,
    lexical: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """(scores [S], present [S] bool) over the bank's rows (``feats`` [B, D] L2-normalised, ``texts`` [B],
    ``owner`` [B] instance index per row); ``levels`` maps a text to its label level, so that
    supercategory texts are left out and category texts define look-alikes (None: every text is a sample
    and look-alikes are the instances sharing the text). ``lexical``: only the samples whose text the
    :class:`LexicalWitness` of the labels left in relates to nothing (the lexical cut's samples)."""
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
    if lexical:
        relates = _foreign(texts, levels)
        has_nouns = np.array([bool(_label_senses(str(t), levels.get(str(t)))[0]) for t in texts])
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
        if not (unseen.any() and rest.any()):
            continue
        for keep, is_present in ((unseen, True), (rest, False)):
            # Foreign: the text has nouns, some label left in has nouns, and the text relates to none.
            if lexical and (t not in relates or relates[t][keep].any() or not has_nouns[keep].any()):
                continue
            scores.append(float(row[keep].max()))
            present.append(is_present)
    return np.asarray(scores, np.float64), np.asarray(present, bool)


def calibrate_absence(
    feats: np.ndarray,
    texts: np.ndarray,
    owner: np.ndarray,
    levels: dict[str, str] | None = None,
) -> dict[str, Any] | None:
    """The absence cut on the bank's best score, with its balanced accuracy and AUROC on the samples of
    :func:`absence_samples`, and the cut for a phrase the lexical witness relates to nothing
    (``lexical_threshold``, on the lexically foreign samples); None when either kind of sample is missing (one
    kind of thing in the scene)."""
    scores, present = absence_samples(feats, texts, owner, levels)
    if present.all() or not present.any():
        return None
    thr = calibrate_threshold(scores, present)
    lex, lex_present = absence_samples(feats, texts, owner, levels, lexical=True)
    both = lex_present.any() and not lex_present.all()
    lexical = calibrate_threshold(lex, lex_present).threshold if both else thr.threshold
    return {
        "threshold": thr.threshold,
        "lexical_threshold": max(thr.threshold, lexical),
        "n_lexical_present": int(lex_present.sum()),
        "n_lexical_absent": int((~lex_present).sum()),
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
