"""The labeller interface: one instance (a track and its views) -> text labels with ambiguity levels."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from saaf.errors import SaafError
from saaf.io import read_json

LEVELS = ("specific", "attribute", "category", "supercategory")
# What a track is: an object, or a background surface (table, floor, wall). tracks.json may say so per
# track ("kind", absent = object); labels.json records the labeller's answer per instance.
KINDS = ("object", "background")


@dataclass(frozen=True)
class Label:
    """A text label; ``level`` is one of LEVELS (most specific first)."""

    text: str
    level: str

    def __post_init__(self) -> None:
        if self.level not in LEVELS:
            raise SaafError("label", f"unknown level '{self.level}' (levels: {', '.join(LEVELS)})")

    def to_json(self) -> dict[str, str]:
        return {"text": self.text, "level": self.level}


@dataclass
class TrackViews:
    """What a labeller may see of one instance.

    track_id:  the track's id.
    areas:     {scene frame index: mask pixels}, train frames only.
    mask:      frame index -> [H, W] bool mask of the track.
    image:     frame index -> [H, W, 3] uint8 RGB frame.
    scene:     the Scene (the offline labeller reads its ground truth; the VLM labeller does not).
    kind:      the tracker's kind of the track (tracks.json ``kind``; "object" when it says nothing).
    """

    track_id: int
    areas: dict[int, int]
    mask: Callable[[int], np.ndarray]
    image: Callable[[int], np.ndarray]
    scene: object
    kind: str = "object"

    def frames_by_area(self) -> list[int]:
        """Frame indices sorted by mask area, largest first (ties by frame index)."""
        return sorted(self.areas, key=lambda f: (-self.areas[f], f))


class Labeller(ABC):
    """Produces labels for an instance; ``simulated`` is true when it reads ground truth."""

    name: str = ""
    simulated: bool = False

    @abstractmethod
    def label(self, views: TrackViews) -> list[Label]:
        """Labels of one instance, without duplicate texts."""

    def kind(self, views: TrackViews) -> str:
        """ "object" or "background" (a surface such as the table): the tracker's kind unless the labeller
        knows better. Labels of background tracks are never evidence that an object query is ambiguous."""
        return views.kind if views.kind in KINDS else "object"


def dedupe(labels: list[Label]) -> list[Label]:
    """Keep the first occurrence of each text (case- and space-insensitive)."""
    seen: set[str] = set()
    out = []
    for lab in labels:
        key = " ".join(lab.text.lower().split())
        if key and key not in seen:
            seen.add(key)
            out.append(Label(" ".join(lab.text.split()), lab.level))
    return out


def part_roots(labels: dict) -> dict[int, int]:
    """Track id -> the id of the instance it belongs to, for labels.json content: an instance with
    ``"part_of": R`` is a fragment of the one object whose root track is R (docs/ARTIFACTS.md, labels.json);
    every other track is its own root. The one resolver of ``part_of``: every consumer (the space's samples,
    the features' crops, the field's targets, ``label_owners``) maps track ids through it, so that an object
    the tracker split in two is one instance downstream. A ``part_of`` naming no instance, a chain or a
    cycle raises a SaafError."""
    ids = {int(inst["track_id"]) for inst in labels["instances"]}
    out: dict[int, int] = {}
    for inst in labels["instances"]:
        tid, root = int(inst["track_id"]), inst.get("part_of")
        if root is None:
            out.setdefault(tid, tid)
            continue
        root = int(root)
        if root not in ids or root == tid:
            raise SaafError("labels.json", f"track {tid} is part_of {root}, which is no other instance")
        out[tid] = root
    for tid, root in out.items():
        if out[root] != root:
            raise SaafError("labels.json", f"track {tid} is part_of {root}, itself part_of {out[root]}")
    return out


def label_owners(labels: dict) -> dict[str, list[int]]:
    """Text -> the tracks whose label it is, for labels.json content ``labels``, in the order met.

    Only object tracks count where any object track holds the text: a background track (instance
    ``kind`` "background"; absent = object) holding an object's label is a labeller's error or a leaky
    mask, not a second instance the text could mean, so it must not make an object query ambiguous. A text
    held by background tracks only ("surface") is owned by all of them. A fragment's labels count as its
    root's (``part_roots``): one object split into two tracks owns its name once.
    """
    roots = part_roots(labels)
    objects: dict[str, list[int]] = {}
    background: dict[str, list[int]] = {}
    for inst in labels["instances"]:
        tid = roots[int(inst["track_id"])]
        into = background if inst.get("kind", "object") == "background" else objects
        for lab in inst["labels"]:
            ids = into.setdefault(lab["text"], [])
            if tid not in ids:
                ids.append(tid)
    return {**background, **objects}


def read_labels(path: Path) -> dict[str, Any]:
    """The content of a labels.json (``path``: the file or the labels stage folder holding it), checked
    against the layout of docs/ARTIFACTS.md: every instance has an integer ``track_id`` and a list of
    ``{"text", "level"}`` labels. The one reader of labels.json; a SaafError names the file otherwise."""
    path = Path(path)
    path = path / "labels.json" if path.is_dir() else path
    data = read_json(path)
    try:
        for inst in data["instances"]:
            int(inst["track_id"])
            for lab in inst["labels"]:
                if not isinstance(lab["text"], str):
                    raise TypeError(f"label text {lab['text']!r} is not a string")
        data.setdefault("shared", {})
    except (KeyError, TypeError, ValueError) as e:
        raise SaafError(path, f"not a labels.json of the documented layout ({e})") from None
    try:
        part_roots(data)
    except (SaafError, TypeError, ValueError) as e:
        raise SaafError(path, f"bad part_of: {getattr(e, 'problem', e)}") from None
    return data


def labels_by_track(data: dict[str, Any]) -> dict[int, list[dict[str, str]]]:
    """Track id -> its labels (``[{"text", "level"}]``) of labels.json content from ``read_labels``; a
    root track (``part_roots``) also gets its fragments' labels that it lacks, after its own."""
    roots = part_roots(data)
    out = {int(inst["track_id"]): list(inst["labels"]) for inst in data["instances"]}
    for inst in data["instances"]:
        root = roots[int(inst["track_id"])]
        if root != int(inst["track_id"]):
            have = {lab["text"] for lab in out[root]}
            out[root] += [lab for lab in inst["labels"] if lab["text"] not in have]
    return out


def label_texts(data: dict[str, Any]) -> list[str]:
    """Every distinct label text of labels.json content, in first-seen order."""
    seen: dict[str, None] = {}
    for inst in data["instances"]:
        for lab in inst["labels"]:
            seen.setdefault(lab["text"], None)
    return list(seen)
