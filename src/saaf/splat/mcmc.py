"""Budgeted densification: a re-implementation of gsplat 1.5's ``MCMCStrategy`` ("3D Gaussian Splatting as
Markov Chain Monte Carlo", Kheradmand et al. 2024), with :class:`saaf.splat.strategy.DefaultStrategy`'s hooks.

Written here for the same reason as DefaultStrategy: gsplat is an optional CUDA extra, and its relocation
kernel (``gsplat.relocation.compute_relocation``) is CUDA-only. Every ``refine_every`` steps between
``refine_start_iter`` and ``refine_stop_iter``, Gaussians whose opacity fell to ``min_opacity`` are
moved onto live ones drawn by opacity ("relocation"), and the count grows by 5 % up to ``cap_max`` by the
same draw; a drawn Gaussian and its copies share its opacity and scale so that together they render as it
did (the paper's Eq. 9). Every step the centres get noise shaped by each Gaussian's covariance and large
only for transparent ones (the SGLD term), and the loss gets an L1 pull on opacities and scales
(:meth:`MCMCStrategy.regularization`), which is what lets Gaussians die and be relocated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from saaf.splat.strategy import Optimizers, Params, _update, check_sanity
from saaf.splat.torch_ref import quat_to_rotmat

N_MAX = 51  # most copies one Gaussian is split into per round (gsplat's binomial table size)


@dataclass
class MCMCStrategy:
    """A fixed budget of Gaussians, placed by relocation and noise instead of clone/split/prune.

    Attributes:
        cap_max: the most Gaussians; the count grows by 5 % per round until it is reached.
        noise_lr: scale of the centres' noise, times the centres' current learning rate.
        refine_start_iter: first step of relocation and growth.
        refine_stop_iter: last step of relocation and growth (saaf splat: <= 0 means 70 % of the steps).
        refine_every: steps between rounds.
        min_opacity: Gaussians at or below this opacity are dead and relocated.
        opacity_reg: weight of the mean opacity in the loss.
        scale_reg: weight of the mean scale in the loss.
    """

    cap_max: int = 1_000_000
    noise_lr: float = 5e5
    refine_start_iter: int = 500
    refine_stop_iter: int = 25_000
    refine_every: int = 100
    min_opacity: float = 0.005
    opacity_reg: float = 0.01
    scale_reg: float = 0.01

    def initialize_state(self, scene_scale: float = 1.0) -> dict[str, Any]:
        """No running statistics: relocation reads the opacities alone."""
        return {"scene_scale": scene_scale}

    def check_sanity(self, params: Params, optimizers: Optimizers) -> None:
        """Every trainable parameter has one single-group optimizer; geometry keys are present."""
        check_sanity(params, optimizers)

    def step_pre_backward(
        self, params: Params, optimizers: Optimizers, state: dict[str, Any], step: int, info: dict[str, Any]
    ) -> None:
        """Nothing to keep: MCMC reads no image-plane gradients."""

    def regularization(self, params: Params) -> Tensor:
        """The loss term that lets unneeded Gaussians fade (and so be relocated)."""
        return (
            self.opacity_reg * torch.sigmoid(params["opacities"]).mean()
            + self.scale_reg * torch.exp(params["scales"]).mean()
        )

    def step_post_backward(
        self,
        params: Params,
        optimizers: Optimizers,
        state: dict[str, Any],
        step: int,
        info: dict[str, Any],
        lr: float | None = None,
    ) -> dict[str, int]:
        """Relocate and grow every ``refine_every`` steps, then add the centres' noise. ``lr``: the centres'
        learning rate (default: their optimizer's). Returns counts: ``relocated``, ``added``."""
        done = {"relocated": 0, "added": 0}
        if self.refine_start_iter < step < self.refine_stop_iter and step % self.refine_every == 0:
            done["relocated"] = relocate_dead(params, optimizers, self.min_opacity)
            done["added"] = add_by_opacity(params, optimizers, self.cap_max, self.min_opacity)
        if lr is None:
            lr = float(optimizers["means"].param_groups[0]["lr"]) if "means" in optimizers else 0.0
        inject_noise(params, lr * self.noise_lr)
        return done


def _binomials(device: torch.device | str) -> Tensor:
    """``[N_MAX, N_MAX]`` table of binomial coefficients C(n, k) (0 where k > n)."""
    b = torch.zeros(N_MAX, N_MAX, dtype=torch.float64)
    for n in range(N_MAX):
        for k in range(n + 1):
            b[n, k] = math.comb(n, k)
    return b.to(device)


def relocation(opacities: Tensor, scales: Tensor, ratios: Tensor) -> tuple[Tensor, Tensor]:
    """Opacity and scale each of ``ratios`` copies of a Gaussian gets so that, stacked, they render as the
    one did (the paper's Eq. 9): ``o' = 1 - (1 - o)^(1/N)`` and the scale divided by
    ``sum_{i=1..N} sum_{k=0..i-1} C(i-1, k) (-1)^k o'^(k+1) / sqrt(k+1)`` over ``o``. ``opacities`` [M]
    post-sigmoid, ``scales`` [M, 3] post-exp, ``ratios`` [M] integers >= 1 (clamped to N_MAX)."""
    n = ratios.clamp(1, N_MAX).to(torch.float64)
    o = opacities.to(torch.float64)
    new_o = 1.0 - (1.0 - o) ** (1.0 / n)
    top = int(n.max()) if len(n) else 1  # the table only as far as the largest split: [M, top, top]
    binoms = _binomials(o.device)[:top, :top]  # C(i-1, k) in row i-1; 0 where k > i-1
    i = torch.arange(1, top + 1, device=o.device, dtype=torch.float64)
    k = torch.arange(top, device=o.device, dtype=torch.float64)
    terms = ((-1.0) ** k / torch.sqrt(k + 1.0))[None] * new_o[:, None] ** (k + 1.0)[None]  # [M, K]
    inner = terms @ binoms.T  # [M, I]: sum_k C(i-1, k) term_k
    denom = torch.where(i[None] <= n[:, None], inner, torch.zeros_like(inner)).sum(-1)
    new_scales = scales.to(torch.float64) * (o / denom)[:, None]
    return new_o.to(opacities.dtype), new_scales.to(scales.dtype)


@torch.no_grad()
def _share(params: Params, sampled: Tensor, min_opacity: float) -> None:
    """Give the drawn Gaussians ``sampled`` (with repeats) the opacity and scale of their copies."""
    ratios = torch.bincount(sampled, minlength=len(params["means"]))[sampled] + 1
    opa = torch.sigmoid(params["opacities"].flatten()[sampled])
    new_o, new_s = relocation(opa, torch.exp(params["scales"][sampled]), ratios)
    eps = torch.finfo(new_o.dtype).eps
    new_o = new_o.clamp(min_opacity, 1.0 - eps)
    params["opacities"].data[sampled] = torch.logit(new_o).reshape(params["opacities"].data[sampled].shape)
    params["scales"].data[sampled] = torch.log(new_s)


@torch.no_grad()
def relocate_dead(params: Params, optimizers: Optimizers, min_opacity: float) -> int:
    """Move every Gaussian at or below ``min_opacity`` onto a live one drawn by opacity; returns how many."""
    opa = torch.sigmoid(params["opacities"].flatten())
    dead = opa <= min_opacity
    n = int(dead.sum())
    alive = torch.where(~dead)[0]
    if n == 0 or len(alive) == 0:
        return 0
    sampled = alive[torch.multinomial(opa[alive], n, replacement=True)]
    _share(params, sampled, min_opacity)
    dead_idx = torch.where(dead)[0]

    def param_fn(_: str, p: Tensor) -> Tensor:
        p = p.clone()
        p[dead_idx] = p[sampled]
        return p

    def optim_fn(_: str, v: Tensor) -> Tensor:
        v = v.clone()
        v[sampled] = 0  # the drawn ones start afresh, as the copies that now share their place do
        v[dead_idx] = 0
        return v

    _update(param_fn, optim_fn, params, optimizers)
    return n


@torch.no_grad()
def add_by_opacity(params: Params, optimizers: Optimizers, cap_max: int, min_opacity: float) -> int:
    """Grow the count by 5 % (at most to ``cap_max``) with copies of Gaussians drawn by opacity."""
    count = len(params["means"])
    n = max(0, min(cap_max, int(1.05 * count)) - count)
    if n == 0:
        return 0
    opa = torch.sigmoid(params["opacities"].flatten())
    sampled = torch.multinomial(opa, n, replacement=True)
    _share(params, sampled, min_opacity)
    _update(
        lambda _, p: torch.cat([p, p[sampled]]),
        lambda _, v: torch.cat([_zeroed(v, sampled), v.new_zeros((n, *v.shape[1:]))]),
        params,
        optimizers,
    )
    return n


def _zeroed(v: Tensor, rows: Tensor) -> Tensor:
    v = v.clone()
    v[rows] = 0
    return v


@torch.no_grad()
def inject_noise(params: Params, scaler: float) -> None:
    """Add to each centre Gaussian noise shaped by its covariance, scaled by ``scaler`` and by a steep
    sigmoid of its transparency (only nearly transparent Gaussians wander)."""
    if scaler == 0 or len(params["means"]) == 0:
        return
    opa = torch.sigmoid(params["opacities"].flatten())
    R = quat_to_rotmat(F.normalize(params["quats"], dim=-1))
    s = torch.exp(params["scales"])
    cov = R @ torch.diag_embed(s * s) @ R.transpose(-1, -2)
    gate = torch.sigmoid(100.0 * ((1.0 - opa) - 0.995))
    noise = torch.randn_like(params["means"]) * (gate * scaler)[:, None]
    params["means"].add_(torch.einsum("nij,nj->ni", cov, noise))
