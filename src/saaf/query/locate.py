"""The locate part of a query model: from retrieval codes to a mask in a view and to Gaussians in 3D."""

from __future__ import annotations

import numpy as np
import torch

from saaf.query.boxes import Selection, cosine_to, default_voxel, locate_union


class Locator:
    """Selects pixels of a rendered feature map and the field's Gaussians with ``cos(code, feature) > tau``
    (the calibrated retrieval threshold), and boxes the dominant spatial cluster of the Gaussians."""

    def __init__(self, gaussians: dict[str, torch.Tensor], features: torch.Tensor, tau: float) -> None:
        self.tau = float(tau)
        self.means = gaussians["means"].numpy()
        self.opacities = gaussians["opacities"].numpy()
        self.features = features.detach().float().numpy()
        self.voxel = default_voxel(self.means)

    def mask(self, fmap: np.ndarray, codes: np.ndarray) -> np.ndarray:
        """[H, W] bool: the pixels of the feature map ``fmap`` [H, W, d] above tau for any of ``codes``
        [k, d] (the union over them)."""
        h, w, d = fmap.shape
        flat = fmap.reshape(-1, d)
        return np.any([cosine_to(flat, c) > self.tau for c in codes], axis=0).reshape(h, w)

    def select(self, codes: np.ndarray) -> Selection:
        """The Gaussians of ``codes`` [k, d] (union), their dominant cluster, its box and centroid."""
        return locate_union(self.means, self.features, self.opacities, codes, self.tau, self.voxel)
