"""The *simulated* image encoder of the offline preset (docs/DESIGN.md §6). It reads ground truth and is a
development simulator, never recognition: every name, log line and artifact it touches says "simulated".

Text features are real MiniLM sentence embeddings. The image feature of a crop (frame + mask) is

    f = normalise(a * m + b * g + c * v + e * n)

- ``m``: the text embeddings of the ground-truth objects' descriptions under the mask, mixed by pixel share;
  an object whose visible area in this frame is small relative to its best frame drifts towards its
  category's embedding (occlusion, grazing views). Background pixels count too: id 0 and ids without a
  scene.json entry (other tools write table, floor and walls so) bring in the embedding of
  ``background_text`` by their share, so a table crop with a lemon on it reads as a surface, not a lemon;
- ``g``: the modality gap, one offset direction shared by all image features; it leans towards the mean
  description of the scene by ``gap_text_share`` so that non-matching image-text pairs are not orthogonal;
- ``v``: a per-object "visual" direction that texts never see (images of one object resemble each other
  more than any text resembles them), drifting towards a per-category direction like ``m``; unnamed
  background pixels bring in one background visual direction;
- ``n``: per-(frame, mask) seeded noise, the view dependence.

With the defaults, on the built-in scene: matching image-text cosine ~0.3, non-matching ~0.15-0.2, two
views of one object ~0.8-0.9 (benchmarks/features_bench.py measures them).
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

from saaf.errors import SaafError
from saaf.features.base import Crop, Encoder, l2_normalise
from saaf.features.text_cache import MINILM_DIM, TextEmbedder

log = logging.getLogger(__name__)


def _rng(*parts: object) -> np.random.Generator:
    h = hashlib.sha1("|".join(str(p) for p in parts).encode()).digest()
    return np.random.default_rng(int.from_bytes(h[:8], "little"))


def _unit(rng: np.random.Generator, dim: int) -> np.ndarray:
    v = rng.standard_normal(dim)
    return v / np.linalg.norm(v)


@dataclass
class SimulatedSettings:
    """The simulated encoder's settings (``FeaturesConfig.simulated`` overrides them by name; features.json
    records them as the encoder's options). Every number is a weight (>= 0) unless its field says otherwise.

    Attributes:
        seed: seeds the gap, visual and noise directions.
        text_weight: ``a``, weight of the mixed description embedding.
        gap_weight: ``b``, weight of the shared modality-gap offset.
        gap_text_share: cosine of the gap direction with the scene's mean description embedding.
        visual_weight: ``c``, weight of the per-object visual direction.
        noise: ``e``, weight of the per-view noise.
        full_visibility: visible area (fraction of the object's best frame) from which an object is
            described fully; below it the description drifts linearly towards the category.
        text_cache: SQLite file memoising text embeddings (default ``~/.cache/saaf/minilm_text.sqlite``).
        background_text: what unnamed background pixels look like to the text side (no scene.json entry).
    """

    seed: int = 0
    text_weight: float = 1.1
    gap_weight: float = 4.0
    gap_text_share: float = field(default=0.3, metadata={"lo": -1.0, "hi": 1.0})  # a cosine
    visual_weight: float = 3.6
    noise: float = 2.0
    full_visibility: float = field(default=0.5, metadata={"lo": None, "above": 0.0, "hi": 1.0})  # divides
    text_cache: str | None = None
    background_text: str = "a plain background surface"

    def __post_init__(self) -> None:
        from saaf.pipeline import check_fields

        check_fields(self, lambda name: f"--simulated {name}", lo=0.0)
        if self.text_cache is not None:
            self.text_cache = str(self.text_cache)
        self.background_text = str(self.background_text)

    @classmethod
    def of(cls, options: dict[str, Any]) -> SimulatedSettings:
        """The settings ``options`` name; an unknown name is one SaafError listing the known ones."""
        unknown = sorted(set(options) - {f.name for f in fields(cls)})
        if unknown:
            known = ", ".join(f.name for f in fields(cls))
            raise SaafError("--simulated", f"unknown setting(s) {', '.join(unknown)}; choose from {known}")
        return cls(**options)


class SimulatedEncoder(Encoder):
    """Simulated CLIP-like image features from ground truth, real MiniLM text features (384-d).

    scene:     the Scene whose ``instance/`` maps and ``scene.json`` descriptions are read.
    settings:  :class:`SimulatedSettings` by name (seed, weights, visibility, text cache, background text).
    """

    name = "simulated"
    dim = MINILM_DIM
    simulated = True

    def __init__(self, scene, **settings: Any) -> None:
        if not scene.instances:
            raise SaafError(scene.root, "the simulated encoder needs ground truth (scene.json instances)")
        if not scene.has_instances:
            raise SaafError(
                scene.root / "instance", "the simulated encoder needs instance maps of every frame"
            )
        self.scene = scene
        self.settings = SimulatedSettings.of(settings)
        self._texts = TextEmbedder(self.settings.text_cache)
        self._ids = [inst.id for inst in scene.instances]
        self._areas: np.ndarray | None = None  # [F, K] visible pixels of each GT object per frame
        self._obj: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}
        self._gap: np.ndarray | None = None
        self._background: tuple[np.ndarray, np.ndarray] | None = None  # (text, visual) of unnamed pixels
        self._last_map: tuple[int, np.ndarray] | None = None
        log.info("simulated encoder: image features are simulated from ground truth (not recognition)")

    def options(self) -> dict:
        return asdict(self.settings)

    def encode_texts(self, texts: list[str]) -> np.ndarray:
        """[M, 384] real MiniLM embeddings (the simulated encoder's text side is not simulated)."""
        return self._texts.embed(list(texts))

    def _prepare(self) -> None:
        if self._gap is not None:
            return
        insts = self.scene.instances
        desc = [i.description or i.label for i in insts]
        cat = [i.category or i.label for i in insts]
        t_desc = self._texts.embed(desc)
        t_cat = self._texts.embed(cat)
        for k, inst in enumerate(insts):
            v_obj = _unit(_rng(self.settings.seed, "visual", inst.id), self.dim)
            v_cat = _unit(_rng(self.settings.seed, "visual-category", cat[k]), self.dim)
            self._obj[inst.id] = (t_desc[k], t_cat[k], v_obj, v_cat)
        self._background = (
            self._texts.embed([self.settings.background_text])[0],
            _unit(_rng(self.settings.seed, "visual-background"), self.dim),
        )
        mean = t_desc.mean(axis=0)
        mean /= np.linalg.norm(mean)
        r = _unit(_rng(self.settings.seed, "gap"), self.dim)
        r -= (r @ mean) * mean
        r /= np.linalg.norm(r)
        s = float(np.clip(self.settings.gap_text_share, -1.0, 1.0))
        self._gap = s * mean + np.sqrt(1.0 - s * s) * r
        areas = np.zeros((len(self.scene.frames), len(self._ids)), np.int64)
        for f in range(len(self.scene.frames)):
            inst_map = self.scene.load_instance(f)
            counts = np.bincount(inst_map.ravel(), minlength=max(self._ids) + 1)
            areas[f] = counts[self._ids]
        self._areas = areas

    def visibility(self, frame_index: int) -> dict[int, float]:
        """Visible area of each GT object in ``frame_index`` relative to its largest-area frame."""
        self._prepare()
        best = np.maximum(self._areas.max(axis=0), 1)
        return {i: float(a) for i, a in zip(self._ids, self._areas[frame_index] / best, strict=True)}

    def _instance_map(self, f: int) -> np.ndarray:
        # Crops come frame by frame: keep the last frame's map instead of re-reading its PNG per crop.
        if self._last_map is None or self._last_map[0] != f:
            self._last_map = (f, self.scene.load_instance(f))
        return self._last_map[1]

    def encode_images(self, crops: list[Crop]) -> np.ndarray:
        """[N, 384] simulated image features; deterministic given seed, frame index and mask."""
        self._prepare()
        out = np.zeros((len(crops), self.dim), np.float64)
        for row, crop in enumerate(crops):
            out[row] = self._encode_one(crop)
        return l2_normalise(out)

    def _encode_one(self, crop: Crop) -> np.ndarray:
        st = self.settings
        f = int(crop.frame_index)
        if not 0 <= f < len(self.scene.frames):
            raise SaafError("crop", f"frame index {f} is outside the scene's {len(self.scene.frames)} frames")
        inst_map = self._instance_map(f)
        mask = np.asarray(crop.mask, bool)
        if mask.shape != inst_map.shape:
            raise SaafError("crop", f"mask {mask.shape} does not match frame {f}'s size {inst_map.shape}")
        ids, counts = np.unique(inst_map[mask], return_counts=True)
        total = max(int(counts.sum()), 1)
        # Every pixel counts: those of no scene.json instance (background id 0 and ids without an entry)
        # are the unnamed background, mixed in by their share like any object.
        named = np.isin(ids, self._ids)
        w_bg = float(counts[~named].sum()) / total
        ids, counts = ids[named], counts[named]
        vis = self.visibility(f)
        m = w_bg * self._background[0]
        v = w_bg * self._background[1]
        for i, c in zip(ids.tolist(), counts.tolist(), strict=True):
            t_desc, t_cat, v_obj, v_cat = self._obj[i]
            clarity = min(1.0, vis[i] / st.full_visibility) if st.full_visibility > 0 else 1.0
            w = c / total
            m += w * (clarity * t_desc + (1.0 - clarity) * t_cat)
            v += w * (clarity * v_obj + (1.0 - clarity) * v_cat)
        mask_key = hashlib.sha1(np.packbits(mask).tobytes()).hexdigest()
        n = _unit(_rng(st.seed, "noise", f, mask.shape, mask_key), self.dim)
        return st.text_weight * m + st.gap_weight * self._gap + st.visual_weight * v + st.noise * n
