"""The ``tracks/`` artifacts: a ``TrackSet`` of ``Track`` records over per-frame id maps
(docs/ARTIFACTS.md)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from saaf.errors import SaafError
from saaf.io import read_json, read_npz, write_json, write_npz

# What a track is (tracks.json "kind"; the labeller reads the same two words, saaf.labels.base.KINDS).
TRACK_KINDS = ("object", "background")


@dataclass
class Track:
    """One tracked instance: its mask area (pixels) per frame, best frame and the top-k frames.

    kind: "object", or "background" for a background surface (table top, floor, wall; see
    ``TracksConfig.background``). tracks.json written before kinds existed reads as "object".
    """

    id: int
    areas: dict[int, int]
    best_frame: int
    top_frames: list[int]
    num_frames: int
    kind: str = "object"

    def to_json(self) -> dict[str, Any]:
        # asdict keeps the fields' order, so tracks.json reads as it always did; JSON keys are strings.
        return {**asdict(self), "areas": {str(k): int(v) for k, v in sorted(self.areas.items())}}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Track:
        return cls(
            id=int(d["id"]),
            areas={int(k): int(v) for k, v in d["areas"].items()},
            best_frame=int(d["best_frame"]),
            top_frames=[int(x) for x in d["top_frames"]],
            num_frames=int(d["num_frames"]),
            kind=_read_kind(d.get("kind", "object"), int(d["id"])),
        )


def _read_kind(kind: Any, track_id: int) -> str:
    if kind not in TRACK_KINDS:
        raise SaafError("tracks.json", f"track {track_id}: kind must be one of {TRACK_KINDS}, got {kind!r}")
    return str(kind)


class TrackSet:
    """Per-frame track-id maps plus per-track statistics (``RUN/tracks``)."""

    def __init__(
        self,
        id_maps: dict[int, np.ndarray],
        tracks: list[Track],
        backend: str,
        metrics: dict[str, Any] | None = None,
    ) -> None:
        self._maps = id_maps
        self.tracks = tracks
        self.backend = backend
        self.metrics = metrics

    @property
    def frames(self) -> list[int]:
        """Scene indices of the tracked frames, ascending."""
        return sorted(self._maps)

    @property
    def ids(self) -> list[int]:
        return [t.id for t in self.tracks]

    @property
    def object_ids(self) -> list[int]:
        """Ids of the tracks of kind "object"."""
        return [t.id for t in self.tracks if t.kind == "object"]

    @property
    def background_ids(self) -> list[int]:
        """Ids of the tracks marked as background surfaces."""
        return [t.id for t in self.tracks if t.kind == "background"]

    def kind(self, track_id: int) -> str:
        """ "object" or "background" (a table top, floor or wall)."""
        return self.track(track_id).kind

    def track(self, track_id: int) -> Track:
        for t in self.tracks:
            if t.id == track_id:
                return t
        raise SaafError("tracks.json", f"no track with id {track_id}")

    def id_map(self, frame_index: int) -> np.ndarray:
        """[H, W] int32 track id per pixel (0 = no track) of a tracked frame."""
        if frame_index not in self._maps:
            raise SaafError("tracks", f"frame {frame_index} was not tracked (tracked: {self.frames})")
        return self._maps[frame_index].astype(np.int32)

    def mask(self, track_id: int, frame_index: int) -> np.ndarray:
        """[H, W] bool mask of one track in one frame (all False where it is not seen)."""
        return self.id_map(frame_index) == track_id

    @classmethod
    def from_maps(
        cls,
        id_maps: dict[int, np.ndarray],
        backend: str,
        top_k: int = 5,
        kinds: dict[int, str] | None = None,
    ) -> TrackSet:
        """Statistics from id maps: areas per frame, best frame (largest area) and top-k frames;
        ``kinds`` {track id: "object" | "background"} (absent ids are objects)."""
        kinds = kinds or {}
        areas: dict[int, dict[int, int]] = {}
        for f in sorted(id_maps):
            ids, counts = np.unique(id_maps[f], return_counts=True)
            for i, c in zip(ids, counts, strict=True):
                if i > 0:
                    areas.setdefault(int(i), {})[f] = int(c)
        tracks = []
        for tid in sorted(areas):
            a = areas[tid]
            ranked = sorted(a, key=lambda f: (-a[f], f))
            tracks.append(Track(tid, a, ranked[0], ranked[:top_k], len(a), kinds.get(tid, "object")))
        return cls(id_maps, tracks, backend)

    def save(self, out_dir: str | Path) -> None:
        out_dir = Path(out_dir)
        write_npz(
            out_dir / "masks.npz", **{f"f{f:05d}": self._maps[f].astype(np.uint16) for f in self.frames}
        )
        write_json(
            out_dir / "tracks.json",
            {
                "backend": self.backend,
                "frames": self.frames,
                "tracks": [t.to_json() for t in self.tracks],
                "metrics": self.metrics,
            },
        )

    @classmethod
    def load(cls, directory: str | Path) -> TrackSet:
        directory = Path(directory)
        meta = read_json(directory / "tracks.json")
        arrays = read_npz(directory / "masks.npz")
        maps = {int(k[1:]): v for k, v in arrays.items()}
        missing = set(meta["frames"]) - set(maps)
        if missing:
            raise SaafError(directory / "masks.npz", f"no masks for tracked frames {sorted(missing)}")
        tracks = [Track.from_json(t) for t in meta["tracks"]]
        return cls(maps, tracks, meta["backend"], meta.get("metrics"))


def track_areas(maps: dict[int, np.ndarray]) -> dict[int, dict[int, int]]:
    """{track id: {frame: pixels}} of the ids > 0 in ``maps``."""
    areas: dict[int, dict[int, int]] = {}
    for f, m in maps.items():
        ids, counts = np.unique(m, return_counts=True)
        for i, c in zip(ids, counts, strict=True):
            if i > 0:
                areas.setdefault(int(i), {})[f] = int(c)
    return areas


def renumber(
    maps: dict[int, np.ndarray], areas: dict[int, dict[int, int]], keep: list[int], order: list[int]
) -> tuple[dict[int, np.ndarray], dict[int, int]]:
    """New maps with the ``keep`` ids renumbered 1..T by first appearance in ``order`` (others 0), and
    {old id: new id}."""
    rank = {f: k for k, f in enumerate(order)}
    first = {t: min(rank.get(f, len(rank)) for f in areas[t]) for t in keep}
    new_ids = {t: k + 1 for k, t in enumerate(sorted(keep, key=lambda t: (first[t], t)))}
    lut = np.zeros(max(areas, default=0) + 1, np.int32)
    for t, n in new_ids.items():
        lut[t] = n
    return {f: lut[m] for f, m in maps.items()}, new_ids
