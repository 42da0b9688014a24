"""The CPU backend: the C++ tile compositor (``csrc/rasterize.cpp``) as a torch extension, built with
ninja on first use and cached, wrapped in an autograd Function with its hand-written backward."""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path
from types import ModuleType

import torch
from torch import Tensor

from saaf.errors import SaafError
from saaf.io import cache_root, write_bytes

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


class _Composite(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, colors, opacities, backgrounds, radii, depths, width, height, absgrad):
        ext = load_extension()
        bg = backgrounds.detach().contiguous() if backgrounds is not None else torch.empty(0)
        render, alpha, ncon, offsets, flat = ext.forward(
            means2d.detach().contiguous(),
            conics.detach().contiguous(),
            colors.detach().contiguous(),
            opacities.detach().contiguous(),
            bg,
            radii,
            depths.detach(),
            width,
            height,
        )
        radii = radii.to(torch.int32).contiguous()
        ctx.save_for_backward(
            means2d, conics, colors, opacities, backgrounds, radii, render, alpha, ncon, offsets, flat
        )
        ctx.size = (width, height)
        ctx.absgrad = absgrad
        return render, alpha

    @staticmethod
    def backward(ctx, g_render, g_alpha):
        means2d, conics, colors, opacities, backgrounds, radii, render, alpha, ncon, offsets, flat = (
            ctx.saved_tensors
        )
        width, height = ctx.size
        v_m2d, v_abs, v_con, v_col, v_opa = load_extension().backward(
            means2d.detach().contiguous(),
            conics.detach().contiguous(),
            colors.detach().contiguous(),
            opacities.detach().contiguous(),
            radii,
            render,
            alpha,
            ncon,
            offsets,
            flat,
            g_render.contiguous(),
            g_alpha.contiguous(),
            width,
            height,
        )
        if ctx.absgrad:
            # gsplat's convention: the summed per-pixel |dL/dmeans2d| is exposed as means2d.absgrad.
            means2d.absgrad = v_abs
        v_bg = None
        if backgrounds is not None and ctx.needs_input_grad[4]:
            v_bg = (g_render * (1.0 - alpha)).sum(dim=(1, 2))
        return v_m2d, v_con, v_col, v_opa, v_bg, None, None, None, None, None


class _Project(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, quats, scales, opacities, viewmats, Ks, width, height, near, far, eps2d, clip):
        args = [t.detach().float().contiguous() for t in (means, quats, scales, opacities, viewmats, Ks)]
        radii, means2d, depths, conics = load_extension().project_forward(
            *args, width, height, near, far, eps2d, clip
        )
        ctx.save_for_backward(*args[:3], *args[4:])
        ctx.consts = (width, height, near, far, eps2d)
        ctx.mark_non_differentiable(radii)
        return radii, means2d, depths, conics

    @staticmethod
    def backward(ctx, _g_radii, g_means2d, g_depths, g_conics):
        means, quats, scales, viewmats, Ks = ctx.saved_tensors
        C, N = viewmats.shape[0], means.shape[0]
        zeros = lambda *shape: means.new_zeros(shape)  # noqa: E731 (an output nobody used)
        v_means, v_quats, v_scales = load_extension().project_backward(
            means, quats, scales, viewmats, Ks, *ctx.consts,
            zeros(C, N, 2) if g_means2d is None else g_means2d,
            zeros(C, N) if g_depths is None else g_depths,
            zeros(C, N, 3) if g_conics is None else g_conics,
        )  # fmt: skip
        return v_means, v_quats, v_scales, *([None] * 9)


def project_cpu(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
    radius_clip: float = 0.0,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """:func:`saaf.splat.torch_ref.project` in C++ (float32), differentiable w.r.t. means, quats and scales
    (not the cameras: use the torch reference to optimise poses). Same arguments and outputs."""
    if viewmats.requires_grad or Ks.requires_grad:
        raise SaafError("viewmats", "the C++ projection has no camera gradients; use torch_ref.project")
    return _Project.apply(
        means, quats, scales, opacities, viewmats, Ks, int(width), int(height),
        float(near_plane), float(far_plane), float(eps2d), float(radius_clip),
    )  # fmt: skip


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
    means2d: Tensor,
    conics: Tensor,
    colors: Tensor,
    opacities: Tensor,
    radii: Tensor,
    depths: Tensor,
    width: int,
    height: int,
    backgrounds: Tensor | None = None,
    absgrad: bool = False,
) -> tuple[Tensor, Tensor]:
    """Same contract as :func:`saaf.splat.torch_ref.composite_torch`, in C++ (float32)."""
    return _Composite.apply(
        means2d.float(),
        conics.float(),
        colors.float(),
        opacities.float(),
        backgrounds,
        radii,
        depths.detach(),  # the sort key only: no gradient flows back through it
        int(width),
        int(height),
        bool(absgrad),
    )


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

    with torch.no_grad():
        radii, means2d, depths, conics = project(
            means.float(), quats.float(), scales.float(), opacities.float(), viewmat[None].float(),
            K[None].float(), int(width), int(height),
        )  # fmt: skip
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
