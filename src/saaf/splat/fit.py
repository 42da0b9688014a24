"""The ``splat`` stage: fit RGB Gaussians to a scene's train views (L1 + D-SSIM, Adam, densification)."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import torch
import torch.nn.functional as F
import tyro
from torch import Tensor
from tqdm import tqdm

from saaf.errors import SaafError
from saaf.io import read_torch, write_torch
from saaf.pipeline import check_range, option_name
from saaf.scene.camera import Camera
from saaf.scene.scene import Scene
from saaf.splat.frames import check_frame_name
from saaf.splat.gaussians import Gaussians
from saaf.splat.mcmc import MCMCStrategy
from saaf.splat.rasterize import rasterize
from saaf.splat.sh import num_sh_bases, rgb_to_sh0
from saaf.splat.strategy import DefaultStrategy

PARAM_KEYS = ("means", "quats", "scales", "opacities", "sh0", "shN")
RANDOM_INITS = ("box", "rays")


@dataclass
class SplatConfig:
    """Settings of ``saaf splat`` (defaults fit the built-in 320x240 scene at half size in minutes).

    Attributes:
        steps: optimisation steps, one train view each.
        time_budget_s: when > 0, the fit also ends after this many seconds (this process's, counted from
            the start of the fit, images loaded included) and its schedule follows whichever of steps and
            time is further along: the centres' learning rate decays and densification stops (at 70%) by
            that fraction, so a time-limited fit still ends annealed. 0: steps only.
        init_points: Gaussians to start from (subsampled COLMAP points, depth points or random).
        sh_degree: degree of the view-dependent colour (0 = constant colour, fastest).
        ssim_lambda: weight of D-SSIM in the loss ``(1 - l) L1 + l (1 - SSIM)``.
        lr_means: Adam learning rate of the centres (3DGS value), scaled by the scene size; it decays
            exponentially to ``lr_means_final`` over the run.
        lr_means_final: the centres' learning rate at the last step.
        lr_scales: Adam learning rate of the log-scales (3DGS value).
        lr_quats: Adam learning rate of the rotations (3DGS value).
        lr_opacities: Adam learning rate of the opacity logits (3DGS value).
        lr_sh0: Adam learning rate of the constant colour (3DGS value).
        lr_shN: Adam learning rate of the higher SH coefficients (3DGS value: lr_sh0 / 20).
        init_opacity: starting opacity of every Gaussian.
        random_init: where a scene without sparse points or depth (NeRF-synthetic) starts: "box", uniform
            random points in the scene box with grey colours (3DGS's initialisation of synthetic scenes), or
            "rays", points on random rays of the train cameras (saaf's earlier rule).
        random_background: each step renders on a random colour and compares with the image composited on
            that colour (3DGS's --random_background), so that transparent Gaussians cannot pass for the
            background; images without alpha train as they are. Evaluation uses the scene's background.
        init_box: the scene box of random_init "box", (xmin, ymin, zmin, xmax, ymax, zmax) in world units;
            unset: a cube around the point the cameras look at, as wide as the median camera sees at its
            distance (NeRF-synthetic: about +-1.45, where 3DGS uses +-1.3).
        depth_top_up: a scene whose sparse points are fewer than ``init_points`` and that has depth maps
            starts from all its points plus depth points up to ``init_points`` (the synthetic scenes
            write 4000 points: the 30-object room's small objects had 0-6 of them, and kept 0-5
            Gaussians after a fast fit).
        scale_to_pixels: ``init_points`` and the cap on the Gaussians (``strategy.max_gaussians``,
            ``mcmc.cap_max``) are for training views of ``saaf.scene.limits.SPLAT_REFERENCE_PIXELS``
            (160x120, the built-in scene at downscale 2, where they were chosen); views with more pixels
            get proportionally more, up to ``saaf.scene.limits.MAX_SCALED_GAUSSIANS``
            (``saaf.scene.limits.scaled_count``), so that a Gaussian covers about as many pixels at any
            image size. False (``saaf splat``'s default): the counts as given; ``saaf fit``'s presets
            set True.
        strategy: densification (gsplat's DefaultStrategy rules and names), at saaf's schedule: from
            step 300, every 100 steps, until 70% of the steps, at most 20000 Gaussians.
        densify: "default" (``strategy``: clone, split and prune by image-plane gradients) or "mcmc"
            (``mcmc``: a fixed budget placed by relocation and noise, gsplat's MCMCStrategy).
        mcmc: the MCMC strategy, at saaf's schedule (from step 300, every 100 steps, until 70% of the
            steps, at most 20000 Gaussians, as ``strategy``).
        checkpoint_every: a resumable checkpoint goes to the run's work folder this often.
        backend: rasterizer backend ("auto": gsplat on CUDA, the C++ kernel on CPU).
        device: "cpu" or "cuda".
        seed: seeds initialisation, view order and splits.
        from_: a 3DGS PLY trained elsewhere (INRIA 3DGS, gsplat, nerfstudio's ns-export gaussian-splat; SH
            degree 0-3, any property order, ascii or binary) to use instead of fitting: checked against the
            scene's cameras (held-out PSNR; an error names the frame it seems to be in). The stage digest
            holds its content hash.
        from_frame: the frame the --from PLY is written in, brought into the scene's: "scene" (as it is),
            "flip-yz", "y-up", "z-up", "nerfstudio", "nerfstudio-colmap", "gsplat" (each computed from the
            scene's cameras as that tool does) or "scale:S".
    """

    steps: int = 2000
    time_budget_s: float = 0.0
    init_points: int = 15_000
    sh_degree: int = 0
    ssim_lambda: float = 0.2
    lr_means: float = 1.6e-4
    lr_means_final: float = 1.6e-6
    lr_scales: float = 5e-3
    lr_quats: float = 1e-3
    lr_opacities: float = 5e-2
    lr_sh0: float = 2.5e-3
    lr_shN: float = 2.5e-3 / 20
    init_opacity: float = 0.1
    random_init: str = "box"
    random_background: bool = False
    init_box: tuple[float, float, float, float, float, float] | None = None
    depth_top_up: bool = True
    scale_to_pixels: bool = False
    strategy: DefaultStrategy = dataclasses.field(
        default_factory=lambda: DefaultStrategy(
            refine_start_iter=300, refine_stop_iter=0, max_gaussians=20_000
        )
    )
    densify: str = "default"
    mcmc: MCMCStrategy = dataclasses.field(
        default_factory=lambda: MCMCStrategy(cap_max=20_000, refine_start_iter=300, refine_stop_iter=0)
    )
    checkpoint_every: int = 500
    backend: str = "auto"
    device: str = "cpu"
    seed: int = 0
    from_: Annotated[Path | None, tyro.conf.arg(name="from")] = None
    from_frame: str = "scene"

    def __post_init__(self) -> None:
        check_config(self)  # before the stage touches the run


DENSIFY = ("default", "mcmc")


def check_config(cfg: SplatConfig) -> None:
    if cfg.steps < 0:
        raise SaafError("--steps", f"must be >= 0, got {cfg.steps}")
    if cfg.init_points < 1:
        raise SaafError("--init-points", f"must be positive, got {cfg.init_points}")
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if f.name.startswith("lr_") and not (math.isfinite(value) and value >= 0):
            raise SaafError(f.name, f"learning rate must be finite and >= 0, got {value}")
    if not 0 <= cfg.sh_degree <= 3:
        raise SaafError("--sh-degree", f"must be 0..3, got {cfg.sh_degree}")
    check_range("--ssim-lambda", cfg.ssim_lambda, 0, 1)
    check_range("--time-budget-s", cfg.time_budget_s, 0)
    check_range("--init-opacity", cfg.init_opacity, above=0, hi=0.999)
    if cfg.random_init not in RANDOM_INITS:
        raise SaafError("--random-init", f"must be one of {', '.join(RANDOM_INITS)}, got {cfg.random_init!r}")
    if cfg.init_box is not None:
        box = np.asarray(cfg.init_box, dtype=np.float64)
        if box.shape != (6,) or not np.isfinite(box).all() or not (box[3:] > box[:3]).all():
            raise SaafError(
                "--init-box", f"must be xmin ymin zmin xmax ymax zmax with max > min, got {cfg.init_box}"
            )
    st = cfg.strategy
    for name in ("prune_opa", "grow_grad2d", "grow_scale3d", "prune_scale3d"):
        check_range("--strategy." + option_name(name)[2:], getattr(st, name), 0)
    for name in ("refine_start_iter", "refine_every", "reset_every", "max_gaussians"):
        check_range(
            "--strategy." + option_name(name)[2:],
            getattr(st, name),
            int(name == "refine_every"),
            integer=True,
        )
    check_range("--strategy.refine-stop-iter", st.refine_stop_iter, integer=True)
    if cfg.densify not in DENSIFY:
        raise SaafError("--densify", f"must be one of {', '.join(DENSIFY)}, got {cfg.densify!r}")
    mc = cfg.mcmc
    for name in ("noise_lr", "opacity_reg", "scale_reg"):
        check_range("--mcmc." + option_name(name)[2:], getattr(mc, name), 0)
    check_range("--mcmc.min-opacity", mc.min_opacity, above=0, hi=0.999)
    for name in ("cap_max", "refine_start_iter", "refine_every"):
        check_range("--mcmc." + option_name(name)[2:], getattr(mc, name), 1, integer=True)
    check_range("--mcmc.refine-stop-iter", mc.refine_stop_iter, integer=True)
    for name in ("checkpoint_every", "seed"):
        check_range(option_name(name), getattr(cfg, name), 0, integer=True)
    if cfg.from_ is not None:
        cfg.from_ = Path(cfg.from_)
        if not cfg.from_.is_file():
            raise SaafError("--from", f"{cfg.from_}: PLY file not found")
    check_frame_name(cfg.from_frame)
    if cfg.from_frame != "scene" and cfg.from_ is None:
        raise SaafError("--from-frame", "applies to a --from PLY only")
    if not isinstance(cfg.device, str) or not (cfg.device == "cpu" or cfg.device.startswith("cuda")):
        raise SaafError("--device", f"must be cpu or cuda, got {cfg.device!r}")
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise SaafError(
            "--device", f"{cfg.device}: no CUDA device is available to this process; use --device cpu"
        )


@dataclass
class _View:
    index: int
    camera: Camera
    image: Tensor  # [H, W, 3] on the scene's background
    on_black: Tensor | None = None  # [H, W, 3] composited on black (premultiplied colour)
    transparency: Tensor | None = None  # [H, W, 1] 1 - alpha

    def composited(self, background: Tensor) -> Tensor:
        """The image on ``background`` [1, 3] (``image`` when the alpha was not loaded)."""
        if self.on_black is None or self.transparency is None:
            return self.image
        return self.on_black + self.transparency * background


def _downscaled(img: np.ndarray, downscale: int, w: int, h: int, device: str) -> Tensor:
    t = torch.from_numpy(img)
    if downscale > 1:
        t = t[: h * downscale, : w * downscale]
        t = F.avg_pool2d(t.permute(2, 0, 1)[None], downscale)[0].permute(1, 2, 0)
    return t.contiguous().to(device)


def load_views(
    scene: Scene, indices: list[int], downscale: int, device: str = "cpu", alpha: bool = False
) -> list[_View]:
    """Images at 1/downscale (area average) with matching cameras; with ``alpha`` also each image on black
    and its transparency, which :meth:`_View.composited` puts another background behind."""
    views = []
    for i in indices:
        cam = scene.frames[i].camera
        if cam.width <= 0 or cam.height <= 0:
            raise SaafError(scene.frames[i].image_path, f"zero-size image ({cam.width}x{cam.height})")
        if alpha:
            # Composited on black and on white, an RGBA image differs by exactly 1 - alpha.
            black = scene.frames[i].load_image((0.0, 0.0, 0.0))
            clear = (scene.frames[i].load_image((1.0, 1.0, 1.0)) - black).mean(-1, keepdims=True)
            img = black + clear * np.asarray(scene.background_color, np.float32)
        else:
            img = scene.load_image(i)
        if img.size == 0:
            raise SaafError(scene.frames[i].image_path, "zero-size image")
        w, h = cam.width // downscale, cam.height // downscale
        if w < 1 or h < 1:
            raise SaafError(
                "--downscale", f"{downscale} leaves no pixels of a {cam.width}x{cam.height} image"
            )
        if downscale > 1:
            cam = cam.scaled(1.0 / downscale)
            cam = Camera(K=cam.K, w2c=cam.w2c, width=w, height=h, dist=cam.dist)
        view = _View(i, cam, _downscaled(img, downscale, w, h, device))
        if alpha:
            view.on_black = _downscaled(black, downscale, w, h, device)
            view.transparency = _downscaled(np.ascontiguousarray(clear), downscale, w, h, device)
        views.append(view)
    return views


def pixel_budget(cfg: SplatConfig, scene: Scene) -> tuple[SplatConfig, dict[str, Any]]:
    """``cfg`` with ``init_points`` and the Gaussian caps grown with the scene's training-view pixels
    (``SplatConfig.scale_to_pixels``, ``saaf.scene.limits.scaled_count``), and what was chosen."""
    from saaf.scene.limits import pixel_factor, scaled_count

    cam = scene.frames[0].camera
    w, h, d = cam.width, cam.height, scene.downscale
    note: dict[str, Any] = {"pixel_factor": round(pixel_factor(w, h, d), 3), "scaled": cfg.scale_to_pixels}
    if cfg.scale_to_pixels:
        st, mc = cfg.strategy, cfg.mcmc
        cfg = dataclasses.replace(
            cfg,
            init_points=scaled_count(cfg.init_points, w, h, d),
            strategy=dataclasses.replace(st, max_gaussians=scaled_count(st.max_gaussians, w, h, d)),
            mcmc=dataclasses.replace(mc, cap_max=scaled_count(mc.cap_max, w, h, d)),
        )
    cap = cfg.mcmc.cap_max if cfg.densify == "mcmc" else cfg.strategy.max_gaussians
    note.update(init_points=cfg.init_points, max_gaussians=cap)
    return cfg, note


def scene_scale(cameras: list[Camera]) -> float:
    """1.1 x the largest distance of a camera from the cameras' centroid (3DGS / gsplat)."""
    centres = np.stack([c.center for c in cameras])
    return float(1.1 * np.linalg.norm(centres - centres.mean(0), axis=1).max()) or 1.0


def initial_points(scene: Scene, train: list[int], cfg: SplatConfig) -> tuple[np.ndarray, np.ndarray, str]:
    """Starting points [P,3] and colours [P,3] in [0,1]: COLMAP points, else depth, else random
    (``cfg.random_init``); and which of them ("points", "depth", "random-box", "random-rays")."""
    rng = np.random.default_rng(cfg.seed)
    if scene.points_xyz is not None and len(scene.points_xyz) > 0:
        xyz = np.asarray(scene.points_xyz, np.float64)
        rgb = (
            np.asarray(scene.points_rgb, np.float64) / 255.0
            if scene.points_rgb is not None
            else np.full_like(xyz, 0.5)
        )
        if len(xyz) > cfg.init_points:
            pick = rng.choice(len(xyz), cfg.init_points, replace=False)
            xyz, rgb = xyz[pick], rgb[pick]
        has_depth = all(scene.frames[i].depth_path is not None for i in train)
        if cfg.depth_top_up and has_depth and len(xyz) < cfg.init_points:
            more = depth_points(scene, train, cfg.init_points - len(xyz), rng)
            if more is not None:
                return np.concatenate([xyz, more[0]]), np.concatenate([rgb, more[1]]), "points+depth"
        return xyz, rgb, "points"
    if all(scene.frames[i].depth_path is not None for i in train):
        got = depth_points(scene, train, cfg.init_points, rng)
        if got is not None:
            return got[0], got[1], "depth"
    cams = [scene.frames[i].camera for i in train]
    if cfg.random_init == "box":
        # 3DGS's synthetic-scene initialisation: uniform points in a box, colours near grey.
        box = np.asarray(cfg.init_box, np.float64) if cfg.init_box is not None else camera_box(cams)
        xyz = rng.uniform(box[:3], box[3:], size=(cfg.init_points, 3))
        return xyz, rng.uniform(0.4, 0.6, size=xyz.shape), "random-box"
    # Random points on random rays of the train cameras, between 0.3x and 1.7x the distance from a
    # camera to the cameras' centroid (where an orbit capture puts the content).
    centroid = np.stack([c.center for c in cams]).mean(0)
    xyz = []
    for k in range(cfg.init_points):
        c = cams[k % len(cams)]
        u, v = rng.uniform(0, c.width), rng.uniform(0, c.height)
        ray = np.array([(u - c.cx) / c.fx, (v - c.cy) / c.fy, 1.0])
        dist = max(np.linalg.norm(c.center - centroid), 1e-3) * rng.uniform(0.3, 1.7)
        xyz.append(c.c2w[:3, :3] @ (ray * dist) + c.c2w[:3, 3])
    xyz = np.stack(xyz)
    return xyz, rng.uniform(0.3, 0.7, size=xyz.shape), "random-rays"


def depth_points(
    scene: Scene, train: list[int], n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray] | None:
    """About ``n`` points [P, 3] and colours [P, 3] back-projected from the train views' depth maps, the
    same number from every view at random pixels with a depth; None when no view has one."""
    per_view = max(1, math.ceil(n / len(train)))
    xyz_all, rgb_all = [], []
    for i in train:
        depth = scene.load_depth(i)
        img = scene.load_image(i)
        world = scene.frames[i].camera.unproject(depth)
        ok = np.flatnonzero((depth > 0).reshape(-1))
        if len(ok) == 0:
            continue
        pick = rng.choice(ok, min(per_view, len(ok)), replace=False)
        xyz_all.append(world.reshape(-1, 3)[pick])
        rgb_all.append(img.reshape(-1, 3)[pick])
    if not xyz_all:
        return None
    return np.concatenate(xyz_all), np.concatenate(rgb_all).astype(np.float64)


def camera_box(cameras: list[Camera]) -> np.ndarray:
    """A cube (xmin, ymin, zmin, xmax, ymax, zmax) around what inward-looking cameras look at.

    Its centre is the point nearest to every optical axis (least squares); its half side the median, over
    cameras, of the distance to it times the tangent of the narrower half field of view: the half width that
    a camera sees at the content's distance. Cameras that do not converge (all axes parallel, or the point
    behind most of them) give a cube around the point one scene radius in front of their mean position.
    """
    centres = np.stack([c.center for c in cameras])
    axes = np.stack([c.c2w[:3, 2] for c in cameras])  # OpenCV: +z looks forward
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    proj = np.eye(3)[None] - axes[:, :, None] * axes[:, None, :]  # [C, 3, 3] off-axis projectors
    A, b = proj.sum(0), np.einsum("cij,cj->i", proj, centres)
    radius = scene_scale(cameras)
    centre = None
    if np.linalg.cond(A) < 1e6:
        p = np.linalg.solve(A, b)
        if np.mean(np.einsum("ci,ci->c", p - centres, axes) > 0) > 0.5:
            centre = p
    if centre is None:
        centre = centres.mean(0) + radius * axes.mean(0) / max(np.linalg.norm(axes.mean(0)), 1e-9)
    dist = np.linalg.norm(centres - centre, axis=1)
    tan_half = np.array([min(0.5 * c.width / c.fx, 0.5 * c.height / c.fy) for c in cameras])
    half = float(np.median(dist * tan_half)) or radius
    return np.concatenate([centre - half, centre + half])


def init_params(
    xyz: np.ndarray, rgb: np.ndarray, cfg: SplatConfig, device: str
) -> dict[str, torch.nn.Parameter]:
    """3DGS initialisation: isotropic scales from the mean distance to the 3 nearest neighbours."""
    from scipy.spatial import cKDTree

    n = len(xyz)
    k = min(4, n)
    dist, _ = cKDTree(xyz).query(xyz, k=k)
    d = dist[:, 1:].mean(1) if k > 1 else np.full(n, 0.01)
    d = np.clip(d, 1e-4, None)
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32, device=device)  # noqa: E731
    params = {
        "means": t(xyz),
        "quats": t(np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))),
        "scales": t(np.log(np.repeat(d[:, None], 3, axis=1))),
        "opacities": torch.full((n,), math.log(cfg.init_opacity / (1 - cfg.init_opacity)), device=device),
        "sh0": rgb_to_sh0(t(rgb))[:, None, :],
        "shN": torch.zeros(n, num_sh_bases(cfg.sh_degree) - 1, 3, device=device),
    }
    return {k: torch.nn.Parameter(v) for k, v in params.items()}


def make_optimizers(params: dict[str, torch.nn.Parameter], cfg: SplatConfig, scale: float) -> dict[str, Any]:
    lrs = {
        "means": cfg.lr_means * scale,
        "quats": cfg.lr_quats,
        "scales": cfg.lr_scales,
        "opacities": cfg.lr_opacities,
        "sh0": cfg.lr_sh0,
        "shN": cfg.lr_shN,
    }
    # fused: one kernel per parameter instead of a dozen elementwise ops (20k Gaussians, 1 thread: the six
    # steps take 0.54 instead of 1.5 ms; the same update up to float rounding).
    fused = params["means"].device.type in ("cpu", "cuda")
    return {k: torch.optim.Adam([params[k]], lr=lrs[k], eps=1e-15, fused=fused) for k in PARAM_KEYS}


def gaussian_window(size: int = 11, sigma: float = 1.5) -> Tensor:
    """Normalised 1D Gaussian [size]; the 2D SSIM window is its outer product."""
    x = torch.arange(size, dtype=torch.float32) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    return g / g.sum()


def ssim(a: Tensor, b: Tensor, window: int = 11, sigma: float = 1.5) -> Tensor:
    """Mean SSIM of images [B, C, H, W] in [0, 1] with an 11x11 Gaussian window (sigma 1.5), as 3DGS.

    One float32 CPU image pair whose target needs no gradient (a training step) goes to the C++ SSIM
    (:func:`saaf.splat.cpu.ssim_cpu`: fwd + bwd 10 -> ~2 ms per 160x120 step, values and gradient those
    of :func:`ssim_torch` to float rounding); anything else to :func:`ssim_torch`.
    """
    if (
        a.shape[0] == 1
        and a.device.type == "cpu"
        and a.dtype == torch.float32
        and b.dtype == torch.float32
        and not b.requires_grad
    ):
        from saaf.splat.cpu import ssim_cpu

        return ssim_cpu(a[0], b[0], gaussian_window(window, sigma))
    return ssim_torch(a, b, window, sigma)


def ssim_torch(a: Tensor, b: Tensor, window: int = 11, sigma: float = 1.5) -> Tensor:
    """Mean SSIM of images [B, C, H, W] in [0, 1] with an 11x11 Gaussian window (sigma 1.5), as 3DGS.

    The window is applied as two 1D convolutions (it is separable): 22 taps a pixel instead of 121; the
    five blurred maps go through those two convolutions together (one channel group each), which took a
    splat step's SSIM from 32 to 26 ms forward + backward at 160x120 (same values to 1e-10).
    """
    C = a.shape[1]
    g = gaussian_window(window, sigma).to(a)
    wx = g[None, None, None, :].expand(5 * C, 1, 1, window)
    wy = g[None, None, :, None].expand(5 * C, 1, window, 1)
    pad = window // 2
    x = torch.cat([a, b, a * a, b * b, a * b], dim=1)
    x = F.conv2d(F.conv2d(x, wx, padding=(0, pad), groups=5 * C), wy, padding=(pad, 0), groups=5 * C)
    mu_a, mu_b, e_aa, e_bb, e_ab = x.split(C, dim=1)
    s_aa = e_aa - mu_a**2
    s_bb = e_bb - mu_b**2
    s_ab = e_ab - mu_a * mu_b
    c1, c2 = 0.01**2, 0.03**2
    m = ((2 * mu_a * mu_b + c1) * (2 * s_ab + c2)) / ((mu_a**2 + mu_b**2 + c1) * (s_aa + s_bb + c2))
    return m.mean()


def psnr(a: Tensor, b: Tensor) -> float:
    mse = float(((a - b) ** 2).mean())
    return float("inf") if mse == 0 else -10.0 * math.log10(mse)


def _render(params: dict[str, Tensor], view: _View, sh_degree: int, bg: Tensor, backend: str):
    dev = params["means"].device
    viewmat = torch.as_tensor(view.camera.w2c, dtype=torch.float32, device=dev)[None]
    K = torch.as_tensor(view.camera.K, dtype=torch.float32, device=dev)[None]
    colors = torch.cat([params["sh0"], params["shN"]], dim=1)
    out, _, info = rasterize(
        params["means"], F.normalize(params["quats"], dim=-1), torch.exp(params["scales"]),
        torch.sigmoid(params["opacities"]), colors, viewmat, K, view.camera.width, view.camera.height,
        sh_degree=sh_degree, backgrounds=bg, backend=backend,
    )  # fmt: skip
    return out[0], info


def render_rgb(
    params: dict[str, Tensor], camera: Camera, sh_degree: int, background: Tensor, backend: str = "auto"
) -> Tensor:
    """The image [H, W, 3] of the Gaussians ``params`` (fit_scene's raw parameters) seen by ``camera``,
    on ``background`` [1, 3]; no gradient."""
    with torch.no_grad():
        return _render(params, _View(-1, camera, background), sh_degree, background, backend)[0]


Probe = Callable[[int, float, dict[str, Tensor]], bool | None]


def fit_scene(
    scene: Scene,
    cfg: SplatConfig,
    work_dir: Path | None = None,
    probe_at: Sequence[int] = (),
    probe: Probe | None = None,
) -> tuple[Gaussians, dict[str, Any]]:
    """Fit Gaussians to ``scene``'s train views; resumes from ``work_dir/train.pt`` when present.

    ``probe(step, seconds, params)`` is called after each step count in ``probe_at`` (``seconds``: the fit's
    time so far, probes excluded; ``params``: the raw parameters, see :func:`render_rgb`); it may return True
    to end the fit there (a time-budgeted benchmark). The time the probes take is left out of
    ``fit_seconds``.
    """
    t0 = time.perf_counter()
    probe_at, probe_s, stopped_at = set(probe_at), 0.0, None
    if len(scene.frames) == 0:
        raise SaafError(scene.root, "scene has no frames")
    from saaf.scene.check import require_pinhole, require_sound

    require_pinhole(scene, "fitting Gaussians")  # the rasterizer would ignore the distortion
    require_sound(scene)  # a truncated depth map stops the fit here, not after the splat
    train_idx, test_idx = scene.split()
    if not train_idx:
        raise SaafError("--test-every", "no train views are left after holding out the test views")
    torch.manual_seed(cfg.seed)
    device = cfg.device
    train = load_views(scene, train_idx, scene.downscale, device, alpha=cfg.random_background)
    cfg, budget_note = pixel_budget(cfg, scene)
    scale = scene_scale([v.camera for v in train])
    bg = torch.tensor(scene.background_color, dtype=torch.float32, device=device)[None]
    chosen: DefaultStrategy | MCMCStrategy = cfg.mcmc if cfg.densify == "mcmc" else cfg.strategy
    stop = chosen.refine_stop_iter
    auto_stop = stop <= 0  # at 70% of the run: of the steps, or of the time budget when that comes first
    strategy = dataclasses.replace(chosen, refine_stop_iter=stop if stop > 0 else int(0.7 * cfg.steps))
    regularization = getattr(strategy, "regularization", None)  # MCMC's pull on opacities and scales
    ckpt_path = work_dir / "train.pt" if work_dir is not None else None
    start, init_source = 0, None
    if ckpt_path is not None and ckpt_path.is_file():
        ck = read_torch(ckpt_path)
        params = {k: torch.nn.Parameter(ck["params"][k].to(device)) for k in PARAM_KEYS}
        optimizers = make_optimizers(params, cfg, scale)
        for k, opt in optimizers.items():
            opt.load_state_dict(ck["optimizers"][k])
        state = strategy.initialize_state(scene_scale=scale)
        state.update({k: v.to(device) if isinstance(v, Tensor) else v for k, v in ck["strategy"].items()})
        start, init_source = int(ck["step"]), ck["init"]
        torch.set_rng_state(ck["rng"])
    else:
        xyz, rgb, init_source = initial_points(scene, train_idx, cfg)
        if len(xyz) == 0:
            raise SaafError(scene.root, "no points to initialise Gaussians from")
        params = init_params(xyz, rgb, cfg, device)
        optimizers = make_optimizers(params, cfg, scale)
        state = strategy.initialize_state(scene_scale=scale)

    gen = np.random.default_rng(cfg.seed)
    orders = [gen.permutation(len(train)) for _ in range(cfg.steps // len(train) + 1)]
    ratio = cfg.lr_means_final / cfg.lr_means if cfg.lr_means > 0 else 1.0
    budget = float(cfg.time_budget_s)
    bar = tqdm(range(start, cfg.steps), desc="splat", initial=start, total=cfg.steps, leave=False)
    for step in bar:
        if budget > 0:
            time_done = (time.perf_counter() - t0 - probe_s) / budget
            if time_done >= 1.0:
                stopped_at = step
                break
            if auto_stop and time_done >= 0.7 and strategy.refine_stop_iter > step:
                strategy.refine_stop_iter = step
        view = train[orders[step // len(train)][step % len(train)]]
        step_bg = torch.rand(1, 3, device=device) if cfg.random_background else bg
        target = view.composited(step_bg) if cfg.random_background else view.image
        render, info = _render(params, view, cfg.sh_degree, step_bg, cfg.backend)
        strategy.step_pre_backward(params, optimizers, state, step, info)
        l1 = (render - target).abs().mean()
        d_ssim = 1.0 - ssim(render.permute(2, 0, 1)[None], target.permute(2, 0, 1)[None])
        loss = (1.0 - cfg.ssim_lambda) * l1 + cfg.ssim_lambda * d_ssim
        if regularization is not None:
            loss = loss + regularization(params)
        if not torch.isfinite(loss):
            raise SaafError(
                "splat", f"training diverged at step {step} (non-finite loss); lower the learning rates"
            )
        loss.backward()
        for opt in optimizers.values():
            opt.step()
            opt.zero_grad(set_to_none=True)
        # Exponential decay by the run's progress: (step + 1) / steps, or the time budget's share when ahead.
        progress = (step + 1) / max(cfg.steps, 1)
        if budget > 0:
            progress = max(progress, (time.perf_counter() - t0 - probe_s) / budget)
        optimizers["means"].param_groups[0]["lr"] = cfg.lr_means * scale * ratio ** min(progress, 1.0)
        strategy.step_post_backward(params, optimizers, state, step, info)
        if step % 10 == 0:
            bar.set_postfix(
                loss=f"{loss.item():.4f}",
                psnr=f"{psnr(render.detach(), target):.2f}",
                n=len(params["means"]),
            )
        if ckpt_path is not None and cfg.checkpoint_every > 0 and (step + 1) % cfg.checkpoint_every == 0:
            write_torch(
                ckpt_path,
                {
                    "params": {k: p.detach().cpu() for k, p in params.items()},
                    "optimizers": {k: o.state_dict() for k, o in optimizers.items()},
                    "strategy": {k: v.cpu() if isinstance(v, Tensor) else v for k, v in state.items()},
                    "step": step + 1,
                    "init": init_source,
                    "rng": torch.get_rng_state(),
                },
            )
        if probe is not None and step + 1 in probe_at:
            t_probe = time.perf_counter()
            stop = probe(step + 1, t_probe - t0 - probe_s, params)
            probe_s += time.perf_counter() - t_probe
            if stop:
                stopped_at = step + 1
                break
    bar.close()
    for k in PARAM_KEYS:
        if not bool(torch.isfinite(params[k]).all()):
            raise SaafError("splat", f"parameter '{k}' became non-finite; lower the learning rates")
    fit_seconds = time.perf_counter() - t0 - probe_s

    with torch.no_grad():
        train_psnr = float(
            np.mean([psnr(_render(params, v, cfg.sh_degree, bg, cfg.backend)[0], v.image) for v in train])
        )
        test = load_views(scene, test_idx, scene.downscale, device)
        test_scores = [psnr(_render(params, v, cfg.sh_degree, bg, cfg.backend)[0], v.image) for v in test]
    g = Gaussians(
        **{k: params[k].detach().cpu() for k in PARAM_KEYS},
        sh_degree=cfg.sh_degree,
        step=cfg.steps if stopped_at is None else stopped_at,
        background=tuple(float(x) for x in scene.background_color),
    )
    metrics = {
        "train_psnr": round(train_psnr, 3),
        "test_psnr": round(float(np.mean(test_scores)), 3) if test_scores else None,
        "test_psnr_per_view": {str(v.index): round(s, 3) for v, s in zip(test, test_scores, strict=True)},
        "train_views": train_idx,
        "test_views": test_idx,
        "steps": cfg.steps if stopped_at is None else stopped_at,
        "resumed_from": start,
        "n_gaussians": len(g),
        "init": init_source,
        "resolution": [train[0].camera.width, train[0].camera.height],
        "budget": budget_note,
        "seconds": round(time.perf_counter() - t0, 2),
        "fit_seconds": round(fit_seconds, 2),
        "probe_seconds": round(probe_s, 2),
        "backend": cfg.backend,
    }
    return g, metrics
