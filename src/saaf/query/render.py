"""The render part of a query model: the field's feature maps (cached per view) and colour renders."""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from saaf.errors import SaafError


class FieldRender:
    """The frozen Gaussians with their language features, and the scene's cameras they are rendered in.

    ``rgb_renderer(camera) -> [H, W, 3]`` draws the colours overlays are drawn on (the scene's photo when
    None); the last ``cache_size`` feature maps are kept, so that a dialogue's turns on one view render once.
    """

    def __init__(
        self,
        scene: Any,
        gaussians: dict[str, torch.Tensor],
        features: torch.Tensor,
        rgb_renderer: Any = None,
        cache_size: int = 32,
    ) -> None:
        self.scene = scene
        self.gaussians = gaussians
        self.features = features.detach().float()
        self._rgb_renderer = rgb_renderer
        self._cache: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self._cache_size = cache_size

    def check_view(self, view: int) -> None:
        if not isinstance(view, int | np.integer) or not 0 <= int(view) < len(self.scene.frames):
            raise SaafError(
                "--view", f"view {view} out of range; the scene has views 0..{len(self.scene.frames) - 1}"
            )

    def render_view(self, view: int) -> tuple[np.ndarray, np.ndarray]:
        """Feature map of ``view`` at the scene's full resolution: ([H, W, d], alpha [H, W]), cached."""
        from saaf.field.train import render_features

        self.check_view(view)
        view = int(view)
        if view in self._cache:
            self._cache.move_to_end(view)
            return self._cache[view]
        with torch.no_grad():
            img, alpha = render_features(self.gaussians, self.features, self.scene.frames[view].camera)
        out = (img.numpy().astype(np.float32), alpha.numpy().astype(np.float32))
        self._cache[view] = out
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return out

    def render_rgb(self, view: int) -> np.ndarray:
        """[H, W, 3] uint8 rendered colours of ``view`` (the scene's photo when no splat renderer is set)."""
        self.check_view(view)
        if self._rgb_renderer is not None:
            rgb = self._rgb_renderer(self.scene.frames[int(view)].camera)
        else:
            rgb = self.scene.load_image(int(view))
        return (np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)

    def overlay(
        self, view: int, mask: np.ndarray | None, color: tuple[int, int, int] = (255, 0, 255)
    ) -> np.ndarray:
        """[H, W, 3] uint8 rendered view with ``mask`` [H, W] tinted in ``color`` and the rest dimmed (a tint
        alone can look like the object's own colour)."""
        rgb = self.render_rgb(view).astype(np.float32)
        if mask is not None:
            rgb[~mask] *= 0.35
            rgb[mask] = 0.6 * rgb[mask] + 0.4 * np.asarray(color, np.float32)
        return rgb.astype(np.uint8)


class SplatRGB:
    """Renders the splat's colours for overlays (the splat package's own renderer, loaded on first use)."""

    def __init__(self, splat_dir: Path) -> None:
        self.splat_dir = splat_dir
        self._gaussians = None

    def __call__(self, camera: Any) -> np.ndarray:
        from saaf.splat import Gaussians

        if self._gaussians is None:
            self._gaussians = Gaussians.load(self.splat_dir)
        with torch.no_grad():
            rgb = self._gaussians.render(camera)["rgb"]
        return rgb.detach().cpu().numpy() if hasattr(rgb, "detach") else np.asarray(rgb)
