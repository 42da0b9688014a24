"""Gaussian splatting: ``rasterize()`` (gsplat's API; gsplat on CUDA, a C++ kernel on CPU, a PyTorch
reference), the ``Gaussians`` container with PLY I/O, densification, and the ``splat`` fitting stage."""

from saaf.splat.fit import SplatConfig
from saaf.splat.gaussians import Gaussians
from saaf.splat.rasterize import rasterize
from saaf.splat.stage import run_splat
from saaf.splat.strategy import DefaultStrategy

__all__ = ["DefaultStrategy", "Gaussians", "SplatConfig", "rasterize", "run_splat"]
