"""Projection of 3D Gaussians to the image plane (shared by every CPU backend) and the pure-PyTorch
reference compositor that the C++ kernel is tested against.

Conventions follow gsplat 1.5 (``gsplat/cuda/csrc/ProjectionEWA3DGSFused.cu`` and
``RasterizeToPixels3DGSFwd.cu``): quaternions wxyz, ``viewmats`` world-to-camera in OpenCV axes, pixel
centres at +0.5, 2D covariance plus ``eps2d`` on the diagonal, an opacity-aware bounding box of at most
3.33 sigma per axis, ``alpha = min(0.999, opacity * exp(-sigma))``, Gaussians with alpha < 1/255 skipped,
and a pixel stops (exclusively) once its transmittance would fall to 1e-4 or below.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

ALPHA_THRESHOLD = 1.0 / 255.0
# gsplat 1.5.3 clamps at 0.999 (the 3DGS paper's code at 0.99); parity with gsplat decides.
ALPHA_MAX = 0.999
T_STOP = 1e-4
EXTEND_SIGMA = 3.33
TILE_SIZE = 16


def quat_to_rotmat(quats: Tensor) -> Tensor:
    """Rotation matrices [..., 3, 3] of quaternions [..., 4] (wxyz, normalised here)."""
    w, x, y, z = F.normalize(quats, dim=-1).unbind(-1)
    R = torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    )
    return R.reshape(quats.shape[:-1] + (3, 3))


@dataclass(frozen=True)
class Cameras:
    """C pinhole cameras and the projection's culling rules: what every backend's EWA projection takes
    besides the Gaussians (the defaults are gsplat's ``rasterization`` defaults).

    Attributes:
        viewmats: [C, 4, 4] world-to-camera, OpenCV axes.
        Ks: [C, 3, 3] pixel intrinsics (pixel centres at +0.5).
        width, height: image size in pixels.
        near_plane, far_plane: Gaussians with camera z outside (near, far) are culled.
        eps2d: added to the 2D covariance's diagonal (0.3 px^2, the low-pass filter of 3DGS).
        radius_clip: cull Gaussians whose pixel radius is at most this.
    """

    viewmats: Tensor
    Ks: Tensor
    width: int
    height: int
    near_plane: float = 0.01
    far_plane: float = 1e10
    eps2d: float = 0.3
    radius_clip: float = 0.0


def project(
    means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, cams: Cameras
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """EWA projection of N Gaussians into C pinhole cameras (differentiable by autograd, cameras included).

    Args: means [N,3], quats [N,4] wxyz, scales [N,3] (activated), opacities [N] (activated), ``cams``.
    Returns ``radii [C,N,2]`` int32 (0 = culled; no gradient), ``means2d [C,N,2]`` pixels,
    ``depths [C,N]`` camera z, ``conics [C,N,3]`` (upper triangle of the inverse 2D covariance).
    """
    viewmats, Ks, width, height = cams.viewmats, cams.Ks, cams.width, cams.height
    R = quat_to_rotmat(quats)  # [N,3,3]
    M = R * scales[:, None, :]
    covars = M @ M.transpose(-1, -2)  # [N,3,3]
    Rv, tv = viewmats[:, :3, :3], viewmats[:, :3, 3]  # [C,3,3], [C,3]
    means_c = torch.einsum("cij,nj->cni", Rv, means) + tv[:, None, :]  # [C,N,3]
    covars_c = torch.einsum("cij,njk,clk->cnil", Rv, covars, Rv)  # [C,N,3,3]
    depths = means_c[..., 2]
    in_depth = (depths > cams.near_plane) & (depths < cams.far_plane)
    # Culled Gaussians still go through the arithmetic below; a safe z keeps them finite so that no
    # NaN reaches the gradients of the visible ones.
    tz = torch.where(in_depth, depths, torch.ones_like(depths))
    tx, ty = means_c[..., 0], means_c[..., 1]
    fx, fy = Ks[:, 0, 0, None], Ks[:, 1, 1, None]
    cx, cy = Ks[:, 0, 2, None], Ks[:, 1, 2, None]
    tan_fovx, tan_fovy = 0.5 * width / fx, 0.5 * height / fy
    lim_x_pos = (width - cx) / fx + 0.3 * tan_fovx
    lim_x_neg = cx / fx + 0.3 * tan_fovx
    lim_y_pos = (height - cy) / fy + 0.3 * tan_fovy
    lim_y_neg = cy / fy + 0.3 * tan_fovy
    txc = tz * torch.minimum(torch.maximum(tx / tz, -lim_x_neg), lim_x_pos)
    tyc = tz * torch.minimum(torch.maximum(ty / tz, -lim_y_neg), lim_y_pos)
    zero = torch.zeros_like(tz)
    J = torch.stack([fx / tz, zero, -fx * txc / tz**2, zero, fy / tz, -fy * tyc / tz**2], dim=-1)
    J = J.reshape(J.shape[:-1] + (2, 3))  # [C,N,2,3]
    cov2d = J @ covars_c @ J.transpose(-1, -2)  # [C,N,2,2]
    a = cov2d[..., 0, 0] + cams.eps2d
    b = 0.5 * (cov2d[..., 0, 1] + cov2d[..., 1, 0])
    c = cov2d[..., 1, 1] + cams.eps2d
    det = a * c - b * b
    det_safe = torch.where(det > 0, det, torch.ones_like(det))
    conics = torch.stack([c / det_safe, -b / det_safe, a / det_safe], dim=-1)
    means2d = torch.stack([fx * tx / tz + cx, fy * ty / tz + cy], dim=-1)

    with torch.no_grad():
        op = opacities.detach().expand_as(depths)
        extend = torch.clamp(
            torch.sqrt(2.0 * torch.log(op.clamp_min(ALPHA_THRESHOLD) / ALPHA_THRESHOLD)), max=EXTEND_SIGMA
        )
        rx = torch.ceil(extend * torch.sqrt(a.detach().clamp_min(0)))
        ry = torch.ceil(extend * torch.sqrt(c.detach().clamp_min(0)))
        m2 = means2d.detach()
        valid = in_depth & (det.detach() > 0) & (op >= ALPHA_THRESHOLD)
        valid &= (rx > cams.radius_clip) | (ry > cams.radius_clip)
        valid &= (m2[..., 0] + rx > 0) & (m2[..., 0] - rx < width)
        valid &= (m2[..., 1] + ry > 0) & (m2[..., 1] - ry < height)
        radii = torch.stack([rx, ry], dim=-1) * valid[..., None]
        radii = radii.to(torch.int32)
    return radii, means2d, depths, conics


def tile_bounds(
    means2d: Tensor, radii: Tensor, tile_width: int, tile_height: int, tile_size: int = TILE_SIZE
) -> tuple[Tensor, Tensor]:
    """Tile rectangles [N,2] (min inclusive, max exclusive) of one camera's Gaussians, as gsplat bins them."""
    m = means2d.detach() / tile_size
    r = radii.to(m.dtype) / tile_size
    lo = torch.floor(m - r).to(torch.int64)
    hi = torch.ceil(m + r).to(torch.int64)
    lim = torch.tensor([tile_width, tile_height], device=means2d.device)
    lo = torch.minimum(lo.clamp_min(0), lim)
    hi = torch.minimum(hi.clamp_min(0), lim)
    return lo, hi


class Splats2D(NamedTuple):
    """N Gaussians projected into C cameras: what a compositor draws (the C++ kernel's ``Splats``).

    Attributes: means2d [C,N,2] pixels, conics [C,N,3], colors [C,N,D], opacities [C,N],
    radii [C,N,2] int (0 = culled), depths [C,N] (the front-to-back sort key, no gradient).
    """

    means2d: Tensor
    conics: Tensor
    colors: Tensor
    opacities: Tensor
    radii: Tensor
    depths: Tensor


def composite_torch(
    splats: Splats2D, width: int, height: int, backgrounds: Tensor | None = None, tile_size: int = TILE_SIZE
) -> tuple[Tensor, Tensor]:
    """Front-to-back alpha compositing, tile by tile, in plain PyTorch (autograd gives the backward).

    ``backgrounds`` [C,D] or None. Returns render_colors [C,H,W,D] and render_alphas [C,H,W,1].
    """
    means2d, conics, colors, opacities, radii, depths = splats
    C, N, D = colors.shape
    tw, th = math.ceil(width / tile_size), math.ceil(height / tile_size)
    out_rows, alpha_rows = [], []
    for ci in range(C):
        valid = (radii[ci] > 0).all(dim=-1)
        ids = torch.nonzero(valid).squeeze(1)
        ids = ids[torch.argsort(depths[ci, ids].detach(), stable=True)]
        lo, hi = tile_bounds(means2d[ci, ids], radii[ci, ids], tw, th, tile_size)
        img_tiles, acc_tiles = {}, {}
        for ty in range(th):
            for tx in range(tw):
                x0, y0 = tx * tile_size, ty * tile_size
                x1, y1 = min(x0 + tile_size, width), min(y0 + tile_size, height)
                hit = (lo[:, 0] <= tx) & (hi[:, 0] > tx) & (lo[:, 1] <= ty) & (hi[:, 1] > ty)
                g = ids[hit]
                ys, xs = torch.meshgrid(
                    torch.arange(y0, y1, dtype=means2d.dtype, device=means2d.device) + 0.5,
                    torch.arange(x0, x1, dtype=means2d.dtype, device=means2d.device) + 0.5,
                    indexing="ij",
                )
                px, py = xs.reshape(-1, 1), ys.reshape(-1, 1)  # [P,1]
                if len(g) == 0:
                    w = colors.new_zeros(px.shape[0], 0)
                else:
                    dx = px - means2d[ci, g, 0][None]
                    dy = py - means2d[ci, g, 1][None]
                    cn = conics[ci, g]
                    sigma = 0.5 * (cn[:, 0] * dx * dx + cn[:, 2] * dy * dy) + cn[:, 1] * dx * dy
                    alpha = torch.clamp_max(opacities[ci, g][None] * torch.exp(-sigma), ALPHA_MAX)
                    alpha = alpha * ((sigma >= 0) & (alpha >= ALPHA_THRESHOLD))
                    one_minus = 1.0 - alpha
                    T = torch.cumprod(torch.cat([one_minus.new_ones(px.shape[0], 1), one_minus], 1), 1)
                    with torch.no_grad():
                        keep = (alpha > 0) & (T[:, 1:] > T_STOP)
                    w = alpha * T[:, :-1] * keep  # [P,K]
                rgb = w @ colors[ci, g] if len(g) else colors.new_zeros(px.shape[0], D)
                a = w.sum(1, keepdim=True)
                if backgrounds is not None:
                    rgb = rgb + (1.0 - a) * backgrounds[ci][None]
                img_tiles[(ty, tx)] = rgb.reshape(y1 - y0, x1 - x0, D)
                acc_tiles[(ty, tx)] = a.reshape(y1 - y0, x1 - x0, 1)
        img = torch.cat([torch.cat([img_tiles[(ty, tx)] for tx in range(tw)], 1) for ty in range(th)], 0)
        acc = torch.cat([torch.cat([acc_tiles[(ty, tx)] for tx in range(tw)], 1) for ty in range(th)], 0)
        out_rows.append(img)
        alpha_rows.append(acc)
    return torch.stack(out_rows), torch.stack(alpha_rows)
