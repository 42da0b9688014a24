"""Hand-made inputs for the query tests: a 3-instance scene (red apple, green apple, duck) whose text
encoder and feature space are tiny linear maps, so every expected answer follows from the construction."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from saaf.autoencoder.scorers import AmbiguityScorer, GapScorer
from saaf.io import write_png
from saaf.query import LanguageField, QueryConfig
from saaf.scene import Camera, Frame, Scene

# Word vectors of the fake text encoder; the space's encoder is the identity, so codes are these sums.
# Axis 0 = the red apple, 1 = the green apple, 2 = the duck.
WORDS = {
    "apple": np.array([0.6, 0.6, 0.0]),
    "fruit": np.array([0.5, 0.5, 0.1]),
    "red": np.array([0.9, -0.4, 0.0]),
    "crimson": np.array([0.8, -0.3, 0.1]),
    "green": np.array([-0.4, 0.9, 0.0]),
    "duck": np.array([0.0, 0.0, 1.0]),
    "yellow": np.array([0.1, 0.0, 0.8]),
    "toy": np.array([0.0, 0.1, 0.7]),
}
CENTRES = {1: np.array([0.1, 0.0, 0.04]), 2: np.array([-0.1, 0.0, 0.04]), 3: np.array([0.0, 0.15, 0.05])}
LABELS = {
    1: [{"text": "red apple", "level": "specific"}, {"text": "apple", "level": "category"}],
    2: [{"text": "green apple", "level": "specific"}, {"text": "apple", "level": "category"}],
    3: [{"text": "yellow duck", "level": "specific"}, {"text": "toy", "level": "category"}],
}


class FakeEncoder:
    """Sums the vectors of known words and L2-normalises (unknown words add nothing)."""

    name = "fake"
    dim = 3
    simulated = True

    def __init__(self) -> None:
        self.calls = 0

    def encode_texts(self, texts: list[str]) -> np.ndarray:
        self.calls += 1
        out = []
        for t in texts:
            v = sum((WORDS.get(w, np.zeros(3)) for w in t.lower().split()), np.zeros(3))
            out.append(v / max(np.linalg.norm(v), 1e-12))
        return np.asarray(out, np.float32)


@dataclass
class FakePrototypes:
    track_ids: np.ndarray
    codes: np.ndarray


class ScorerSpace:
    """What a query model reads of a space besides its encoder: one scorer (``self.scorer``, a real
    AmbiguityScorer with its threshold set) and tau; no calibration.json."""

    tau = 0.8
    calibration: dict = {}
    scorer: AmbiguityScorer

    @property
    def threshold(self) -> float:
        return self.scorer.threshold.threshold

    def scorer_named(self, name: str) -> AmbiguityScorer:
        assert name == self.scorer.name
        return self.scorer

    def ambiguity(self, codes) -> np.ndarray:
        return np.asarray(self.scorer.score(codes), np.float64)


def gap_scorer(prototypes: np.ndarray, threshold: float) -> GapScorer:
    """The real gap scorer (minus the gap between the best and second-best prototype cosine), its
    threshold set by hand."""
    s = GapScorer(prototypes)
    s.set_threshold(threshold)
    return s


class FakeSpace(ScorerSpace):
    """Identity encoder; ambiguity by the gap scorer, ambiguous above -0.3."""

    code_dim = 3
    variant = "saaf"

    def __init__(self) -> None:
        self.prototypes = FakePrototypes(np.array([1, 2, 3]), np.eye(3, dtype=np.float32))
        self.reference_codes = self.prototypes.codes
        self.scorer = gap_scorer(self.reference_codes, -0.3)

    def encode(self, feats):
        return np.asarray(feats, np.float32)


def fake_gaussians(seed: int = 0, per_object: int = 300, strays: int = 20) -> dict[str, torch.Tensor]:
    """Gaussian clouds of radius 3 cm around each object centre with that object's code as feature, plus
    ``strays`` red-apple Gaussians scattered 0.5 m away (the spatial cluster step must drop them)."""
    rng = np.random.default_rng(seed)
    means, feats = [], []
    for tid, c in CENTRES.items():
        d = rng.normal(size=(per_object, 3))
        means.append(c + 0.03 * d / np.linalg.norm(d, axis=1, keepdims=True))
        feats.append(np.tile(np.eye(3)[tid - 1], (per_object, 1)) + rng.normal(0, 0.05, (per_object, 3)))
    means.append(np.array([0.6, 0.6, 0.0]) + rng.uniform(-0.1, 0.1, (strays, 3)))
    feats.append(np.tile(np.eye(3)[0], (strays, 1)))
    return {
        **splats_at(np.concatenate(means)),
        "features": torch.tensor(np.concatenate(feats), dtype=torch.float32),
    }


def splats_at(means: np.ndarray) -> dict[str, torch.Tensor]:
    """Small (1 cm), unrotated, nearly opaque Gaussians at ``means`` [N, 3]: a fake field's splat."""
    n = len(means)
    return {
        "means": torch.tensor(means, dtype=torch.float32),
        "quats": torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
        "scales": torch.full((n, 3), 0.01),
        "opacities": torch.full((n,), 0.9),
    }


def fake_scene(root: Path, views: int = 2, size: tuple[int, int] = (32, 24)) -> Scene:
    """A scene of ``views`` cameras looking at the origin from 0.6 m, with flat grey images on disk."""
    w, h = size
    frames = []
    for i in range(views):
        ang = 2 * np.pi * i / views
        eye = np.array([0.6 * np.cos(ang), 0.6 * np.sin(ang), 0.3])
        fwd = -eye / np.linalg.norm(eye)
        right = np.cross(fwd, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        c2w = np.eye(4)
        c2w[:3, :3] = np.stack([right, down, fwd], axis=1)
        c2w[:3, 3] = eye
        K = Camera.intrinsics(w, w, w / 2, h / 2)
        cam = Camera(K=K, w2c=np.linalg.inv(c2w), width=w, height=h)
        path = root / f"frame_{i:03d}.png"
        write_png(path, np.full((h, w, 3), 128, np.uint8))
        frames.append(Frame(index=i, name=path.name, image_path=path, camera=cam))
    return Scene(root=root, frames=frames, source_format="test")


def fake_field(
    root: Path, background_tracks: tuple[int, ...] = (), config: QueryConfig | None = None, **kw
) -> LanguageField:
    """The fake scene's query model, its decision calibrated in memory (LanguageField.assemble)."""
    gs = fake_gaussians(**kw)
    feats = gs.pop("features")
    return LanguageField.assemble(
        scene=fake_scene(root),
        gaussians=gs,
        features=feats,
        space=FakeSpace(),
        encoder=FakeEncoder(),
        labels=LABELS,
        config=config,
        background_tracks=background_tracks,
    )
