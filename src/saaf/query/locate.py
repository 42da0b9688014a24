"""The locate part of a query model: from retrieval codes to a mask in a view and to Gaussians in 3D."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from saaf.query.boxes import Selection, axis_extents, cosine_to, default_voxel, locate_union


@dataclass(frozen=True)
class Locator:
    """Selects pixels of a rendered feature map and the field's Gaussians with ``cos(code, feature) > tau``
    (the calibrated retrieval threshold), and boxes the dominant spatial cluster of the Gaussians: their
    centres +- ``box_sigmas`` standard deviations along each axis (0: the box of the centres)."""

    means: np.ndarray  # [N, 3] world
    opacities: np.ndarray  # [N] activated
    features: np.ndarray  # [N, d] the field's codes
    extents: np.ndarray  # [N, 3] each Gaussian's standard deviation along the world axes
    tau: float
    box_sigmas: float = 2.0
    voxel: float = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "voxel", default_voxel(self.means))

    @classmethod
    def of(
        cls, gaussians: dict[str, torch.Tensor], features: torch.Tensor, tau: float, box_sigmas: float = 2.0
    ) -> Locator:
        """From the activated Gaussians (means, quats, scales, opacities) and their field features."""
        return cls(
            means=gaussians["means"].numpy(),
            opacities=gaussians["opacities"].numpy(),
            features=features.detach().float().numpy(),
            extents=axis_extents(gaussians["quats"].numpy(), gaussians["scales"].numpy()),
            tau=float(tau),
            box_sigmas=float(box_sigmas),
        )

    def mask(self, fmap: np.ndarray, codes: np.ndarray) -> np.ndarray:
        """[H, W] bool: the pixels of the feature map ``fmap`` [H, W, d] above tau for any of ``codes``
        [k, d] (the union over them)."""
        h, w, d = fmap.shape
        flat = fmap.reshape(-1, d)
        return np.any([cosine_to(flat, c) > self.tau for c in codes], axis=0).reshape(h, w)

    def select(self, codes: np.ndarray) -> Selection:
        """The Gaussians of ``codes`` [k, d] (union), their dominant cluster, its box and centroid."""
        return locate_union(
            self.means,
            self.features,
            self.opacities,
            codes,
            self.tau,
            self.voxel,
            extents=self.extents,
            box_sigmas=self.box_sigmas,
        )
