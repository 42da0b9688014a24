"""Where candidates are, in 3-D: what each stands on, what it is next to, left / right and near / far in the
asked view, and how big it is; the words a question uses to tell look-alikes apart, and a reply's spatial
words resolved back onto the candidates.

Everything is read from the language field itself: an instance's box and Gaussians are those of its
closed-set query (``LanguageField.query_instance``), a surface is a background track (labels.json kind
"background": table, shelf, counter, floor), and "on" is the surface with the most Gaussians in a band
just under the object's box (saaf.query.boxes.support_of), else the nearest surface below it
(:func:`support_beneath`: a box from the Gaussians, ``--box gaussians``, or from a track that sees only an
object's upper part can stop short of its bottom). Scenes written with
the background as id 0 have no surface tracks: their questions and replies use the other relations only.
"""

from __future__ import annotations

import re
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

from saaf.query.boxes import (
    SUPPORT_ABOVE,
    SUPPORT_MARGIN,
    SUPPORT_MIN_POINTS,
    box_volume,
    cosine_to,
    nearest_other,
    support_of,
    to_camera,
)

# Reply words, each a superlative over the remaining candidates: (key along which, pick the max?).
SUPERLATIVES: dict[str, tuple[str, bool]] = {
    **dict.fromkeys(("left", "leftmost"), ("x", False)),
    **dict.fromkeys(("right", "rightmost"), ("x", True)),
    **dict.fromkeys(("nearest", "closest", "nearer", "closer", "front"), ("depth", False)),
    **dict.fromkeys(("farthest", "furthest", "farther", "further", "back", "behind"), ("depth", True)),
    **dict.fromkeys(("biggest", "largest", "bigger", "larger", "big", "large"), ("volume", True)),
    **dict.fromkeys(("smallest", "smaller", "small", "little", "tiny"), ("volume", False)),
    **dict.fromkeys(("top", "upper", "higher", "highest"), ("z", True)),
    **dict.fromkeys(("bottom", "lower", "lowest"), ("z", False)),
}
MIDDLE = {"middle", "center", "centre"}
# Words that introduce a reference object ("the one by the sink", "next to the lemon").
_REFERENCE = re.compile(r"\b(?:next to|by|beside|near to|near|close to)\b\s+(?:the\s+|a\s+|an\s+)?(.+)$")
_SELF = {"me", "you", "us", "camera", "robot"}
# Words with no choice in them inside a spatial reply.
SPATIAL_FILLER = {"on", "of", "in", "at", "to", "from", "most", "side", "one", "ones", "the", "a", "an"}
# A neighbour farther than this (metres, centre to centre) is not "next to" anything.
NEXT_TO_MAX = 0.4
# Volumes within this ratio of the biggest (smallest) tie for "the biggest" ("the smallest"): look-alikes of
# one make (three soda cans) differ in their fitted boxes by noise, and picking among them by it would
# answer with a coin toss; the reply is asked again about those instead.
SIZE_TIE = 1.25
# Ordinal words, 1-based ("first" = 1); the question's positions and a reply's numbers both use them.
ORDINAL_WORDS = (
    "first second third fourth fifth sixth seventh eighth ninth tenth eleventh twelfth thirteenth "
    "fourteenth fifteenth sixteenth seventeenth eighteenth nineteenth twentieth"
).split()
# A Gaussian below this opacity is no part of a surface (the Locator's own cut).
_MIN_OPACITY = 0.1


def ordinal_word(k: int) -> str:
    """The ordinal of ``k`` >= 1 in words up to twentieth, then as digits ("21st", "22nd", "111th")."""
    if 1 <= k <= len(ORDINAL_WORDS):
        return ORDINAL_WORDS[k - 1]
    suffix = "th" if 10 <= k % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(k % 10, "th")
    return f"{k}{suffix}"


def support_beneath(box: np.ndarray, surfaces: dict[int, np.ndarray]) -> int | None:
    """The surface nearest below a box whose bottom may sit well above the object's (a selection that
    holds only an object's upper part): of ``surfaces`` {id: Gaussian centres [M, 3]}, the one whose
    centres within the box's footprint (widened by SUPPORT_MARGIN) and not above its bottom reach highest
    (their 90th percentile height, so a few strays do not decide); a table under a bottle beats the floor
    under the table. None when no surface has SUPPORT_MIN_POINTS there."""
    lo, hi = np.asarray(box[0], np.float64), np.asarray(box[1], np.float64)
    best, best_top = None, -np.inf
    for sid, pts in surfaces.items():
        if len(pts) == 0:
            continue
        under = (
            np.all(pts[:, :2] >= lo[:2] - SUPPORT_MARGIN, axis=1)
            & np.all(pts[:, :2] <= hi[:2] + SUPPORT_MARGIN, axis=1)
            & (pts[:, 2] <= lo[2] + SUPPORT_ABOVE)
        )
        if int(under.sum()) < SUPPORT_MIN_POINTS:
            continue
        top = float(np.percentile(pts[under, 2], 90))
        if top > best_top:
            best, best_top = int(sid), top
    return best


@dataclass
class Place:
    """One located instance: its box [2, 3] and centre [3] in world coordinates, its volume (m³), the
    surface (a background track id) it stands on, and its Gaussians' centres [M, 3]."""

    track_id: int
    box: np.ndarray | None
    centre: np.ndarray | None
    volume: float
    support: int | None
    points: np.ndarray


class Places:
    """Per-track places of a language field, located on first use and kept (the field is frozen)."""

    def __init__(self, field: Any) -> None:
        self.field = field
        self._raw: dict[int, tuple[np.ndarray | None, np.ndarray | None, np.ndarray]] = {}
        self._places: dict[int, Place] = {}
        self._surface_points: dict[int, np.ndarray] = {}
        self._means = np.asarray(field.gaussians["means"].numpy(), np.float64)

    def _locate(self, track_id: int) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray]:
        if track_id not in self._raw:
            res = self.field.query_instance(track_id)
            pts = self._means[np.asarray(res.gaussians, np.int64)]
            self._raw[track_id] = (res.box, res.centroid, pts)
        return self._raw[track_id]

    def _surface(self, track_id: int) -> np.ndarray:
        """Centres [M, 3] of every Gaussian of a surface above the retrieval threshold, all its clusters:
        a room's floor or a long counter falls apart into pieces, and the instance query keeps only the
        biggest, so an object on another piece would stand on nothing."""
        if track_id not in self._surface_points:
            f = self.field
            feats = np.asarray(f.features.detach().float().numpy(), np.float32)
            opac = np.asarray(f.gaussians["opacities"].numpy()).reshape(-1)
            keep = (cosine_to(feats, f.prototype(track_id)) > f.tau) & (opac > _MIN_OPACITY)
            self._surface_points[track_id] = self._means[keep]
        return self._surface_points[track_id]

    @property
    def surfaces(self) -> list[int]:
        return sorted(int(t) for t in self.field.background_tracks)

    def objects(self) -> list[int]:
        return [int(t) for t in self.field.track_ids if int(t) not in self.field.background_tracks]

    def get(self, track_id: int) -> Place:
        track_id = int(track_id)
        if track_id not in self._places:
            box, centre, pts = self._locate(track_id)
            support = None
            if box is not None and track_id not in self.field.background_tracks:
                surfaces = {s: self._surface(s) for s in self.surfaces if s != track_id}
                support = support_of(box, surfaces)
                if support is None:
                    support = support_beneath(box, surfaces)
            vol = 0.0 if box is None else box_volume(box)
            self._places[track_id] = Place(track_id, box, centre, vol, support, pts)
        return self._places[track_id]

    def surface_name(self, track_id: int) -> str:
        """A surface's short name for "on the ...": its category-level label ("table"), else its most
        specific one without an article (a labeller's specific text may read "a light wooden table")."""
        labels = self.field.labels.get(int(track_id), [])
        for lab in labels:
            if lab.get("level") == "category" and lab.get("text"):
                return str(lab["text"])
        name = str(self.field.names[int(track_id)])
        return re.sub(r"^(?:the|a|an)\s+", "", name, flags=re.IGNORECASE)

    def names(self) -> dict[int, str]:
        """Track id -> the name a question and a reply use: surfaces by their short name, objects by their
        most specific label."""
        out = {int(t): str(n) for t, n in self.field.names.items()}
        for s in self.surfaces:
            out[s] = self.surface_name(s)
        return out

    def key(self, track_id: int, along: str, w2c: np.ndarray) -> float:
        """The value ``along`` ("x": right in the image, x / z as the query model's view words read it,
        so a near object and a far one are ordered as the user sees them; "depth": distance from the
        camera; "volume"; "z": height) of a track's place in the camera ``w2c``."""
        p = self.get(track_id)
        if p.centre is None:
            return float("nan")
        if along == "volume":
            return p.volume
        if along == "z":
            return float(p.centre[2])
        c = to_camera(w2c, p.centre[None])[0]
        return float(c[0] / max(c[2], 1e-6)) if along == "x" else float(np.linalg.norm(c))

    def neighbour(self, track_id: int, exclude: set[int]) -> int | None:
        """The nearest object (not in ``exclude``, not a surface) within NEXT_TO_MAX of ``track_id``."""
        p = self.get(track_id)
        if p.centre is None:
            return None
        others = {}
        for t in self.objects():
            if t == track_id or t in exclude:
                continue
            c = self.get(t).centre
            if c is not None:
                others[t] = c
        best, dist = nearest_other(p.centre, others)
        return best if dist <= NEXT_TO_MAX else None


_SHARED_LOCK = threading.Lock()


def places_for(field: Any) -> Places:
    """The one :class:`Places` of ``field``, shared by every dialogue on it (a server opens one dialogue a
    session; each would otherwise locate every instance again).

    Kept on the field itself: a WeakKeyDictionary whose value (the Places) holds its key (the field) keeps
    every field alive for good, so a server's evicted runs were never freed; field -> Places -> field is a
    cycle the garbage collector frees with the field."""
    with _SHARED_LOCK:
        places = getattr(field, "_shared_places", None)
        if places is None:
            places = Places(field)
            field._shared_places = places
        return places


def _order_words(n: int) -> list[str]:
    if n == 2:
        return ["on the left", "on the right"]
    if n == 3:
        return ["on the left", "in the middle", "on the right"]
    return [f"{ordinal_word(k + 1)} from the left" for k in range(n)]


def distinguish(places: Places, track_ids: list[int], names: dict[int, str], w2c: np.ndarray) -> list[str]:
    """A phrase per candidate that, with its name, tells it from the others ("" where the name does):
    the surface it stands on when the candidates stand on different ones; then, among those still alike
    (same name, same surface), the object each is next to when those differ, else left to right in the
    camera ``w2c``."""
    details = [""] * len(track_ids)
    sup = [places.get(t).support for t in track_ids]
    if len({s for s in sup}) > 1:
        for k, s in enumerate(sup):
            if s is not None:
                details[k] = f"on the {names[s]}"
    groups: dict[tuple[str, int | None], list[int]] = {}
    for k, t in enumerate(track_ids):
        groups.setdefault((names[t], sup[k]), []).append(k)
    cand = set(int(t) for t in track_ids)
    for ks in groups.values():
        if len(ks) < 2:
            continue
        refs = [places.neighbour(track_ids[k], cand) for k in ks]
        if None not in refs and len(set(refs)) == len(refs):
            for k, r in zip(ks, refs, strict=True):
                details[k] = " ".join(filter(None, [details[k], f"next to the {names[r]}"]))
            continue
        xs = [places.key(track_ids[k], "x", w2c) for k in ks]
        for word, k in zip(
            _order_words(len(ks)), [ks[i] for i in np.argsort(xs, kind="stable")], strict=True
        ):
            details[k] = " ".join(filter(None, [details[k], word]))
    return details


@dataclass
class SpatialReply:
    """The spatial part of a reply: superlatives in the order said, a surface word, a reference phrase,
    and the words left over (colour, category...)."""

    superlatives: list[tuple[str, bool]]
    middle: bool
    surface_words: list[str]
    reference: str | None
    nearest_self: bool
    rest: list[str]

    @property
    def any(self) -> bool:
        return bool(
            self.superlatives or self.middle or self.surface_words or self.reference or self.nearest_self
        )


def parse_reply(text: str, surface_names: list[str], filler: set[str]) -> SpatialReply:
    """Split a reply into its spatial words and the rest (``surface_names``: the names of the surfaces a
    reply may name; ``filler``: words that carry no choice)."""
    low = " ".join(re.findall(r"[a-z0-9]+", text.lower()))
    reference = None
    nearest_self = False
    m = _REFERENCE.search(low)
    if m:
        ref_words = [w for w in m.group(1).split() if w not in filler and w not in SPATIAL_FILLER]
        low = low[: m.start()]
        if ref_words and set(ref_words) <= _SELF:
            nearest_self = True
        elif ref_words:
            reference = " ".join(ref_words)
    # A surface is named by its head noun ("counter"); its other words ("kitchen", "light wooden") count
    # only beside that noun, so "the light one" is a colour, not the light wooden table.
    said = set(low.split())
    surf_words = {w for n in surface_names if n.split() and n.split()[-1] in said for w in n.split()}
    sup, middle, surfaces, rest = [], False, [], []
    for w in low.split():
        if w in SUPERLATIVES:
            sup.append(SUPERLATIVES[w])
        elif w in MIDDLE:
            middle = True
        elif w in surf_words:
            surfaces.append(w)
        elif w not in filler and w not in SPATIAL_FILLER and w not in _SELF:
            rest.append(w)
    return SpatialReply(sup, middle, surfaces, reference, nearest_self, rest)


def resolve(
    places: Places,
    track_ids: list[int],
    reply: SpatialReply,
    names: dict[int, str],
    w2c: np.ndarray,
    reference_id: int | None = None,
) -> list[int]:
    """Indices into ``track_ids`` that the spatial ``reply`` leaves: those on the named surface, the one
    nearest the reference object ``reference_id``, then each superlative in turn (a superlative keeps the
    best, all of them where several tie, for size within SIZE_TIE: a reply that tells them apart by nothing
    picks none; "middle" the median left to right)."""
    keep = list(range(len(track_ids)))
    if reply.surface_words:
        on = [
            k
            for k in keep
            if places.get(track_ids[k]).support is not None
            and set(reply.surface_words) <= set(names[places.get(track_ids[k]).support].split())
        ]
        keep = on
    if reference_id is not None and keep:
        ref = places.get(reference_id).centre
        if ref is not None:
            d = [
                np.inf
                if places.get(track_ids[k]).centre is None
                else np.linalg.norm(places.get(track_ids[k]).centre - ref)
                for k in keep
            ]
            keep = [keep[int(np.argmin(d))]]
    supers = list(reply.superlatives) + ([("depth", False)] if reply.nearest_self else [])
    for along, pick_max in supers:
        if len(keep) <= 1:
            break
        vals = np.array([places.key(track_ids[k], along, w2c) for k in keep])
        vals = np.where(np.isnan(vals), -np.inf if pick_max else np.inf, vals)
        best = np.max(vals) if pick_max else np.min(vals)
        near = vals == best
        if along == "volume" and np.isfinite(best) and best > 0:
            near = vals >= best / SIZE_TIE if pick_max else vals <= best * SIZE_TIE
        keep = [keep[i] for i in np.flatnonzero(near)]
    if reply.middle and len(keep) >= 3:
        xs = [places.key(track_ids[k], "x", w2c) for k in keep]
        keep = [keep[int(np.argsort(xs, kind="stable")[len(keep) // 2])]]
    return keep
