"""The offline labeller of the offline preset: it reads ground truth (the tracker never does) and is a
simulator of the VLM, so labels.json says ``simulated: true``.

A track's dominant ground-truth object gives the names; WordNet adds synonyms, colour words and hypernyms;
the scene gives supercategories. A leaky track still gets its dominant object's labels, as a VLM shown a
mostly-apple collage would answer "apple". Background counts in that vote (``saaf.scene.truth.dominant_id``:
id 0, ids without an entry and kind-"background" instances pooled): a track that covers the table with a
lemon on it is a background surface, named after a background instance of scene.json where one holds most
of its background pixels ("wooden table"), else with generic background labels, never "lemon".

``mislabel`` simulates a labeller that errs: a seeded share of the tracks also gets another object's
specific labels, to measure that the space and the label bank stay right when that happens.
"""

from __future__ import annotations

import hashlib
import logging
import re
import warnings

import numpy as np

from saaf.errors import SaafError
from saaf.labels.base import Label, Labeller, TrackViews, dedupe
from saaf.scene.truth import dominant_id, object_ids

log = logging.getLogger(__name__)

# Noun senses that name tangible things; the first such sense is the object's (``mug.n.01`` is "mugful").
_CONCRETE = {"noun.artifact", "noun.food", "noun.plant", "noun.animal", "noun.object", "noun.substance"}
# Hypernyms too abstract to be a label anyone would query.
_TOO_ABSTRACT = {
    "entity", "physical_entity", "abstraction", "object", "whole", "matter", "unit", "causal_agent",
    "living_thing", "organism", "instrumentality", "artifact", "physical_object", "part", "relation",
    "solid", "substance", "natural_object", "plant_part", "plant_organ", "reproductive_structure",
}  # fmt: skip
_MAX_HYPERNYM_DEPTH = 4
# What a VLM says of a bare surface it cannot name: shared by every such track, so never specific.
BACKGROUND_LABELS = (
    "background", "the background", "surface", "a surface", "background surface", "part of the room",
    "plain surface", "backdrop",
)  # fmt: skip
MISLABEL_TARGETS = ("background", "any")
# Words that end the noun phrase after "<container> of" in a description ("a box of cereal with a ...").
_PHRASE_ENDS = {"with", "and", "on", "in", "for", "from", "by", "at", "near", "under", "beside", "or"}
# WordNet's lexicographer file of foods and drinks: what a container named after its contents holds is a
# sense in it, and the contents' classes are its hypernyms inside it ("wine" -> "alcohol" -> "beverage"),
# up to where WordNet leaves it for noun.Tops ("food, nutrient") or noun.substance ("liquid"), which
# name no drink in particular.
_FOOD = "noun.food"
_CONTAINER = "container.n.01"
_COLOUR = "color.n.01"


def _plural(word: str) -> str:
    # English plural of the last word, by the regular rules only (WordNet has no pluraliser).
    head, _, last = word.rpartition(" ")
    if last.endswith(("s", "x", "z", "ch", "sh")):
        last += "es"
    elif last.endswith("y") and last[-2:-1] not in "aeiou":
        last = last[:-1] + "ies"
    else:
        last += "s"
    return f"{head} {last}".strip()


def _article(word: str) -> str:
    return ("an " if word[:1].lower() in "aeiou" else "a ") + word


def _phrase(lemma: str) -> str:
    return lemma.replace("_", " ")


class WordNetLexicon:
    """Synonyms, colour words and hypernyms from WordNet (Debian wordnet-base via nltk)."""

    def __init__(self) -> None:
        from saaf.labels.wordnet import wordnet

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.wn = wordnet()

    def _senses(self, name: str) -> list:
        name = name.strip().replace(" ", "_")
        return self.wn.synsets(name, pos="n") if name else []

    def noun_synset(self, names: list[str], anchors: list[str] = ()):
        """The noun sense of the first of ``names`` that WordNet knows, or None.

        With ``anchors`` (the scene's supercategories) the sense must have one of them among its
        hypernyms ("duck" under "toy" is none of WordNet's ducks: None); without, or when WordNet knows no
        anchor, the first concrete sense (``mug.n.01`` is "mugful", ``mug.n.04`` the drinking vessel).
        """
        anchor_senses = {a for name in anchors for a in self._senses(name)}
        for name in names:
            senses = self._senses(name)
            if anchor_senses:
                fits = [s for s in senses if anchor_senses & set(s.closure(lambda x: x.hypernyms()))]
                if fits:
                    return fits[0]
                continue
            concrete = [s for s in senses if s.lexname() in _CONCRETE]
            if concrete or senses:
                return (concrete or senses)[0]
        return None

    def synonyms(self, names: list[str], anchors: list[str] = ()) -> list[str]:
        """Lemmas of ``noun_synset(names, anchors)``."""
        s = self.noun_synset(names, anchors)
        return [_phrase(n) for n in s.lemma_names()] if s is not None else []

    def hypernyms(self, names: list[str], anchors: list[str] = ()) -> list[str]:
        """Hypernyms of ``noun_synset(names, anchors)`` (else of the first anchor WordNet knows, itself
        included) over all paths up, nearest first and by name within a level, abstract ones dropped."""
        s = self.noun_synset(names, anchors)
        level = [] if s is None else sorted(s.hypernyms() + s.instance_hypernyms(), key=lambda x: x.name())
        if s is None:
            level = next(([a] for name in anchors for a in self._senses(name)[:1]), [])
        out, seen = [], set()
        for _ in range(_MAX_HYPERNYM_DEPTH):
            nxt = []
            for h in level:
                if h in seen:
                    continue
                seen.add(h)
                # Only each synset's head lemma: later ones are often odd ("green goods" for produce).
                if h.lemma_names()[0].lower() not in _TOO_ABSTRACT:
                    out.append(_phrase(h.lemma_names()[0]))
                nxt += h.hypernyms() + h.instance_hypernyms()
            level = sorted(set(nxt) - seen, key=lambda x: x.name())
        return out

    def is_container(self, names: list[str], anchors: list[str] = ()) -> bool:
        """Whether ``noun_synset(names, anchors)`` is a container in WordNet (bottle, can, carton, mug)."""
        s = self.noun_synset(names, anchors)
        if s is None:
            return False
        return s.name() == _CONTAINER or any(
            h.name() == _CONTAINER for h in s.closure(lambda x: x.hypernyms())
        )

    def food_sense(self, phrase: str):
        """The sense of ``phrase`` that WordNet files under foods and drinks, or None.

        None too where a colour sense comes first ("green" is a colour before it is greens, "white"
        before egg white; "wine" is a drink before it is a colour). Of several food senses the one the
        phrase heads is taken ("cereal": cereal.n.03, breakfast food, over grain.n.02 that lists
        "cereal" third), else the first.
        """
        colour = self.wn.synset(_COLOUR)
        key = phrase.strip().replace(" ", "_").lower()
        food = []
        for s in self._senses(phrase):
            if s.lexname() == _FOOD:
                food.append(s)
            elif not food and colour in s.closure(lambda x: x.hypernyms()):
                return None
        own = [s for s in food if s.lemma_names()[0].lower() == key]
        return (own or food or [None])[0]

    def food_classes(self, sense) -> list[str]:
        """The classes of a food or drink: its hypernyms inside WordNet's food file, nearest first, each
        with its synonyms ("alcohol", "alcoholic drink", "alcoholic beverage"; "beverage", "drink"), at
        most 3 a class. A synonym WordNet also knows as an adjective is dropped ("drinkable", "potable",
        "intoxicant": a VLM says "a drink", not "a potable")."""
        out, seen = [], set()
        level = [h for h in sense.hypernyms() if h.lexname() == _FOOD]
        for _ in range(_MAX_HYPERNYM_DEPTH):
            nxt = []
            for h in sorted(level, key=lambda x: x.name()):
                if h in seen:
                    continue
                seen.add(h)
                names = [n for n in h.lemma_names() if not self.wn.synsets(n, pos="a")] or h.lemma_names()[:1]
                out += [_phrase(n) for n in names[:3]]
                nxt += [x for x in h.hypernyms() if x.lexname() == _FOOD]
            level = nxt
        return list(dict.fromkeys(out))

    def colour_words(self, colour: str) -> list[str]:
        """The colour and its near-synonyms from its first adjective sense (red -> crimson, scarlet, ...)."""
        if not colour:
            return []
        # A compound colour unknown to WordNet ("light grey") takes the senses of its last word.
        senses = self.wn.synsets(colour.replace(" ", "_"), pos="a") or self.wn.synsets(
            colour.split()[-1], pos="a"
        )
        words = [colour] + ([_phrase(n) for n in senses[0].lemma_names()] if senses else [])
        return list(dict.fromkeys(w for w in words if "-" not in w))[:5]


def shape_words(aabb: np.ndarray | None, scene_volumes: list[float]) -> list[str]:
    """Coarse shape and size words from a ground-truth box (scene.json carries no shape field).

    aabb: [2, 3] min/max corner in metres (z up in synthetic scenes); ``scene_volumes``: box volumes of
    the scene's objects, to call an object small or large relative to the others.
    """
    if aabb is None:
        return []
    ext = np.maximum(np.asarray(aabb, float)[1] - np.asarray(aabb, float)[0], 1e-6)
    xy, z = sorted(ext[:2]), ext[2]
    words = []
    if max(ext) / min(ext) < 1.35:
        words += ["round", "compact"]
    elif z > 1.5 * xy[1]:
        words += ["tall", "upright"]
    elif z < 0.4 * xy[0]:
        words += ["flat", "low"]
    elif xy[1] > 1.8 * xy[0]:
        words += ["elongated", "long"]
    else:
        words += ["boxy"]
    if scene_volumes:
        vol, med = float(np.prod(ext)), float(np.median(scene_volumes))
        if vol < 0.5 * med:
            words.append("small")
        elif vol > 2.0 * med:
            words.append("large")
    return words


def cap_per_level(labels: list[Label], limit: int) -> list[Label]:
    """At most ``limit`` labels, taken round-robin over the levels so that every level keeps some."""
    if len(labels) <= limit:
        return labels
    by_level: dict[str, list[Label]] = {}
    for lab in labels:
        by_level.setdefault(lab.level, []).append(lab)
    keep: set[int] = set()
    queues = [list(q) for q in by_level.values()]
    while len(keep) < limit and any(queues):
        for q in queues:
            if q and len(keep) < limit:
                keep.add(id(q.pop(0)))
    return [lab for lab in labels if id(lab) in keep]


class OfflineLabeller(Labeller):
    """Labels from the track's dominant ground-truth object, expanded with WordNet: ~50-100 per object.

    max_labels:      cap per instance (the paper asks its VLM for about 100).
    mislabel:        share of the eligible tracks that also get another object's specific labels (the
                     object's name, "a <name>", "the <name>"), drawn per track from ``mislabel_seed``.
    mislabel_target: "background" (only background tracks are mislabelled) or "any" (every track).
    contents:        a container named after what it holds also gets its contents ("a bottle of wine")
                     and their WordNet classes ("alcoholic beverage", "drink"): ``contents_of``. False
                     gives the labels from before this rule.
    """

    name = "offline"
    simulated = True

    def __init__(
        self,
        max_labels: int = 100,
        mislabel: float = 0.0,
        mislabel_target: str = "background",
        mislabel_seed: int = 0,
        contents: bool = True,
    ) -> None:
        if not 0.0 <= float(mislabel) <= 1.0:
            raise SaafError("mislabel", f"must be a share in [0, 1], got {mislabel}")
        if mislabel_target not in MISLABEL_TARGETS:
            raise SaafError(
                "mislabel_target", f"{mislabel_target!r}: choose one of {', '.join(MISLABEL_TARGETS)}"
            )
        self.max_labels = int(max_labels)
        self.mislabel = float(mislabel)
        self.mislabel_target = mislabel_target
        self.mislabel_seed = int(mislabel_seed)
        self.contents = bool(contents)
        self.mislabelled: dict[int, list[str]] = {}  # track id -> the wrong texts it was given
        self.lex = WordNetLexicon()
        self._counts: dict[int, tuple[object, dict[int, int]]] = {}  # track id -> (scene, counts)

    def pixel_counts(self, views: TrackViews) -> dict[int, int]:
        """{ground-truth id: pixels under the track's masks}, summed over its views, background included."""
        # kind() and label() both need them: read each track's instance maps once.
        hit = self._counts.get(views.track_id)
        if hit is not None and hit[0] is views.scene:
            return hit[1]
        counts: dict[int, int] = {}
        for f in views.areas:
            ids, c = np.unique(views.scene.load_instance(f)[views.mask(f)], return_counts=True)
            for i, n in zip(ids.tolist(), c.tolist(), strict=True):
                counts[i] = counts.get(i, 0) + n
        self._counts[views.track_id] = (views.scene, counts)
        return counts

    def dominant_object(self, views: TrackViews) -> tuple[int | None, float]:
        """(the object that holds most of the track's pixels, background counted, and its share), or
        (None, background share) for a track that is mostly background."""
        gt, share = dominant_id(self.pixel_counts(views), object_ids(views.scene))
        return (gt or None), share

    def background_instance(self, views: TrackViews):
        """The kind-"background" instance of scene.json holding most of the track's background pixels, when
        it holds more of them than unnamed background (id 0, ids without an entry); else None."""
        scene = views.scene
        counts = self.pixel_counts(views)
        named = {i.id: counts.get(i.id, 0) for i in scene.instances if i.kind == "background"}
        named = {i: n for i, n in named.items() if n > 0}
        if not named:
            return None
        best = max(named, key=lambda i: (named[i], -i))
        objects = object_ids(scene)
        unnamed = sum(n for i, n in counts.items() if i not in objects and i not in named)
        return scene.instance(best) if named[best] > unnamed else None

    def kind(self, views: TrackViews) -> str:
        if views.kind == "background":  # the tracker's word: a background track never gets object labels
            return "background"
        return "object" if self.dominant_object(views)[0] is not None else "background"

    def label(self, views: TrackViews) -> list[Label]:
        scene = views.scene
        gt_id = None if self.kind(views) == "background" else self.dominant_object(views)[0]
        inst = scene.instance(gt_id) if gt_id is not None else self.background_instance(views)
        if inst is None:
            labels = [Label(t, "supercategory") for t in BACKGROUND_LABELS]
        else:
            volumes = [
                float(np.prod(np.asarray(o.aabb_world)[1] - np.asarray(o.aabb_world)[0]))
                for o in scene.instances
                if o.aabb_world is not None and o.kind == inst.kind
            ]
            shapes = shape_words(inst.aabb_world, volumes)
            labels = cap_per_level(self.labels_for(inst, shapes), self.max_labels)
        return dedupe(labels + self._wrong_labels(views, gt_id))

    def _wrong_labels(self, views: TrackViews, own: int | None) -> list[Label]:
        """Another object's specific labels for a seeded ``mislabel`` share of the eligible tracks."""
        if self.mislabel <= 0 or (self.mislabel_target == "background" and own is not None):
            return []
        h = hashlib.sha1(f"mislabel|{self.mislabel_seed}|{views.track_id}".encode()).digest()
        rng = np.random.default_rng(int.from_bytes(h[:8], "little"))
        donors = sorted(i for i in object_ids(views.scene) if i != own)
        if rng.random() >= self.mislabel or not donors:
            return []
        donor = views.scene.instance(donors[int(rng.integers(len(donors)))])
        name = donor.label or donor.category
        wrong = [Label(t, "specific") for t in (name, _article(name), f"the {name}")]
        self.mislabelled[views.track_id] = [lab.text for lab in wrong]
        log.warning(
            "track %d: deliberately mislabelled %r (mislabel=%.2f)", views.track_id, name, self.mislabel
        )
        return wrong

    def contents_of(self, inst, heads: list[str]) -> tuple[str, object] | None:
        """What a container named after its contents holds: (the contents as the scene names them, their
        WordNet food sense), or None.

        ``heads``: the category and its synonyms. The category must be a WordNet container (bottle, can,
        carton, box, mug). The name is then read as a compound whose head is one of ``heads`` and whose
        modifier, the object's colour words left out, ends in a food or drink
        (``WordNetLexicon.food_sense``; the longest such ending: "orange juice" before "juice"): "wine
        bottle", "blue soda can". Else the description's "<head> of <contents>" ("a white carton of
        milk"). A name only a colour or a material qualifies ("red mug", "glass jar") names no contents.
        """
        if not self.lex.is_container([inst.category or inst.label], list(inst.supercategories)):
            return None
        heads = sorted({h.lower() for h in heads if h}, key=lambda h: (-len(h.split()), h))
        colour = set(re.split(r"[\s-]+", (inst.color or "").lower()))
        name = (inst.label or "").lower().split()
        words = re.findall(r"[a-z]+(?:-[a-z]+)*", (inst.description or "").lower())
        phrases = []
        for head in heads:
            h = head.split()
            if len(name) > len(h) and name[-len(h) :] == h:
                phrases.append([w for w in name[: -len(h)] if w not in colour])
        for head in heads:
            h = head.split()
            for k in range(len(words) - len(h)):
                if words[k : k + len(h)] == h and words[k + len(h)] == "of":
                    rest = words[k + len(h) + 1 :]
                    stop = next((j for j, w in enumerate(rest) if w in _PHRASE_ENDS), len(rest))
                    phrases.append(rest[:stop])
        for mod in phrases:
            for k in range(len(mod)):
                sense = self.lex.food_sense(" ".join(mod[k:]))
                if sense is not None:
                    return " ".join(mod[k:]), sense
        return None

    def contents_labels(self, inst, heads: list[str]) -> list[Label]:
        """The labels ``contents_of`` adds: the contents ("wine", "a bottle of wine", "the bottle of
        wine") and their classes ("alcoholic beverage", "drink"): look-alike
        containers of different drinks share "drink" and stay apart on "wine".

        The contents are a category-level label, not a specific one: like "apple" for the red apple,
        they name a kind that look-alikes may share (two soda cans both hold soda), never "this very
        object" (the name stays the specific label, and tracks sharing one are fragments of one object
        to the label stage). The classes are supercategory-level.
        """
        found = self.contents_of(inst, heads) if self.contents else None
        if found is None:
            return []
        contents, sense = found
        kind = [contents]
        for h in heads[:2]:
            kind += [f"a {h} of {contents}", f"the {h} of {contents}"]
        # The classes stand bare: "a bottle of alcohol" would be shared and worded like "a bottle of
        # wine", so that a query for one container by its contents reads as close to a shared text as to
        # its own (bottles_styled, fast preset, both seeds: paraphrase SaaF 0.768 -> 0.797, AUROC 0.773
        # -> 0.791 without those phrases).
        shared = self.lex.food_classes(sense)
        return [Label(t, "category") for t in kind] + [Label(t, "supercategory") for t in shared]

    def labels_for(self, inst, shapes: list[str]) -> list[Label]:
        """Every label of one ground-truth instance, most specific first."""
        name = inst.label or inst.category
        cat = inst.category or name
        colours = self.lex.colour_words(inst.color)
        anchors = list(inst.supercategories)
        cat_syns = list(dict.fromkeys([cat] + self.lex.synonyms([cat], anchors)))[:4]
        # The full name first where WordNet has it ("loaf of bread"), else the category.
        supers = list(dict.fromkeys(anchors + self.lex.hypernyms([name, cat], anchors)))
        supers = [s for s in supers if s.lower() not in {c.lower() for c in cat_syns}]

        specific = [name, _article(name), f"the {name}"]
        if inst.description:
            bare = inst.description.split(" ", 1)[-1] if inst.description.split()[0] in ("a", "an") else ""
            specific += [inst.description] + ([bare, f"the {bare}"] if bare else [])
        specific += [f"{c} {s}" for c in colours for s in cat_syns[:2]]
        specific += [f"{shape} {name}" for shape in shapes[:2]]
        specific.append(f"a photo of {_article(name)}")
        if inst.kind == "object":
            specific.append(f"{name} on the table")

        attribute = []
        for c in colours[:4]:
            attribute += [c, f"{c} object", f"something {c}", f"a {c} thing"]
        for shape in shapes:
            attribute += [shape, f"{shape} object", f"something {shape}"]
        if inst.color and shapes:
            attribute.append(f"{shapes[0]} {inst.color} object")
        contents = self.contents_labels(inst, cat_syns)
        # Colour or shape with a broad class ("red fruit", "round fruit"): ambiguous among look-alikes.
        for s in supers[:3]:
            attribute += [f"{inst.color} {s}"] if inst.color else []
            attribute += [f"{shapes[0]} {s}"] if shapes else []

        category = []
        for s in cat_syns:
            category += [
                s,
                _article(s),
                f"the {s}",
                _plural(s),
                f"some {_plural(s)}",
                f"a photo of {_article(s)}",
            ]
            if inst.kind == "object":
                category.append(f"{_article(s)} on the table")
        category += [lab.text for lab in contents if lab.level == "category"]

        supercategory = []
        for s in supers:
            supercategory += [s, f"some kind of {s}", f"a type of {s}", f"a kind of {s}", f"{s} item"]
            if inst.kind == "object":
                supercategory.append(f"{s} on the table")
        supercategory += [lab.text for lab in contents if lab.level == "supercategory"]
        if inst.kind == "object":
            supercategory += ["object", "thing", "something on the table"]
        else:
            supercategory += ["background", "surface", "part of the room"]

        # A name that is also the category ("lemon") is a category label: look-alikes may share it.
        generic = {t.lower() for t in category}
        specific = [t for t in specific if t.lower() not in generic]
        labels = (
            [Label(t, "specific") for t in specific]
            + [Label(t, "attribute") for t in attribute]
            + [Label(t, "category") for t in category]
            + [Label(t, "supercategory") for t in supercategory]
        )
        return dedupe(labels)
