"""Densification: a re-implementation of gsplat 1.5's ``DefaultStrategy`` (same hooks, state and rules).

Written here because gsplat is an optional CUDA extra: ``gsplat.strategy`` imports its CUDA wrapper
(``gsplat.cuda._wrapper``) at module load, and CPU-only installs do not have gsplat at all. The hooks
and ``meta`` keys are gsplat's, so either strategy drives either rasterizer. Differences: an optional cap
on the number of Gaussians, and the opacity reset actually fires (gsplat 1.5.3 writes
``step % reset_every == 0 & step > 0``, which Python parses as a chained comparison that is never true).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from saaf.splat.torch_ref import quat_to_rotmat

Params = dict[str, torch.nn.Parameter]
Optimizers = dict[str, torch.optim.Optimizer]


@dataclass
class DefaultStrategy:
    """Clone small / split large Gaussians with high image-plane gradients, prune transparent or huge ones.

    Defaults are gsplat's (``SplatConfig.strategy`` holds saaf's). ``max_gaussians`` (0 = no cap) limits
    growth: when more Gaussians qualify than fit, the ones with the highest gradients grow.

    Attributes:
        prune_opa: Gaussians below this opacity are pruned.
        grow_grad2d: image-plane gradient above which a Gaussian is cloned (small) or split (large).
        grow_scale3d: a growing Gaussian larger than this fraction of the scene size is split, else cloned.
        prune_scale3d: Gaussians wider than this fraction of the scene size are pruned after step reset_every.
        refine_start_iter: first step of densification.
        refine_stop_iter: last step of densification (saaf splat: <= 0 means 70% of the steps).
        reset_every: opacity reset period (steps).
        refine_every: steps between densification rounds.
        absgrad: accumulate absolute gradients (gsplat's absgrad mode).
        max_gaussians: growth never exceeds this many Gaussians (0 = no cap).
        key_for_gradient: the ``info`` entry whose gradient is accumulated.
    """

    prune_opa: float = 0.005
    grow_grad2d: float = 0.0002
    grow_scale3d: float = 0.01
    prune_scale3d: float = 0.1
    refine_start_iter: int = 500
    refine_stop_iter: int = 15_000
    reset_every: int = 3000
    refine_every: int = 100
    absgrad: bool = False
    max_gaussians: int = 0
    key_for_gradient: str = "means2d"

    def initialize_state(self, scene_scale: float = 1.0) -> dict[str, Any]:
        """Running state: summed gradient norms and visibility counts per Gaussian (made lazily)."""
        return {"grad2d": None, "count": None, "scene_scale": scene_scale}

    def check_sanity(self, params: Params, optimizers: Optimizers) -> None:
        """Every trainable parameter has one single-group optimizer; geometry keys are present."""
        check_sanity(params, optimizers)

    def step_pre_backward(
        self, params: Params, optimizers: Optimizers, state: dict[str, Any], step: int, info: dict[str, Any]
    ) -> None:
        """Keep the gradient of ``info['means2d']`` (a non-leaf tensor) for :meth:`step_post_backward`."""
        info[self.key_for_gradient].retain_grad()

    def step_post_backward(
        self,
        params: Params,
        optimizers: Optimizers,
        state: dict[str, Any],
        step: int,
        info: dict[str, Any],
        packed: bool = False,
    ) -> dict[str, int]:
        """Accumulate statistics; every ``refine_every`` steps grow and prune; reset opacities periodically.

        Returns counts of what changed this step (``duplicated``, ``split``, ``pruned``).
        """
        done = {"duplicated": 0, "split": 0, "pruned": 0}
        if step >= self.refine_stop_iter:
            return done
        self._update_state(params, state, info, packed)
        if step > self.refine_start_iter and step % self.refine_every == 0:
            done["duplicated"], done["split"] = self._grow(params, optimizers, state)
            done["pruned"] = self._prune(params, optimizers, state, step)
            state["grad2d"].zero_()
            state["count"].zero_()
        if step > 0 and step % self.reset_every == 0:
            reset_opacity(params, optimizers, state, self.prune_opa * 2.0)
        return done

    def _update_state(
        self, params: Params, state: dict[str, Any], info: dict[str, Any], packed: bool
    ) -> None:
        m2d = info[self.key_for_gradient]
        grads = (m2d.absgrad if self.absgrad else m2d.grad).clone()
        # Normalise to [-1, 1] screen space as gsplat does, so that thresholds carry over.
        grads[..., 0] *= info["width"] / 2.0 * info["n_cameras"]
        grads[..., 1] *= info["height"] / 2.0 * info["n_cameras"]
        n = len(params["means"])
        if state["grad2d"] is None or len(state["grad2d"]) != n:
            state["grad2d"] = torch.zeros(n, device=grads.device)
            state["count"] = torch.zeros(n, device=grads.device)
        if packed:
            ids, grads = info["gaussian_ids"], grads
        else:
            sel = (info["radii"] > 0).all(dim=-1)  # [C, N]
            ids, grads = torch.where(sel)[1], grads[sel]
        state["grad2d"].index_add_(0, ids, grads.norm(dim=-1))
        state["count"].index_add_(0, ids, torch.ones_like(ids, dtype=torch.float32))

    @torch.no_grad()
    def _grow(self, params: Params, optimizers: Optimizers, state: dict[str, Any]) -> tuple[int, int]:
        grads = state["grad2d"] / state["count"].clamp_min(1)
        high = grads > self.grow_grad2d
        if self.max_gaussians > 0:
            room = max(self.max_gaussians - len(grads), 0)
            if int(high.sum()) > room:
                # A split adds one Gaussian net and so does a duplicate: keep the steepest `room`.
                keep = (
                    torch.topk(torch.where(high, grads, -1.0), room).indices if room else grads.new_empty(0)
                )
                high = torch.zeros_like(high)
                high[keep.long()] = True
        small = torch.exp(params["scales"]).max(dim=-1).values <= self.grow_scale3d * state["scene_scale"]
        is_dupli, is_split = high & small, high & ~small
        n_dupli, n_split = int(is_dupli.sum()), int(is_split.sum())
        if n_dupli:
            duplicate(params, optimizers, state, is_dupli)
            is_split = torch.cat([is_split, is_split.new_zeros(n_dupli)])
        if n_split:
            split(params, optimizers, state, is_split)
        return n_dupli, n_split

    @torch.no_grad()
    def _prune(self, params: Params, optimizers: Optimizers, state: dict[str, Any], step: int) -> int:
        prune = torch.sigmoid(params["opacities"].flatten()) < self.prune_opa
        if step > self.reset_every:
            prune |= (
                torch.exp(params["scales"]).max(dim=-1).values > self.prune_scale3d * state["scene_scale"]
            )
        n = int(prune.sum())
        if n:
            remove(params, optimizers, state, prune)
        return n


def check_sanity(params: Params, optimizers: Optimizers) -> None:
    """What either strategy needs: one optimizer per trainable parameter, and the geometry keys."""
    trainable = {k for k, p in params.items() if p.requires_grad}
    if trainable != set(optimizers):
        raise ValueError(f"params {sorted(trainable)} and optimizers {sorted(optimizers)} differ")
    for key in ("means", "scales", "quats", "opacities"):
        if key not in params:
            raise ValueError(f"'{key}' is required in params")


@torch.no_grad()
def _update(
    param_fn: Callable[[str, Tensor], Tensor],
    optim_fn: Callable[[str, Tensor], Tensor],
    params: Params,
    optimizers: Optimizers,
    names: list[str] | None = None,
) -> None:
    """Replace parameters and carry (or reset) their Adam moments along."""
    for name in names or list(params):
        old = params[name]
        new = torch.nn.Parameter(param_fn(name, old.data), requires_grad=old.requires_grad)
        params[name] = new
        opt = optimizers.get(name)
        if opt is None:
            continue
        st = opt.state.pop(old, {})
        for key, v in list(st.items()):
            if key != "step" and isinstance(v, Tensor) and v.dim() > 0:
                st[key] = optim_fn(key, v)
        opt.param_groups[0]["params"] = [new]
        opt.state[new] = st


def _extend_state(state: dict[str, Any], fn: Callable[[Tensor], Tensor]) -> None:
    for k, v in state.items():
        if isinstance(v, Tensor):
            state[k] = fn(v)


@torch.no_grad()
def duplicate(params: Params, optimizers: Optimizers, state: dict[str, Any], mask: Tensor) -> None:
    """Append copies of the masked Gaussians (fresh optimizer moments)."""
    sel = torch.where(mask)[0]
    _update(
        lambda _, p: torch.cat([p, p[sel]]),
        lambda _, v: torch.cat([v, v.new_zeros((len(sel), *v.shape[1:]))]),
        params,
        optimizers,
    )
    _extend_state(state, lambda v: torch.cat([v, v[sel]]))


@torch.no_grad()
def split(params: Params, optimizers: Optimizers, state: dict[str, Any], mask: Tensor) -> None:
    """Replace each masked Gaussian by two samples from it, with scales divided by 1.6 (3DGS)."""
    sel, rest = torch.where(mask)[0], torch.where(~mask)[0]
    scales = torch.exp(params["scales"][sel])
    R = quat_to_rotmat(F.normalize(params["quats"][sel], dim=-1))
    samples = torch.einsum("nij,nj,bnj->bni", R, scales, torch.randn(2, len(sel), 3, device=scales.device))

    def param_fn(name: str, p: Tensor) -> Tensor:
        if name == "means":
            new = (p[sel] + samples).reshape(-1, 3)
        elif name == "scales":
            new = torch.log(scales / 1.6).repeat(2, 1)
        else:
            new = p[sel].repeat([2] + [1] * (p.dim() - 1))
        return torch.cat([p[rest], new])

    _update(
        param_fn,
        lambda _, v: torch.cat([v[rest], v.new_zeros((2 * len(sel), *v.shape[1:]))]),
        params,
        optimizers,
    )
    _extend_state(state, lambda v: torch.cat([v[rest], v[sel].repeat([2] + [1] * (v.dim() - 1))]))


@torch.no_grad()
def remove(params: Params, optimizers: Optimizers, state: dict[str, Any], mask: Tensor) -> None:
    """Drop the masked Gaussians."""
    keep = torch.where(~mask)[0]
    _update(lambda _, p: p[keep], lambda _, v: v[keep], params, optimizers)
    _extend_state(state, lambda v: v[keep])


@torch.no_grad()
def reset_opacity(params: Params, optimizers: Optimizers, state: dict[str, Any], value: float) -> None:
    """Clamp opacities to at most ``value`` (post-sigmoid) and zero their optimizer moments."""
    cap = float(torch.logit(torch.tensor(value)))
    _update(
        lambda _, p: p.clamp(max=cap), lambda _, v: torch.zeros_like(v), params, optimizers, ["opacities"]
    )
