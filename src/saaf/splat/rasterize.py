"""``rasterize()``: one entry point with gsplat's signature; the backend follows the tensors' device."""

from __future__ import annotations

import math
from typing import Any, Literal

import torch
from torch import Tensor

from saaf.errors import SaafError
from saaf.splat.sh import eval_sh
from saaf.splat.torch_ref import TILE_SIZE, Cameras, Splats2D, composite_torch, project

RenderMode = Literal["RGB", "D", "ED", "RGB+D", "RGB+ED"]
Backend = Literal["auto", "torch", "cpu", "gsplat"]
RENDER_MODES = ("RGB", "D", "ED", "RGB+D", "RGB+ED")


def rasterize(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    colors: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    radius_clip: float = 0.0,
    eps2d: float = 0.3,
    sh_degree: int | None = None,
    packed: bool = False,
    tile_size: int = TILE_SIZE,
    backgrounds: Tensor | None = None,
    render_mode: RenderMode = "RGB",
    absgrad: bool = False,
    backend: Backend = "auto",
    **kwargs: Any,
) -> tuple[Tensor, Tensor, dict[str, Any]]:
    """Rasterize N 3D Gaussians into C pinhole cameras (gsplat 1.5's ``rasterization`` contract).

    Args:
        means: [N, 3] centres (world). quats: [N, 4] rotations, wxyz, need not be normalised.
        scales: [N, 3] activated (positive) scales. opacities: [N] activated, in (0, 1).
        colors: [N, D] or [C, N, D] features (any D >= 1), or SH coefficients [N, K, 3] / [C, N, K, 3]
            when ``sh_degree`` is set (view directions from the camera centres, +0.5, clamped at 0).
        viewmats: [C, 4, 4] world-to-camera, OpenCV axes. Ks: [C, 3, 3] pixel intrinsics (pixel centres
            at +0.5). width, height: image size.
        near_plane, far_plane: Gaussians with camera z outside (near, far) are culled.
        radius_clip: cull Gaussians whose pixel radius is at most this. eps2d: added to the 2D
            covariance's diagonal (0.3 px^2, the low-pass filter of 3DGS).
        backgrounds: [C, D] colour behind the Gaussians (None = 0).
        render_mode: "RGB" (features), "D" (accumulated z, sum w_i z_i), "ED" (expected z, D / alpha),
            "RGB+D", "RGB+ED" (depth appended as the last channel).
        packed: only False on the CPU backends (dense [C, N] meta); passed through to gsplat.
        absgrad: expose the summed per-pixel |dL/dmeans2d| as ``meta["means2d"].absgrad``.
        backend: "auto" (gsplat for CUDA tensors, the C++ kernel for CPU), "torch" (pure-PyTorch
            reference, any device), "cpu" (C++), "gsplat".

    Returns:
        render_colors [C, H, W, X] (X = D, 1 or D+1 by ``render_mode``), render_alphas [C, H, W, 1], and
        ``meta``: ``means2d`` [C, N, 2] (its ``.grad`` drives densification), ``radii`` [C, N, 2] int32
        (0 = culled), ``depths`` [C, N], ``conics`` [C, N, 3], ``opacities`` [C, N], ``gaussian_ids`` /
        ``camera_ids`` (None unless packed), ``width``, ``height``, ``n_cameras``, ``tile_size``,
        ``tile_width``, ``tile_height``, ``backend``.
    """
    _check_inputs(
        means, quats, scales, opacities, colors, viewmats, Ks, width, height, render_mode, sh_degree
    )
    if backend == "auto":
        backend = "gsplat" if means.is_cuda else "cpu"
    if backend == "gsplat":
        from saaf.splat.gsplat_backend import rasterize_gsplat

        return rasterize_gsplat(
            means, quats, scales, opacities, colors, viewmats, Ks, width, height,
            near_plane=near_plane, far_plane=far_plane, radius_clip=radius_clip, eps2d=eps2d,
            sh_degree=sh_degree, packed=packed, tile_size=tile_size, backgrounds=backgrounds,
            render_mode=render_mode, absgrad=absgrad, **kwargs,
        )  # fmt: skip
    if backend not in ("torch", "cpu"):
        raise SaafError("backend", f"unknown rasterizer backend '{backend}' (auto, torch, cpu, gsplat)")
    if kwargs:
        raise SaafError("rasterize", f"options not supported by the {backend} backend: {sorted(kwargs)}")
    if packed:
        raise SaafError("packed", f"the {backend} backend renders unpacked ([C, N]) only; pass packed=False")
    if tile_size != TILE_SIZE:
        raise SaafError("tile_size", f"the {backend} backend uses {TILE_SIZE}x{TILE_SIZE} tiles")
    if backend == "cpu" and means.is_cuda:
        raise SaafError("backend=cpu", "the C++ rasterizer needs CPU tensors; use backend='auto' on CUDA")

    C = viewmats.shape[0]
    cams = Cameras(viewmats, Ks, width, height, near_plane, far_plane, eps2d, radius_clip)
    proj = project
    if backend == "cpu" and not (viewmats.requires_grad or Ks.requires_grad):
        from saaf.splat.cpu import project_cpu as proj  # the same arithmetic, fused (no camera gradients)
    radii, means2d, depths, conics = proj(means, quats, scales, opacities, cams)
    if sh_degree is not None:
        sh = colors if colors.dim() == 4 else colors[None].expand(C, *colors.shape)
        dirs = means.new_empty(0)  # degree 0 is view-independent: no directions
        if sh_degree > 0:
            cam_centres = torch.linalg.inv(viewmats)[:, :3, 3]  # [C, 3]
            dirs = means[None] - cam_centres[:, None]  # [C, N, 3]
        colors = eval_sh(sh_degree, sh, dirs)  # [C, N, 3]
    elif colors.dim() == 2:
        colors = colors[None].expand(C, *colors.shape)
    opac = opacities[None].expand(C, -1)
    bg = backgrounds
    if render_mode in ("RGB+D", "RGB+ED"):
        colors = torch.cat([colors, depths[..., None]], dim=-1)
        if bg is not None:
            bg = torch.cat([bg, bg.new_zeros(C, 1)], dim=-1)
    elif render_mode in ("D", "ED"):
        colors = depths[..., None]
        bg = None
    if bg is not None and bg.shape != (C, colors.shape[-1]):
        raise SaafError("backgrounds", f"must be [C, D] = [{C}, {colors.shape[-1]}], got {list(bg.shape)}")

    splats = Splats2D(means2d, conics, colors, opac, radii, depths)
    if backend == "torch":
        render, alphas = composite_torch(splats, width, height, bg)
    else:
        from saaf.splat.cpu import composite_cpu

        render, alphas = composite_cpu(splats, width, height, bg, absgrad)
    if render_mode in ("ED", "RGB+ED"):
        render = torch.cat([render[..., :-1], render[..., -1:] / alphas.clamp(min=1e-10)], dim=-1)
    meta = {
        "camera_ids": None,
        "gaussian_ids": None,
        "batch_ids": None,
        "radii": radii,
        "means2d": means2d,
        "depths": depths,
        "conics": conics,
        "opacities": opac,
        "width": int(width),
        "height": int(height),
        "n_cameras": C,
        "n_batches": 1,
        "tile_size": TILE_SIZE,
        "tile_width": math.ceil(width / TILE_SIZE),
        "tile_height": math.ceil(height / TILE_SIZE),
        "backend": backend,
    }
    return render, alphas, meta


def _check_inputs(
    means, quats, scales, opacities, colors, viewmats, Ks, width, height, render_mode, sh_degree
):
    """Shapes, sizes and finiteness, each failure a SaafError naming the argument."""
    if int(width) <= 0 or int(height) <= 0:
        raise SaafError("width/height", f"image size must be positive, got {width}x{height}")
    if render_mode not in RENDER_MODES:
        raise SaafError("render_mode", f"'{render_mode}' is not one of {', '.join(RENDER_MODES)}")
    if means.dim() != 2 or means.shape[-1] != 3:
        raise SaafError("means", f"must be [N, 3], got {list(means.shape)}")
    N = means.shape[0]
    for name, t, shape in (
        ("quats", quats, (N, 4)),
        ("scales", scales, (N, 3)),
        ("opacities", opacities, (N,)),
    ):
        if tuple(t.shape) != shape:
            raise SaafError(name, f"must be {list(shape)}, got {list(t.shape)}")
    if viewmats.dim() != 3 or viewmats.shape[1:] != (4, 4):
        raise SaafError("viewmats", f"must be [C, 4, 4], got {list(viewmats.shape)}")
    C = viewmats.shape[0]
    if tuple(Ks.shape) != (C, 3, 3):
        raise SaafError("Ks", f"must be [C, 3, 3] = [{C}, 3, 3], got {list(Ks.shape)}")
    lead = colors.dim() - (1 if sh_degree is None else 2)  # 1: shared by all cameras, 2: per camera
    ok = (lead == 1 and colors.shape[0] == N) or (lead == 2 and tuple(colors.shape[:2]) == (C, N))
    ok = ok and colors.shape[-1] >= 1
    if sh_degree is not None:
        ok = ok and colors.shape[-1] == 3 and colors.shape[-2] >= (sh_degree + 1) ** 2
    if not ok:
        expect = "[N, D] or [C, N, D]" if sh_degree is None else "[N, K, 3] or [C, N, K, 3], K >= (deg+1)^2"
        raise SaafError("colors", f"must be {expect} with N = {N}, C = {C}; got {list(colors.shape)}")
    for name, t in (
        ("means", means), ("quats", quats), ("scales", scales), ("opacities", opacities),
        ("colors", colors), ("viewmats", viewmats), ("Ks", Ks),
    ):  # fmt: skip
        # min and max are finite exactly when every value is (NaN propagates through both): one pass and
        # no [N, ...] bool tensor, half the cost of isfinite().all() on a training step's inputs.
        if t.numel() and not bool(torch.isfinite(torch.stack(torch.aminmax(t))).all()):
            raise SaafError(name, "contains NaN or infinite values (diverged training or a corrupt file?)")
