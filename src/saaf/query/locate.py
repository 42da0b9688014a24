"""The locate part of a query model: from retrieval codes to a mask in a view and to Gaussians in 3D."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import torch

from saaf.query.boxes import Selection, axis_extents, cosine_to, default_voxel, locate_union


@dataclass(frozen=True)
class Locator:
    """Selects pixels of a rendered feature map and the field's Gaussians with ``cos(code, feature) > tau``
    (the calibrated retrieval threshold), and boxes the answer.

    ``box`` "track" (default): the box of the track the answer resolves to, from its pixels back-projected
    with depth (``track_boxes`` {track: [2, 3]}, computed at load: saaf.query.boxes.track_boxes); an answer
    without one (a surface over several tracks, a track with no depth) falls back to "gaussians": the
    dominant spatial cluster of the selected Gaussians, their centres +- ``box_sigmas`` standard deviations
    along each axis (0: the box of the centres). Box IoU (benchmarks/box_bench.py, scene depth): the room
    0.39 -> 0.86, four table tops 0.69-0.71 -> 0.96-0.98.
    """

    means: np.ndarray  # [N, 3] world
    opacities: np.ndarray  # [N] activated
    features: np.ndarray  # [N, d] the field's codes
    extents: np.ndarray  # [N, 3] each Gaussian's standard deviation along the world axes
    tau: float
    box_sigmas: float = 2.0
    box: str = "track"
    track_boxes: Mapping[int, np.ndarray] = field(default_factory=dict)
    voxel: float = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "voxel", default_voxel(self.means))

    @classmethod
    def of(
        cls,
        gaussians: dict[str, torch.Tensor],
        features: torch.Tensor,
        tau: float,
        box_sigmas: float = 2.0,
        box: str = "track",
        track_boxes: Mapping[int, np.ndarray] | None = None,
    ) -> Locator:
        """From the activated Gaussians (means, quats, scales, opacities) and their field features, and the
        tracks' geometry boxes (none: every box from the Gaussians)."""
        return cls(
            means=gaussians["means"].numpy(),
            opacities=gaussians["opacities"].numpy(),
            features=features.detach().float().numpy(),
            extents=axis_extents(gaussians["quats"].numpy(), gaussians["scales"].numpy()),
            tau=float(tau),
            box_sigmas=float(box_sigmas),
            box=box,
            track_boxes=dict(track_boxes or {}),
        )

    def mask(self, fmap: np.ndarray, codes: np.ndarray) -> np.ndarray:
        """[H, W] bool: the pixels of the feature map ``fmap`` [H, W, d] above tau for any of ``codes``
        [k, d] (the union over them)."""
        h, w, d = fmap.shape
        flat = fmap.reshape(-1, d)
        return np.any([cosine_to(flat, c) > self.tau for c in codes], axis=0).reshape(h, w)

    def select(self, codes: np.ndarray, track: int | None = None) -> Selection:
        """The Gaussians of ``codes`` [k, d] (union) and their dominant cluster; the box and centroid of
        ``track`` (the track the answer resolves to) under ``box`` "track" when it has a geometry box and
        the answer is one code, else those of the cluster."""
        sel = locate_union(
            self.means,
            self.features,
            self.opacities,
            codes,
            self.tau,
            self.voxel,
            extents=self.extents,
            box_sigmas=self.box_sigmas,
        )
        geo = self.track_boxes.get(int(track)) if track is not None and self.box == "track" else None
        if geo is None or len(np.atleast_2d(codes)) != 1:
            return sel
        return Selection(sel.indices, sel.weights, geo.copy(), geo.mean(axis=0))
