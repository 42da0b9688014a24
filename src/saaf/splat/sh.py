"""Real spherical harmonics up to degree 3, evaluated in PyTorch (the 3DGS / gsplat basis and signs)."""

from __future__ import annotations

import torch
from torch import Tensor

C0 = 0.28209479177387814
C1 = 0.4886025119029199
C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)


def num_sh_bases(degree: int) -> int:
    """(degree + 1)^2 coefficients per colour channel."""
    return (degree + 1) ** 2


def sh_basis(degree: int, dirs: Tensor) -> Tensor:
    """The real SH basis [..., (degree+1)^2] at the directions ``dirs`` [..., 3] (normalised here)."""
    d = torch.nn.functional.normalize(dirs, dim=-1)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    b = [torch.full_like(x, C0), -C1 * y, C1 * z, -C1 * x]
    if degree > 1:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        b += [C2[0] * xy, C2[1] * yz, C2[2] * (2.0 * zz - xx - yy), C2[3] * xz, C2[4] * (xx - yy)]
        if degree > 2:
            b += [
                C3[0] * y * (3 * xx - yy),
                C3[1] * xy * z,
                C3[2] * y * (4 * zz - xx - yy),
                C3[3] * z * (2 * zz - 3 * xx - 3 * yy),
                C3[4] * x * (4 * zz - xx - yy),
                C3[5] * z * (xx - yy),
                C3[6] * x * (xx - 3 * yy),
            ]
    return torch.stack(b, dim=-1)


def eval_sh(degree: int, coeffs: Tensor, dirs: Tensor) -> Tensor:
    """Colours from SH coefficients.

    Args: coeffs [..., K, 3] with K >= (degree+1)^2, dirs [..., 3] viewing directions (normalised here).
    Returns [..., 3] = sum_k basis_k(dir) * coeffs_k + 0.5, clamped at 0 (gsplat's convention).

    Degree > 0 weighs the coefficients by one basis tensor [..., K] and sums: the backward is one
    [..., K, 3] product instead of one full-size zero-filled gradient per sliced coefficient.
    """
    if degree < 0 or degree > 3:
        raise ValueError(f"sh degree must be 0..3, got {degree}")
    if degree == 0:
        return torch.clamp_min(C0 * coeffs[..., 0, :] + 0.5, 0.0)
    k = num_sh_bases(degree)
    out = (sh_basis(degree, dirs)[..., None] * coeffs[..., :k, :]).sum(-2)
    return torch.clamp_min(out + 0.5, 0.0)


def rgb_to_sh0(rgb: Tensor) -> Tensor:
    """DC coefficient whose colour is ``rgb`` (inverse of the degree-0 part of :func:`eval_sh`)."""
    return (rgb - 0.5) / C0
