"""A trained feature space: the autoencoder, its per-instance prototypes and its calibrated scorers.

``Space.load(RUN/autoencoder)`` restores what ``run_autoencoder`` wrote (docs/DESIGN.md §5):
``model.pt``, ``prototypes.npz``, ``history.json`` and the calibration stage's ``calibration.json``.
:meth:`Space.ambiguity` scores query codes under the active scorer; the decision on them (the scorer's
threshold, or the scorer fused with the label bank's witness) is saaf.calibration.decision.Decision, the
one place that decides.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from saaf.autoencoder.calibrate import calibration_stage
from saaf.autoencoder.model import Autoencoder, ModelConfig
from saaf.autoencoder.scorers import AmbiguityScorer, make_scorer, prototype_cosines
from saaf.errors import SaafError
from saaf.io import read_json, read_npz, read_torch, write_json, write_npz, write_torch


@dataclass
class Prototypes:
    """Per-instance codes: ``track_ids [T]``, ``codes [T, d]`` (best-frame image feature's code) and
    ``mean_codes [T, d]`` (mean code of the instance's image features)."""

    track_ids: np.ndarray
    codes: np.ndarray
    mean_codes: np.ndarray


@dataclass
class TrainedModel:
    """What training decides and a space folder saves beside the calibration: ``model.pt`` (the weights,
    the model config, the variant and the training ``config``) and ``prototypes.npz``; ``history.json``
    is written beside them when given (docs/DESIGN.md §5)."""

    model: Autoencoder
    variant: str
    prototypes: Prototypes
    config: dict[str, Any] = field(default_factory=dict)

    def save(self, out_dir: str | Path, history: dict[str, Any] | None = None) -> None:
        out = Path(out_dir)
        write_torch(
            out / "model.pt",
            {
                "state_dict": self.model.state_dict(),
                "model_config": self.model.config.to_dict(),
                "variant": self.variant,
                "config": self.config,
            },
        )
        p = self.prototypes
        write_npz(out / "prototypes.npz", track_ids=p.track_ids, codes=p.codes, mean_codes=p.mean_codes)
        if history is not None:
            write_json(out / "history.json", history)

    def encode(self, feats: np.ndarray) -> np.ndarray:
        """Codes ``[N, d]`` of features ``[N, D]``: what the field trains on, which needs no calibration."""
        with torch.no_grad():
            return self.model.encode(torch.as_tensor(np.asarray(feats, np.float32))).numpy()

    @classmethod
    def load(cls, path: str | Path) -> TrainedModel:
        """The trained model of a space folder (the model in eval mode)."""
        path = Path(path)
        if not path.is_dir():
            raise SaafError(path, "autoencoder folder not found; run 'saaf autoencoder RUN' first")
        ckpt = read_torch(path / "model.pt")
        model = Autoencoder(ModelConfig.from_dict(ckpt["model_config"]))
        model.load_state_dict(ckpt["state_dict"])
        z = read_npz(path / "prototypes.npz")
        protos = Prototypes(z["track_ids"], z["codes"], z.get("mean_codes", z["codes"]))
        return cls(model.eval(), ckpt["variant"], protos, ckpt.get("config") or {})


class Space:
    """A :class:`TrainedModel` (encoder/decoder, variant, prototypes, training config) plus its calibrated
    ambiguity and retrieval thresholds."""

    def __init__(self, trained: TrainedModel, calibration: dict[str, Any]) -> None:
        self.model = trained.model.eval()
        self.variant = trained.variant
        self.prototypes = trained.prototypes
        self.config = trained.config
        self.calibration = calibration
        self.calibration_path: Path | None = None  # set by load(): where errors about thresholds point
        self._scorers: dict[str, AmbiguityScorer] = {}
        self.scorer = self.scorer_named(calibration["scorer"])

    @property
    def trained(self) -> TrainedModel:
        """What this space saves besides its calibration."""
        return TrainedModel(self.model, self.variant, self.prototypes, self.config)

    @property
    def code_dim(self) -> int:
        return self.model.config.code_dim

    @property
    def in_dim(self) -> int:
        return self.model.config.in_dim

    @property
    def reference_codes(self) -> np.ndarray:
        """Prototype codes ``[T, d]`` the scorers and retrieval compare against (best frame or mean)."""
        if self.calibration.get("prototype", "best_frame") == "mean":
            return self.prototypes.mean_codes
        return self.prototypes.codes

    @property
    def tau(self) -> float:
        """Retrieval threshold on ``cos(q, e)`` for pixels and Gaussians (calibration.json ``tau``)."""
        try:
            return float(self.calibration["tau"]["threshold"])
        except (KeyError, TypeError, ValueError) as e:
            where = self.calibration_path or "calibration.json"
            raise SaafError(where, f"has no retrieval threshold tau ({e})") from None

    @property
    def threshold(self) -> float:
        """The active scorer's ambiguity threshold (``score > threshold`` = ambiguous)."""
        if self.scorer.threshold is None:
            where = self.calibration_path or "calibration.json"
            raise SaafError(where, f"scorer {self.scorer.name!r} has no calibrated threshold")
        return float(self.scorer.threshold.threshold)

    def scorer_named(self, name: str) -> AmbiguityScorer:
        """One of the calibrated scorers stored with the model (all four are calibrated at training)."""
        if name not in self._scorers:
            states = self.calibration.get("scorers", {})
            if name not in states:
                raise SaafError("calibration.json", f"no calibrated scorer {name!r} (have {sorted(states)})")
            self._scorers[name] = make_scorer(name, self.reference_codes, self.tau, state=states[name])
        return self._scorers[name]

    def use_scorer(self, name: str, threshold: float | None = None) -> None:
        """Switch the active scorer, optionally overriding its threshold by hand."""
        self.scorer = self.scorer_named(name)
        if threshold is not None:
            self.scorer.set_threshold(threshold)

    def _run(self, fn, x: Any) -> Any:
        is_np = not isinstance(x, torch.Tensor)
        t = torch.as_tensor(np.asarray(x, np.float32)) if is_np else x.float()
        squeeze = t.ndim == 1
        if squeeze:
            t = t[None]
        with torch.no_grad():
            out = fn(t.to(next(self.model.parameters()).device)).cpu()
        if squeeze:
            out = out[0]
        return out.numpy() if is_np else out

    def encode(self, feats: Any) -> Any:
        """``feats [N, D]`` (numpy or torch) -> ``codes [N, d]`` of the same kind."""
        return self._run(self.model.encode, feats)

    def decode(self, codes: Any) -> Any:
        """``codes [N, d]`` -> reconstructed features ``[N, D]`` (LangSplat-style querying decodes)."""
        return self._run(self.model.decode, codes)

    def similarity(self, codes: Any) -> np.ndarray:
        """Cosine of codes ``[N, d]`` to every instance prototype -> ``[N, T]`` (columns: track_ids)."""
        return prototype_cosines(codes, self.reference_codes)

    def ambiguity(self, codes: Any) -> np.ndarray:
        """Ambiguity score ``[N]`` float64 of codes ``[N, d]`` (or one code ``[d]``) under the active
        scorer (higher = more ambiguous); saaf.calibration.decision.Decision decides on it."""
        return np.asarray(self.scorer.score(codes), np.float64)

    def save(self, out_dir: str | Path, history: dict[str, Any] | None = None) -> None:
        """The model (model.pt, prototypes.npz, history.json) and its calibration.json, in one folder."""
        self.trained.save(out_dir, history)
        self.save_calibration(out_dir)

    def save_calibration(self, out_dir: str | Path) -> None:
        cal = dict(self.calibration)
        cal["scorers"] = {**cal.get("scorers", {}), **{k: s.state() for k, s in self._scorers.items()}}
        write_json(Path(out_dir) / "calibration.json", cal)

    @classmethod
    def load(cls, path: str | Path, calibration: str | Path | None = None) -> Space:
        """Load ``RUN/autoencoder`` or another run_autoencoder folder (``autoencoder_langsplat``), with the
        calibration of the folder ``calibration`` when given, else of its calibration stage
        (``RUN/calibration``, ``RUN/calibration_langsplat``) or, in a folder written by ``save``, its own."""
        path = Path(path)
        trained = TrainedModel.load(path)
        own = path / "calibration.json"
        if calibration is not None:
            cal_path = Path(calibration) / "calibration.json"
        elif own.is_file():
            cal_path = own
        else:
            cal_path = path.parent / calibration_stage(path.name) / "calibration.json"
        if not cal_path.is_file():
            raise SaafError(cal_path, "the space is not calibrated; run 'saaf calibration RUN' first")
        calibration = read_json(cal_path)
        if not isinstance(calibration, dict) or not isinstance(calibration.get("scorer"), str):
            raise SaafError(cal_path, "holds no 'scorer': rerun 'saaf calibration RUN --force'")
        space = cls(trained, calibration)
        space.calibration_path = cal_path
        return space
