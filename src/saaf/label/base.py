"""The labeller interface: one instance (a track and its views) -> text labels with ambiguity levels."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from saaf.errors import SaafError

LEVELS = ("specific", "attribute", "category", "supercategory")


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
    """

    track_id: int
    areas: dict[int, int]
    mask: Callable[[int], np.ndarray]
    image: Callable[[int], np.ndarray]
    scene: object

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
