"""A fitted set of 3D Gaussians: checkpoint and PLY I/O, activation, and rendering one camera."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from saaf.errors import SaafError
from saaf.io import read_torch, write_torch
from saaf.scene.camera import Camera
from saaf.splat.ply import read_ply, write_ply
from saaf.splat.rasterize import rasterize

CHECKPOINT = "checkpoint.pt"
PLY = "gaussians.ply"


@dataclass
class Gaussians:
    """Raw (optimised) parameters, as in ``RUN/splat/checkpoint.pt``.

    means [N,3]; quats [N,4] wxyz, unnormalised; scales [N,3] log; opacities [N] logit;
    sh0 [N,1,3]; shN [N,K,3] with K = (sh_degree+1)^2 - 1; background: the colour fitted behind them.
    """

    means: Tensor
    quats: Tensor
    scales: Tensor
    opacities: Tensor
    sh0: Tensor
    shN: Tensor
    sh_degree: int = 0
    step: int = 0
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __len__(self) -> int:
        return int(self.means.shape[0])

    @classmethod
    def load(cls, path: str | Path) -> Gaussians:
        """From a stage folder (``RUN/splat``), a ``checkpoint.pt`` or a 3DGS ``.ply`` file."""
        path = Path(path)
        if path.is_dir():
            path = path / CHECKPOINT
        if path.suffix == ".ply":
            return cls.from_ply(path)
        ck = read_torch(path)
        if not isinstance(ck, dict):
            raise SaafError(path, "not a saaf Gaussian checkpoint")
        missing = [k for k in ("means", "quats", "scales", "opacities", "sh0", "shN") if k not in ck]
        if missing:
            raise SaafError(path, f"not a saaf Gaussian checkpoint: missing {', '.join(missing)}")
        g = cls(
            **{k: ck[k].float() for k in ("means", "quats", "scales", "opacities", "sh0", "shN")},
            sh_degree=int(ck.get("sh_degree", 0)),
            step=int(ck.get("step", 0)),
            background=tuple(float(x) for x in ck.get("background", (0.0, 0.0, 0.0))),
        )
        g.validate(path)
        return g

    def validate(self, where: str | Path = "gaussians") -> None:
        """Shapes agree and every value is finite, else a SaafError."""
        n = len(self)
        shapes = {"quats": (n, 4), "scales": (n, 3), "opacities": (n,), "sh0": (n, 1, 3)}
        for name, shape in shapes.items():
            if tuple(getattr(self, name).shape) != shape:
                raise SaafError(
                    where, f"{name} has shape {list(getattr(self, name).shape)}, expected {list(shape)}"
                )
        if (
            self.shN.dim() != 3
            or self.shN.shape[0] != n
            or self.shN.shape[1] != (self.sh_degree + 1) ** 2 - 1
        ):
            raise SaafError(where, f"shN has shape {list(self.shN.shape)} for sh_degree {self.sh_degree}")
        for name in ("means", "quats", "scales", "opacities", "sh0", "shN"):
            if not bool(torch.isfinite(getattr(self, name)).all()):
                raise SaafError(where, f"{name} contains NaN or infinite values")

    def to_checkpoint(self) -> dict[str, Any]:
        return {
            "means": self.means.detach().cpu(),
            "quats": self.quats.detach().cpu(),
            "scales": self.scales.detach().cpu(),
            "opacities": self.opacities.detach().cpu(),
            "sh0": self.sh0.detach().cpu(),
            "shN": self.shN.detach().cpu(),
            "sh_degree": self.sh_degree,
            "step": self.step,
            "background": list(self.background),
        }

    def save(self, folder: str | Path) -> None:
        """Write ``checkpoint.pt`` and ``gaussians.ply`` into ``folder`` (atomically)."""
        folder = Path(folder)
        write_torch(folder / CHECKPOINT, self.to_checkpoint())
        self.to_ply(folder / PLY)

    def to_ply(self, path: str | Path) -> None:
        """Standard 3DGS PLY (opens in common splat viewers)."""
        c = self.to_checkpoint()
        keys = ("means", "quats", "scales", "opacities", "sh0", "shN")
        write_ply(path, *(c[k].numpy() for k in keys), background=self.background)

    @classmethod
    def from_ply(cls, path: str | Path) -> Gaussians:
        d = read_ply(path)
        t = {k: torch.from_numpy(np.ascontiguousarray(d[k])) for k in ("means", "quats", "sh0", "shN")}
        g = cls(
            scales=torch.from_numpy(d["log_scales"]),
            opacities=torch.from_numpy(d["logit_opacities"]),
            sh_degree=int(d["sh_degree"]),
            # A PLY from another tool has no background comment: black, as those tools render.
            background=d["background"] or (0.0, 0.0, 0.0),
            **t,
        )
        g.validate(path)
        return g

    def activated(self) -> dict[str, Tensor]:
        """means [N,3], quats [N,4] normalised, scales [N,3] = exp, opacities [N] = sigmoid."""
        return {
            "means": self.means,
            "quats": F.normalize(self.quats, dim=-1),
            "scales": torch.exp(self.scales),
            "opacities": torch.sigmoid(self.opacities),
        }

    @property
    def sh(self) -> Tensor:
        """[N, (sh_degree+1)^2, 3] all SH coefficients."""
        return torch.cat([self.sh0, self.shN], dim=1)

    def render(
        self,
        camera: Camera,
        colors: Tensor | None = None,
        backend: str = "auto",
        background: tuple[float, ...] | Tensor | None = None,
    ) -> dict[str, Tensor]:
        """Render one camera.

        ``colors`` [N, D] replaces the SH colours (e.g. per-Gaussian language features; background 0
        unless given). Returns ``rgb`` [H,W,D] (the rendered colours or features; also under ``colors``),
        ``depth`` [H,W] expected z (0 where nothing is hit), ``alpha`` [H,W].
        """
        a = self.activated()
        dev = self.means.device
        viewmat = torch.as_tensor(camera.w2c, dtype=torch.float32, device=dev)[None]
        K = torch.as_tensor(camera.K, dtype=torch.float32, device=dev)[None]
        if colors is None:
            feats, sh_degree = self.sh, self.sh_degree
            bg = self.background if background is None else background
        else:
            if colors.dim() != 2 or colors.shape[0] != len(self):
                raise SaafError("colors", f"must be [N, D] with N = {len(self)}, got {list(colors.shape)}")
            feats, sh_degree = colors.float(), None
            bg = (0.0,) * colors.shape[1] if background is None else background
        bg_t = torch.as_tensor(bg, dtype=torch.float32, device=dev).reshape(1, -1)
        out, alpha, _ = rasterize(
            a["means"], a["quats"], a["scales"], a["opacities"], feats, viewmat, K,
            camera.width, camera.height, sh_degree=sh_degree, backgrounds=bg_t,
            render_mode="RGB+ED", backend=backend,
        )  # fmt: skip
        img = out[0, ..., :-1]
        alpha0 = alpha[0, ..., 0]
        depth = torch.where(alpha0 > 1e-4, out[0, ..., -1], torch.zeros_like(alpha0))
        return {"rgb": img, "colors": img, "depth": depth, "alpha": alpha0}
