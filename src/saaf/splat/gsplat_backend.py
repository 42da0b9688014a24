"""The CUDA backend: gsplat's ``rasterization`` (optional extra ``saaf[cuda]``)."""

from __future__ import annotations

from typing import Any

from torch import Tensor

from saaf.errors import MissingDependency, SaafError


def rasterize_gsplat(*args: Any, **kwargs: Any) -> tuple[Tensor, Tensor, dict[str, Any]]:
    """Call ``gsplat.rasterization`` with exactly the caller's arguments (:func:`saaf.splat.rasterize`'s,
    which are gsplat's); failures become one SaafError."""
    try:
        import gsplat
    except ImportError:
        raise MissingDependency("gsplat", "cuda", "rendering CUDA tensors") from None
    try:
        colors_out, alphas, meta = gsplat.rasterization(*args, **kwargs)
    except (RuntimeError, ImportError, OSError, AssertionError, AttributeError) as e:
        # gsplat imports on machines without a working CUDA toolkit and fails only here (JIT build or
        # missing kernels); say so once instead of a long traceback.
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise SaafError(
            "backend=gsplat",
            f"gsplat failed to rasterize ({first}); it needs a CUDA GPU and toolkit. "
            "Move the tensors to the CPU to use saaf's C++ rasterizer",
        ) from None
    meta["backend"] = "gsplat"
    return colors_out, alphas, meta
