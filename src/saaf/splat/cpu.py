"""The CPU backend: the C++ tile compositor (``csrc/rasterize.cpp``) as a torch extension, built with
ninja on first use and cached, wrapped in an autograd Function with its hand-written backward."""

from __future__ import annotations

import dataclasses
import hashlib
import sys
from pathlib import Path
from types import ModuleType

import torch
from torch import Tensor

from saaf.errors import SaafError
from saaf.io import cache_root, write_bytes
from saaf.splat.torch_ref import Cameras, Splats2D

_SOURCE = Path(__file__).parent / "csrc" / "rasterize.cpp"
_EXT: ModuleType | None = None


def cache_dir() -> Path:
    """Where compiled extensions live: ``$SAAF_CACHE/torch_extensions`` or ``~/.cache/saaf/...``."""
    return cache_root() / "torch_extensions"


def load_extension() -> ModuleType:
    """Build (once, ~30 s) and import the C++ rasterizer."""
    global _EXT
    if _EXT is not None:
        return _EXT
    from torch.utils.cpp_extension import load

    # The cache is keyed by content (source, torch version, Python ABI), never by where the checkout is:
    # the source is compiled from a copy inside the build folder, so two checkouts of the same kernel
    # share one build instead of rebuilding in turn (ninja's build file would name each one's path).
    code = _SOURCE.read_bytes()
    key = code + torch.__version__.encode() + sys.implementation.cache_tag.encode()
    tag = hashlib.sha1(key).hexdigest()[:10]
    name = f"saaf_splat_cpu_{tag}"
    build = cache_dir() / name
    build.mkdir(parents=True, exist_ok=True)
    source = build / _SOURCE.name
    if not source.is_file() or source.read_bytes() != code:
        write_bytes(source, code)
    if not any(build.glob(f"{name}*.so")):
        print(f"saaf: building the C++ rasterizer into {build} (once, ~30 s)", file=sys.stderr)
    try:
        _EXT = load(
            name=name,
            sources=[str(source)],
            extra_cflags=["-O3", "-fno-trapping-math", "-fopenmp"],
            extra_ldflags=["-fopenmp"],
            build_directory=str(build),
            verbose=False,
        )
    except (RuntimeError, OSError, ImportError) as e:
        raise SaafError(
            "backend=cpu",
            f"building the C++ rasterizer failed ({e}); use backend='torch' or install g++ and ninja",
        ) from None
    return _EXT


def _inputs(*tensors: Tensor) -> list[Tensor]:
    """The kernel's view of autograd inputs: detached, contiguous float32."""
    return [t.detach().float().contiguous() for t in tensors]


class _Composite(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, colors, opacities, backgrounds, radii, depths, width, height, absgrad):
        ext = load_extension()
        splats = _inputs(means2d, conics, colors, opacities)  # the projected Gaussians, [C, N, ...]
        bg = _inputs(backgrounds)[0] if backgrounds is not None else torch.empty(0)
        render, alpha, ncon, offsets, flat = ext.forward(*splats, bg, radii, depths.detach(), width, height)
        radii = radii.to(torch.int32).contiguous()
        ctx.save_for_backward(*splats, radii, render, alpha, ncon, offsets, flat)
        ctx.means2d = means2d if absgrad else None  # the tensor whose .absgrad densification reads
        ctx.size = (width, height)
        ctx.has_bg = backgrounds is not None
        return render, alpha

    @staticmethod
    def backward(ctx, g_render, g_alpha):
        saved = ctx.saved_tensors
        alpha = saved[6]
        v_m2d, v_abs, v_con, v_col, v_opa = load_extension().backward(
            *saved, g_render.contiguous(), g_alpha.contiguous(), *ctx.size
        )
        if ctx.means2d is not None:
            # gsplat's convention: the summed per-pixel |dL/dmeans2d| is exposed as means2d.absgrad.
            ctx.means2d.absgrad = v_abs
        v_bg = None
        if ctx.has_bg and ctx.needs_input_grad[4]:
            v_bg = (g_render * (1.0 - alpha)).sum(dim=(1, 2))
        return v_m2d, v_con, v_col, v_opa, v_bg, None, None, None, None, None


class _Project(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, quats, scales, opacities, cams):
        gaussians = _inputs(means, quats, scales, opacities)
        frame = _inputs(cams.viewmats, cams.Ks)
        rules = (cams.width, cams.height, cams.near_plane, cams.far_plane, cams.eps2d)
        radii, means2d, depths, conics = load_extension().project_forward(
            *gaussians, *frame, *rules, cams.radius_clip
        )
        ctx.save_for_backward(*gaussians[:3], *frame)
        ctx.rules = rules
        ctx.mark_non_differentiable(radii)
        return radii, means2d, depths, conics

    @staticmethod
    def backward(ctx, _g_radii, g_means2d, g_depths, g_conics):
        means, quats, scales, viewmats, Ks = ctx.saved_tensors
        C, N = viewmats.shape[0], means.shape[0]
        zeros = lambda *shape: means.new_zeros(shape)  # noqa: E731 (an output nobody used)
        v_means, v_quats, v_scales = load_extension().project_backward(
            means, quats, scales, viewmats, Ks, *ctx.rules,
            zeros(C, N, 2) if g_means2d is None else g_means2d,
            zeros(C, N) if g_depths is None else g_depths,
            zeros(C, N, 3) if g_conics is None else g_conics,
        )  # fmt: skip
        return v_means, v_quats, v_scales, None, None


def project_cpu(
    means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, cams: Cameras
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """:func:`saaf.splat.torch_ref.project` in C++ (float32), differentiable w.r.t. means, quats and scales
    (not the cameras: use the torch reference to optimise poses). Same arguments and outputs."""
    if cams.viewmats.requires_grad or cams.Ks.requires_grad:
        raise SaafError("viewmats", "the C++ projection has no camera gradients; use torch_ref.project")
    cams = dataclasses.replace(
        cams, width=int(cams.width), height=int(cams.height), near_plane=float(cams.near_plane),
        far_plane=float(cams.far_plane), eps2d=float(cams.eps2d), radius_clip=float(cams.radius_clip),
    )  # fmt: skip
    return _Project.apply(means, quats, scales, opacities, cams)


class _Ssim(torch.autograd.Function):
    @staticmethod
    def forward(ctx, a, b, window):
        a, b = a.detach().contiguous(), b.detach().contiguous()
        value, maps = load_extension().ssim_forward(a, b, window)
        ctx.save_for_backward(a, b, window, maps)
        return value

    @staticmethod
    def backward(ctx, g):
        a, b, window, maps = ctx.saved_tensors
        return load_extension().ssim_backward(a, b, window, maps, float(g)), None, None


def ssim_cpu(a: Tensor, b: Tensor, window: Tensor) -> Tensor:
    """Mean SSIM of two float32 CPU images [C, H, W] with the separable window ``window`` [k] (zero
    padding), differentiable w.r.t. ``a`` only; :func:`saaf.splat.fit.ssim_torch`'s arithmetic."""
    if b.requires_grad:
        raise SaafError("ssim", "the C++ SSIM differentiates its first image only; use ssim_torch")
    return _Ssim.apply(a, b, window.float().contiguous())


def composite_cpu(
    splats: Splats2D, width: int, height: int, backgrounds: Tensor | None = None, absgrad: bool = False
) -> tuple[Tensor, Tensor]:
    """Same contract as :func:`saaf.splat.torch_ref.composite_torch`, in C++ (float32); ``absgrad`` sets
    ``splats.means2d.absgrad`` in the backward pass."""
    means2d, conics, colors, opacities, radii, depths = splats
    return _Composite.apply(
        means2d.float(), conics.float(), colors.float(), opacities.float(), backgrounds, radii,
        depths.detach(),  # the sort key only: no gradient flows back through it
        int(width), int(height), bool(absgrad),
    )  # fmt: skip


def render_weights(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    viewmat: Tensor,
    K: Tensor,
    width: int,
    height: int,
    pixels: Tensor,
) -> tuple[Tensor, Tensor]:
    """The rendering matrix of one camera at ``pixels`` [P] (flat ``y * width + x``): sparse CSR ``[P, N]``
    and its transpose ``[N, P]``.

    ``rasterize(means, quats, scales, opacities, colors, viewmat[None], K[None], width, height)`` renders at
    ``pixels[r]`` the product of row r with ``colors [N, D]`` (plus ``T * background``): the weights
    ``alpha_i T_i`` depend on the geometry only, so for frozen Gaussians a render is one sparse matrix
    product, which is what the language field trains through (no rasterization per step). Arguments as
    :func:`saaf.splat.rasterize` (activated scales and opacities, [4, 4] OpenCV world-to-camera, [3, 3]
    intrinsics); the projection uses its default near/far planes, eps2d and radius clip.
    """
    import warnings

    from saaf.splat.torch_ref import project

    cams = Cameras(viewmat[None].float(), K[None].float(), int(width), int(height))
    with torch.no_grad():
        radii, means2d, depths, conics = project(
            means.float(), quats.float(), scales.float(), opacities.float(), cams
        )
        crow, cols, vals, tcrow, trows, tvals = load_extension().weights(
            means2d.contiguous(),
            conics.contiguous(),
            opacities.float()[None].contiguous(),
            radii,
            depths,
            int(width),
            int(height),
            pixels.long().contiguous(),
        )
    P, N = len(pixels), len(means)
    if len(vals) < 2**31 - 1:
        # int32 indices: MKL's products run 2.5-3x faster with them (19200 x 20000, 0.9M non-zeros: 3.4 vs
        # 10 ms, same values) and a (pixel, Gaussian) pair takes 16 bytes with the transpose instead of 24.
        crow, cols, tcrow, trows = crow.int(), cols.int(), tcrow.int(), trows.int()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # torch's "beta" and "invariant checks" notices for sparse CSR
        return (
            torch.sparse_csr_tensor(crow, cols, vals, (P, N)),
            torch.sparse_csr_tensor(tcrow, trows, tvals, (N, P)),
        )
