"""The language field: a d-dim feature per frozen Gaussian, trained so that the rendered feature map matches
per pixel the code of the track covering it (the paper's best-frame embedding, or per-frame targets)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from saaf.arrays import l2_normalise
from saaf.errors import SaafError
from saaf.features.stage import read_image_features
from saaf.hub import check_device
from saaf.io import read_torch, write_json, write_torch
from saaf.labels.base import part_roots, read_labels
from saaf.pipeline import Run, check_out_name, check_range

TARGETS = ("best-frame", "per-frame")
# Memory the views' rendering matrices may take (16 bytes per (pixel, Gaussian) pair with the transpose:
# 0.28 GB for the built-in scene's 21 views at 160x120 with its fast splat's 9k Gaussians); views beyond it
# are rasterized at every step instead, as large captures would otherwise need tens of GB.
MATRIX_BUDGET_BYTES = 2 << 30
LOSSES = ("l1", "cos", "l1+cos")


@dataclass
class FieldConfig:
    """Config of the language-field stage.

    Attributes:
        targets: "best-frame" (the code of each track's best-frame image feature in every frame; the paper)
            or "per-frame" (that frame's own image feature; the LangSplat-style target / ablation).
        steps: optimisation steps, one training view per step.
        visits_per_view: when > 0, at least this many steps per supervised training view (``steps``
            rises to it), so that a capture with more views gets as many looks at each (the fast preset's
            8: its 150 steps on the built-in scene's 18 training views; the 30-object room's 84 views at
            150 steps saw each under 2 times, and 600 steps took its held-out mIoU 0.801 -> 0.815, seed 1,
            fast). 0: ``steps`` as given.
        lr: Adam learning rate of the per-Gaussian features.
        loss: "l1" on the codes, "cos" (1 - cosine), or "l1+cos", on supervised pixels only. L1 is the
            default by measurement (benchmarks/field_bench.py, small run, 300 steps): held-out mean
            IoU 0.89 vs 0.36 with either cosine variant, which leaves the field far from its targets.
        normalize_targets: train towards unit-length codes. Queries score the field by cosine only, and the
            codes' norms (2-8 for the 8-d space) would otherwise take most of the steps to reach at
            Adam's fixed step size; measured on the small run, un-normalised targets left the lemon's
            rendered code at cosine 0.83 to its own prototype after 150 steps.
        scale: render resolution relative to the scene's images; None = 1 / SceneSpec.downscale (the splat's
            resolution; the fast preset's). 1.0 by measurement: queries render masks at the images' full
            resolution, and a field trained at half of it blurs small objects' edges (scene suite, full
            preset, paraphrases: small_s11 mIoU 0.872 -> 0.907, clutter15_s11 0.776 -> 0.793,
            kitchen_clutter_styled_s12 0.837 -> 0.840).
        interleave: each step supervises one of ``interleave**2`` interleaved pixel grids of its view
            (pixel (x, y) is in grid ``(y % k) * k + x % k``), visited in turn, so that a step at full
            resolution costs about what a ``1/k`` render does while every pixel is supervised over the steps
            (2: 5.7 vs 21 ms a step at 320x240, same mIoU to 0.001 on the three scenes above). 1: every
            supervised pixel at every step; None: the field's size over the splat's (``scale *
            downscale``, rounded; 2 at the defaults), so a step costs what a splat-size render does.
        autoencoder: run sub-folder of the space whose codes are the targets.
        out_name: run sub-folder (and stage name) written, so that baselines can sit beside "field".
        checkpoint_every: steps between resumable checkpoints in the stage's work folder.
        seed: seed of the view order and the feature initialisation.
        device: torch device of training (cpu, cuda, cuda:1): the features, targets and rendering
            matrices live there (the matrices are built on the CPU); language.pt is saved on the CPU.
    """

    targets: str = "best-frame"
    steps: int = 1500
    visits_per_view: float = 0.0
    lr: float = 0.02
    loss: str = "l1"
    normalize_targets: bool = True
    scale: float | None = 1.0
    interleave: int | None = None
    autoencoder: str = "autoencoder"
    out_name: str = "field"
    checkpoint_every: int = 100
    seed: int = 0
    device: str = "cpu"

    def __post_init__(self) -> None:
        # Before the stage touches the run: --out-name splat would otherwise replace the splat stage.
        self.validate()

    def validate(self) -> None:
        if self.targets not in TARGETS:
            raise SaafError("--targets", f"unknown target mode {self.targets!r}; choose {', '.join(TARGETS)}")
        if self.loss not in LOSSES:
            raise SaafError("--loss", f"unknown loss {self.loss!r}; choose {', '.join(LOSSES)}")
        check_range("--steps", self.steps, 1, integer=True)
        check_range("--visits-per-view", self.visits_per_view, 0)
        check_range("--lr", self.lr, above=0)
        check_range("--scale", self.scale, None, 1, above=0)
        check_range("--interleave", self.interleave, 1, 8, integer=True)
        check_range("--checkpoint-every", self.checkpoint_every, 1, integer=True)
        check_range("--seed", self.seed, 0, integer=True)
        check_out_name(self.out_name, "field")
        check_out_name(self.autoencoder, "autoencoder", "--autoencoder")
        check_device(self.device, "--device")


def load_splat(splat_dir: Path) -> dict[str, torch.Tensor]:
    """Activated Gaussians of the splat stage, read by :meth:`saaf.splat.gaussians.Gaussians.load` (the
    one reader of ``splat/checkpoint.pt``): means [N,3], quats [N,4] (unit, wxyz), scales [N,3] (metres),
    opacities [N] in (0, 1). The geometry is frozen, so nothing keeps a gradient."""
    from saaf.splat.gaussians import Gaussians

    with torch.no_grad():
        return {k: v.detach() for k, v in Gaussians.load(splat_dir).activated().items()}


def render_features(
    gs: dict[str, torch.Tensor], features: torch.Tensor, camera: Any
) -> tuple[torch.Tensor, torch.Tensor]:
    """Render ``features`` [N, d] of the Gaussians ``gs`` from ``camera``: ([H, W, d] map, [H, W] alpha)."""
    from saaf.splat import rasterize

    viewmats = torch.as_tensor(camera.w2c, dtype=torch.float32)[None]
    Ks = torch.as_tensor(camera.K, dtype=torch.float32)[None]
    colors, alphas, _ = rasterize(
        gs["means"],
        gs["quats"],
        gs["scales"],
        gs["opacities"],
        features,
        viewmats,
        Ks,
        int(camera.width),
        int(camera.height),
    )
    return colors[0], alphas[0, ..., 0]


@dataclass
class ViewMatrix:
    """The rendering matrix of one view's supervised pixels, ``matrix [P, N]``, and its transpose ``[N, P]``
    (sparse CSR both): the backward pass is a product with the transpose, which torch's own CSR autograd
    computes ~20x slower than a stored transpose (measured, 19200 x 9000, 0.9M non-zeros: 958 vs 54 ms)."""

    matrix: torch.Tensor
    transposed: torch.Tensor

    def to(self, device: torch.device | str) -> ViewMatrix:
        return ViewMatrix(self.matrix.to(device), self.transposed.to(device))

    @property
    def nbytes(self) -> int:
        return sum(
            t.element_size() * t.numel()
            for m in (self.matrix, self.transposed)
            for t in (m.crow_indices(), m.col_indices(), m.values())
        )


def view_matrix(gs: dict[str, torch.Tensor], camera: Any, pixels: np.ndarray) -> ViewMatrix:
    """The :class:`ViewMatrix` whose product with features ``[N, d]`` is what :func:`render_features`
    renders at ``pixels`` (flat ``y * width + x`` indices) of ``camera``.

    Its entries are the compositing weights ``alpha_i T_i`` of the C++ rasterizer, which depend on the
    (frozen) geometry only; the background is zero, as in :func:`render_features`.
    """
    from saaf.splat.cpu import render_weights

    viewmat = torch.as_tensor(camera.w2c, dtype=torch.float32)
    K = torch.as_tensor(camera.K, dtype=torch.float32)
    matrix, transposed = render_weights(
        gs["means"], gs["quats"], gs["scales"], gs["opacities"], viewmat, K, int(camera.width),
        int(camera.height), torch.as_tensor(pixels, dtype=torch.long),
    )  # fmt: skip
    return ViewMatrix(matrix, transposed)


class _Rows(torch.autograd.Function):
    @staticmethod
    def forward(ctx, features: torch.Tensor, matrix: torch.Tensor, transposed: torch.Tensor) -> torch.Tensor:
        ctx.transposed = transposed
        return matrix @ features

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        return ctx.transposed @ grad.contiguous(), None, None


def render_rows(view: ViewMatrix, features: torch.Tensor) -> torch.Tensor:
    """Rendered features ``[P, d]`` of a :class:`ViewMatrix`, differentiable in ``features [N, d]``."""
    return _Rows.apply(features, view.matrix, view.transposed)


def resample_ids(ids: np.ndarray, width: int, height: int) -> np.ndarray:
    """Nearest-neighbour resample of an [H, W] id map to [height, width], sampling at pixel centres."""
    h, w = ids.shape
    if (w, h) == (width, height):
        return ids
    ys = np.minimum(((np.arange(height) + 0.5) * h / height).astype(np.int64), h - 1)
    xs = np.minimum(((np.arange(width) + 0.5) * w / width).astype(np.int64), w - 1)
    return ids[ys[:, None], xs[None, :]]


def pixel_grids(pixels: np.ndarray, width: int, k: int) -> list[np.ndarray]:
    """Indices into ``pixels`` (flat ``y * width + x``) of each of the ``k * k`` interleaved grids, pixel
    (x, y) in grid ``(y % k) * k + x % k``; empty grids left out. Every pixel is in exactly one."""
    grid = ((pixels // width) % k) * k + (pixels % width) % k
    return [g for g in (np.flatnonzero(grid == i) for i in range(k * k)) if len(g)]


def track_codes(
    image_feats: dict[str, np.ndarray],
    tracks: list[Any],
    space: Any,
    targets: str,
    normalize: bool = False,
    roots: dict[int, int] | None = None,
) -> dict[tuple[int, int], np.ndarray]:
    """Target code per (track id, frame index): the best-frame code for every frame, or each frame's own.

    image_feats is ``features/image.npz`` (feats [K, D], track_ids [K], frame_idx [K]). A frame without its
    own feature row falls back to the track's best-frame code. ``normalize`` scales every code to unit length.
    ``roots`` (track -> root, ``saaf.labels.base.part_roots``): the pixels of a fragment and of its root get
    the root's code, so one object split in two tracks renders as one; a root with fragments takes as its
    best frame its largest image row (the whole object's crop, the row its prototype is the code of).
    """
    roots = {int(k): int(v) for k, v in (roots or {}).items()}
    whole = {r for t, r in roots.items() if t != r}
    codes = np.asarray(space.encode(image_feats["feats"].astype(np.float32)), np.float32)
    if normalize:
        codes = l2_normalise(codes, dtype=codes.dtype)
    row = {
        (int(t), int(f)): k
        for k, (t, f) in enumerate(zip(image_feats["track_ids"], image_feats["frame_idx"], strict=True))
    }
    best_frame = {int(tr.id): int(tr.best_frame) for tr in tracks}
    ids = np.asarray(image_feats["track_ids"], np.int64)
    areas = image_feats.get("areas")
    for r in whole:
        if areas is not None and (ids == r).any():
            k = int(np.flatnonzero(ids == r)[np.argmax(np.asarray(areas)[ids == r])])
            best_frame[r] = int(image_feats["frame_idx"][k])
    out: dict[tuple[int, int], np.ndarray] = {}
    for tr in tracks:
        tid = roots.get(int(tr.id), int(tr.id))
        best = row.get((tid, best_frame.get(tid, int(tr.best_frame))))
        if best is None:
            raise SaafError(
                "features/image.npz", f"no feature for track {tid} in its best frame {best_frame.get(tid)}"
            )
        for f in (int(k) for k in tr.areas):
            k = row.get((tid, f), best) if targets == "per-frame" else best
            out[(tr.id, f)] = codes[k]
    return out


def _loss(pred: torch.Tensor, target: torch.Tensor, kind: str) -> torch.Tensor:
    """Loss between rendered [P, d] and target [P, d] codes of the supervised pixels."""
    parts = []
    if "l1" in kind:
        parts.append((pred - target).abs().mean())
    if "cos" in kind:
        parts.append((1.0 - torch.nn.functional.cosine_similarity(pred, target, dim=-1, eps=1e-6)).mean())
    return sum(parts)


def train_field(run: Run, cfg: FieldConfig, out_dir: Path, work_dir: Path) -> dict[str, Any]:
    """Train the language field of ``run`` on its splat, tracks, features and space into ``out_dir``
    (``language.pt``, ``history.json``), resuming from a checkpoint in ``work_dir``; returns the summary."""
    from tqdm import tqdm

    from saaf.autoencoder.space import TrainedModel
    from saaf.tracks import TrackSet

    scene = run.scene()
    gs = load_splat(run.stage_dir("splat"))
    trackset = TrackSet.load(run.stage_dir("tracks"))
    space = TrainedModel.load(run.stage_dir(cfg.autoencoder))  # its codes: the field reads no threshold
    image_feats = read_image_features(run.stage_dir("features"))
    roots = part_roots(read_labels(run.stage_dir("labels")))
    codes = track_codes(image_feats, trackset.tracks, space, cfg.targets, cfg.normalize_targets, roots)
    d = int(space.model.config.code_dim)
    scale = cfg.scale if cfg.scale is not None else 1.0 / scene.downscale
    dev = torch.device(cfg.device)

    train, _ = scene.split()
    views = [i for i in train if i in set(trackset.frames)]
    if not views:
        raise SaafError(run.stage_dir("tracks"), "no tracked frame among the training views")
    # Per view and pixel grid (cfg.interleave): the supervised pixels' rendering matrix at training
    # resolution and their target codes. The Gaussians are frozen, so a render is linear in the
    # features: one sparse product per step replaces a projection, a rasterization and its backward
    # (same values, to float rounding).
    data: list[list[tuple[Any, torch.Tensor]]] = []
    k = cfg.interleave or max(1, round(scale * scene.downscale))
    budget = MATRIX_BUDGET_BYTES
    for i in views:
        cam = scene.frames[i].camera.scaled(scale) if scale != 1.0 else scene.frames[i].camera
        ids = resample_ids(np.asarray(trackset.id_map(i)), cam.width, cam.height).reshape(-1)
        sel = np.flatnonzero(ids > 0)
        if len(sel) == 0:
            continue
        table = {t: codes[(t, i)] for t in np.unique(ids[sel]).tolist() if (t, i) in codes}
        sel = sel[np.isin(ids[sel], list(table))]
        if len(sel) == 0:
            continue
        present = np.array(sorted(table))
        stacked = np.stack([table[t] for t in present.tolist()])
        target = stacked[np.searchsorted(present, ids[sel])]
        grids = []
        for part in pixel_grids(sel, cam.width, k):
            px, tg = sel[part], target[part]
            view: ViewMatrix | tuple[Any, torch.Tensor] | None = None
            if budget > 0:
                view = view_matrix(gs, cam, px).to(dev)  # the C++ kernel builds it on the CPU
                budget -= view.nbytes
            if view is None or budget < 0:  # over the budget: this view and the rest render every step
                view, budget = (cam, torch.from_numpy(px).to(dev)), 0
            grids.append((view, torch.from_numpy(tg).to(dev)))
        data.append(grids)
    if not data:
        raise SaafError(run.stage_dir("tracks"), "the training views have no tracked pixels to supervise")

    steps = field_steps(cfg, len(data))
    gs = {k: v.to(dev) for k, v in gs.items()}  # for views past the budget, rasterized on dev
    # Zero start: Gaussians that no supervised pixel sees keep a zero feature and never match a query.
    features = torch.zeros(len(gs["means"]), d, device=dev, requires_grad=True)
    opt = torch.optim.Adam([features], lr=cfg.lr)
    # The view order is fixed by the seed up front, so a resumed run visits the same views.
    order = np.random.default_rng(cfg.seed).integers(len(data), size=steps)
    # Each visit of a view takes its next pixel grid: the n-th visit of view v supervises grid n % k^2.
    visit = np.zeros(steps, np.int64)
    seen = np.zeros(len(data), np.int64)
    for s, v in enumerate(order):
        visit[s], seen[v] = seen[v], seen[v] + 1
    history: list[float] = []
    start = 0
    ckpt = work_dir / "checkpoint.pt"
    if ckpt.exists():
        state = read_torch(ckpt)
        with torch.no_grad():
            features.copy_(state["features"])
        opt.load_state_dict(state["optimizer"])
        start = int(state["step"])
        history = [float(x) for x in state["history"].tolist()]

    bar = tqdm(range(start, steps), desc=f"field ({cfg.targets})", initial=start, total=steps)
    for step in bar:
        grids = data[order[step]]
        view, target = grids[visit[step] % len(grids)]
        loss = _loss(_predict(gs, view, features), target, cfg.loss)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        history.append(loss.item())
        if step % 10 == 0:
            bar.set_postfix(loss=f"{np.mean(history[-10:]):.4f}")
        if (step + 1) % cfg.checkpoint_every == 0 and step + 1 < steps:
            write_torch(
                ckpt,
                {
                    "features": features.detach().cpu().clone(),
                    "optimizer": opt.state_dict(),
                    "step": torch.tensor(step + 1),
                    "history": torch.tensor(history),
                },
            )
    bar.close()

    with torch.no_grad():
        agreement = _agreement(gs, features, [g for grids in data for g in grids[:1]])
    feats = features.detach().cpu().clone()
    write_torch(
        out_dir / "language.pt",
        {
            "features": feats,
            "code_dim": d,
            "autoencoder": cfg.autoencoder,
            "targets": cfg.targets,
            "config": dataclasses.asdict(cfg),
        },
    )
    summary = {
        "targets": cfg.targets,
        "code_dim": d,
        "gaussians": len(feats),
        "views": len(data),
        "steps": steps,
        "scale": scale,
        "interleave": k,
        "final_loss": float(np.mean(history[-20:])),
        "train_cosine": agreement,
    }
    write_json(out_dir / "history.json", {"loss": history, "summary": summary})
    return summary


def field_steps(cfg: FieldConfig, views: int) -> int:
    """The steps a field of ``views`` supervised training views takes: ``cfg.steps``, raised to
    ``cfg.visits_per_view`` per view when that is set."""
    return max(cfg.steps, math.ceil(cfg.visits_per_view * views)) if cfg.visits_per_view > 0 else cfg.steps


def _predict(gs: dict[str, torch.Tensor], view: Any, features: torch.Tensor) -> torch.Tensor:
    """Rendered features ``[P, d]`` of a view's supervised pixels: ``view`` is a :class:`ViewMatrix`, or
    ``(camera, pixels)`` for a view past the matrices' memory budget, which is rasterized instead."""
    if isinstance(view, ViewMatrix):
        return render_rows(view, features)
    camera, pixels = view
    return render_features(gs, features, camera)[0].reshape(-1, features.shape[1])[pixels]


def _agreement(gs: dict[str, torch.Tensor], features: torch.Tensor, data: list) -> float:
    """Mean cosine between rendered and target codes over the supervised pixels of up to 8 training views."""
    vals = []
    for view, target in data[:: max(1, len(data) // 8)]:
        pred = _predict(gs, view, features)
        vals.append(torch.nn.functional.cosine_similarity(pred, target, dim=-1).mean())
    return float(torch.stack(vals).mean())
