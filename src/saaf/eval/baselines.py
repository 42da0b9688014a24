"""The methods that the evaluation compares on the same tracks and features.

- ``saaf``: the run's own language field and space, queried through ``saaf.query.LanguageField``.
- ``langsplat``: LangSplat-style — a reconstruction-only autoencoder with unit-length 3-D codes
  (``RUN/autoencoder_langsplat``), a field trained on per-frame targets (``RUN/field_langsplat``); at query
  time the rendered codes are decoded back to D dimensions and scored with LangSplat's relevancy against the
  canonical phrases.
- ``raw``: no compression — the query's D-dim text feature against each track's best-frame image feature
  (cosine in D); its masks are the instance regions of the SaaF field's rendering (each pixel labelled with
  the prototype its rendered code is closest to), since raw features live on tracks, not on pixels.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np
import torch
from scipy import ndimage

from saaf.arrays import l2_normalise
from saaf.autoencoder.calibrate import calibration_stage
from saaf.features.stage import read_image_features
from saaf.io import read_torch
from saaf.pipeline import Run, StageResult

CANONICAL_PHRASES = ("object", "things", "stuff", "texture")
# LangSplat's relevancy temperature and its mask threshold on the min-max normalised relevancy map.
RELEVANCY_TEMPERATURE = 10.0
LANGSPLAT_MASK_THRESHOLD = 0.4
# LangSplat smooths relevancy with a 30-px box filter on ~1000-px images; we keep that fraction of the width.
LANGSPLAT_SMOOTH_FRACTION = 30 / 1000


def stage_config(run: Run, stage: str) -> dict[str, Any]:
    """The config dict a finished stage of ``run`` ran with (from its manifest); a space's includes the
    settings of its calibration stage."""
    run.require(stage)
    config = dict(run.manifest(stage)["config"])
    calibrated = run.manifest(calibration_stage(stage))
    if stage.startswith("autoencoder") and calibrated is not None:
        config.update(calibrated["config"])
    return config


# The training-budget fields a baseline copies from the run's own autoencoder config; the rest (code size,
# scorer, loss weights) are the baseline variant's own defaults.
SPACE_BUDGET = ("epochs", "lr", "batch_size", "seed", "prototype", "criterion")


def derived_config(
    run: Run, stage: str, cls: type, keep: tuple[str, ...] | None = None, **changes: Any
) -> Any:
    """The config ``stage`` ran with in ``run`` (only the ``keep`` fields, or all), as ``cls``, with
    ``changes`` applied.

    Baselines and ablations derive from the run's own configs so that they train as long and at the same
    resolution as the method they are compared with.
    """
    names = {f.name for f in dataclasses.fields(cls)}
    if keep is not None:
        names &= set(keep)
    kw = {k: v for k, v in stage_config(run, stage).items() if k in names}
    kw.update(changes)
    return cls(**kw)


def train_space_and_field(
    run: Run,
    space_name: str,
    field_name: str,
    space_changes: dict[str, Any],
    field_changes: dict[str, Any],
    space_keep: tuple[str, ...] | None = None,
) -> list[StageResult]:
    """Train (or skip when unchanged) an extra autoencoder ``space_name`` and field ``field_name``."""
    from saaf.autoencoder import AutoencoderConfig, run_autoencoder
    from saaf.calibration import CalibrationConfig, run_calibration
    from saaf.field import FieldConfig, run_field

    results = []
    if space_name != "autoencoder":
        cfg = derived_config(
            run, "autoencoder", AutoencoderConfig, space_keep, out_name=space_name, **space_changes
        )
        results.append(run_autoencoder(run, cfg))
        cal = derived_config(run, "autoencoder", CalibrationConfig, space_keep, autoencoder=space_name)
        results.append(run_calibration(run, cal))
    fcfg = derived_config(
        run, "field", FieldConfig, out_name=field_name, autoencoder=space_name, **field_changes
    )
    results.append(run_field(run, fcfg))
    return results


def ensure_langsplat(run: Run) -> list[StageResult]:
    """The LangSplat-style space and field of ``run`` (trained when missing or out of date)."""
    return train_space_and_field(
        run,
        "autoencoder_langsplat",
        "field_langsplat",
        {"variant": "langsplat"},
        {"targets": "per-frame"},
        space_keep=SPACE_BUDGET,
    )


class FieldRenderer:
    """Renders a field's per-Gaussian features into any scene view (frozen splat geometry)."""

    def __init__(self, run: Run, field_name: str) -> None:
        from saaf.field import load_splat

        self.gaussians = load_splat(run.require("splat"))
        self.features = read_torch(run.require(field_name) / "language.pt")["features"].float()

    def render(self, camera) -> tuple[np.ndarray, np.ndarray]:
        """(features [H, W, d] float32, alpha [H, W] float32) of ``camera``'s view."""
        from saaf.field import render_features

        with torch.no_grad():
            feats, alpha = render_features(self.gaussians, self.features, camera)
        return _np(feats), _np(alpha)


def _np(x: Any) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, np.float32)


def relevancy(feats: np.ndarray, query: np.ndarray, canon: np.ndarray) -> np.ndarray:
    """LangSplat's relevancy: ``min_c softmax(T * [s_q, s_c])[0]`` per row.

    feats [P, D] (decoded, normalised here), query [D], canon [C, D] -> [P] in (0, 1).
    """
    f = l2_normalise(feats)
    sq = f @ l2_normalise(query)
    sc = f @ l2_normalise(canon).T
    # softmax over the pair (s_q, s_c) taken at s_q equals sigmoid(T * (s_q - s_c)).
    return (1.0 / (1.0 + np.exp(-RELEVANCY_TEMPERATURE * (sq[:, None] - sc)))).min(axis=1)


def langsplat_mask(rel: np.ndarray) -> np.ndarray:
    """LangSplat's mask from a [H, W] relevancy map: box-smooth (half and half), min-max to [-1, 1],
    clip to [0, 1], threshold 0.4."""
    k = max(3, round(LANGSPLAT_SMOOTH_FRACTION * rel.shape[1]))
    smooth = 0.5 * (ndimage.uniform_filter(rel, size=k, mode="nearest") + rel)
    out = (smooth - smooth.min()) / (smooth.max() - smooth.min() + 1e-9)
    out = np.clip(out * 2.0 - 1.0, 0.0, 1.0)
    return out > LANGSPLAT_MASK_THRESHOLD


class LangSplatMethod:
    """Query-time side of the LangSplat-style baseline: decode rendered codes, score relevancy."""

    def __init__(self, run: Run, canon_feats: np.ndarray) -> None:
        from saaf.autoencoder import Space

        self.space = Space.load(run.require("autoencoder_langsplat"))
        self.renderer = FieldRenderer(run, "field_langsplat")
        self.canon = canon_feats

    def decode_view(self, camera) -> tuple[np.ndarray, float]:
        """Decoded features [H, W, D] of a view and the seconds the decoding took."""
        codes, _ = self.renderer.render(camera)
        h, w, d = codes.shape
        t0 = time.perf_counter()
        dec = np.asarray(_np(self.space.decode(codes.reshape(-1, d))))
        return dec.reshape(h, w, -1), time.perf_counter() - t0

    def score(self, decoded: np.ndarray, text_feat: np.ndarray) -> np.ndarray:
        """Relevancy map [H, W] of one query over a decoded view [H, W, D]."""
        h, w, dim = decoded.shape
        return relevancy(decoded.reshape(-1, dim), text_feat, self.canon).reshape(h, w)


class RawFeatureMethod:
    """Cosine in D between the query's text feature and each track's best-frame image feature."""

    def __init__(self, run: Run) -> None:
        from saaf.tracks import TrackSet

        image = read_image_features(run.require("features"))
        tracks = TrackSet.load(run.require("tracks"))
        rows = []
        ids = []
        for t in tracks.tracks:
            sel = np.flatnonzero((image["track_ids"] == t.id) & (image["frame_idx"] == t.best_frame))
            if sel.size == 0:  # a track without a best-frame feature row cannot be retrieved
                continue
            rows.append(image["feats"][sel[0]])
            ids.append(t.id)
        self.track_ids = np.asarray(ids, np.int64)
        self.feats = l2_normalise(np.asarray(rows, np.float32))

    def cosines(self, text_feats: np.ndarray) -> np.ndarray:
        """[Q, T] cosine of each query text feature [Q, D] to each track feature."""
        return l2_normalise(np.atleast_2d(text_feats)) @ self.feats.T


def instance_regions(
    codes: np.ndarray,
    alpha: np.ndarray,
    prototypes: np.ndarray,
    track_ids: np.ndarray,
    tau: float,
    min_alpha: float = 0.5,
) -> np.ndarray:
    """[H, W] track id per pixel from a rendered code map [H, W, d]: the prototype [T, d] it points at most,
    where that cosine exceeds ``tau`` and the splat is opaque (``alpha > min_alpha``); 0 elsewhere."""
    h, w, d = codes.shape
    cos = l2_normalise(codes.reshape(-1, d)) @ l2_normalise(prototypes).T
    best = cos.argmax(axis=1)
    keep = (cos.max(axis=1) > tau) & (alpha.reshape(-1) > min_alpha)
    return np.where(keep, track_ids[best], 0).reshape(h, w)
