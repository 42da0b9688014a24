"""A splat trained elsewhere (INRIA 3DGS, gsplat, nerfstudio's ``ns-export gaussian-splat``), checked
against the scene's cameras before any later stage reads it.

A foreign PLY is only useful in the scene's own world frame: the tracks, the features and the field all
project Gaussians through the scene's cameras. Tools often write their splat in a frame of their own (a
normalised world, y-up instead of z-up, a flipped y/z); such a splat renders nothing in the scene's views
and every later stage would fail obscurely. So the import renders the held-out views, and when the splat
does not fit as it is it tries the frames those tools are known to use, each computed from the scene's own
cameras as the tool computes it (``saaf.splat.frames``), and names the one that fits (``--from-frame NAME``
applies it).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from saaf.errors import SaafError
from saaf.scene.scene import Scene
from saaf.splat.fit import camera_box, load_views, psnr
from saaf.splat.frames import FRAMES, Frame, frame, to_scene
from saaf.splat.gaussians import Gaussians

# A splat fits the scene when at least this share of its (opacity-weighted) Gaussians lies in front of and
# inside some camera's image, and its held-out renders beat an empty render (the background colour alone)
# by MIN_GAIN_DB and reach MIN_PSNR_DB; another frame is named only when it beats the chosen one by MARGIN_DB.
MIN_COVERAGE = 0.25
MIN_PSNR_DB = 12.0
MIN_GAIN_DB = 2.0
MARGIN_DB = 3.0
TIE_DB = 0.1
SCREEN_VIEWS = 3  # held-out views rendered per candidate frame while screening
SCREEN_WIDTH = 160  # and at most this wide


@dataclass
class Fit:
    """How well the splat, brought back from one candidate frame, fits the scene."""

    frame: Frame
    coverage: float
    psnr: float | None = None  # screened at low resolution; None when coverage alone rules it out


def _content_radius(scene: Scene) -> tuple[np.ndarray, float]:
    """Centre and radius of what the cameras look at: the sparse points' spread when the scene has them,
    else the cube of ``saaf.splat.fit.camera_box``."""
    if scene.points_xyz is not None and len(scene.points_xyz) >= 3:
        p = np.asarray(scene.points_xyz, np.float64)
        centre = np.median(p, axis=0)
        return centre, float(np.median(np.linalg.norm(p - centre, axis=1)))
    box = camera_box([f.camera for f in scene.frames])
    return (box[:3] + box[3:]) / 2, float(box[3] - box[0]) / 4


def scale_guess(scene: Scene, gaussians: Gaussians) -> Frame:
    """A pure scale about the origin that matches the splat's spread to the scene's content (the
    case of a capture reconstructed at another scale), rounded to 3 significant digits."""
    w = torch.sigmoid(gaussians.opacities).numpy() > 0.1
    m = gaussians.means.numpy()[w] if w.sum() >= 3 else gaussians.means.numpy()
    _, radius = _content_radius(scene)
    mc = np.median(m, axis=0)
    spread = float(np.median(np.linalg.norm(m - mc, axis=1)))
    s = spread / radius if radius > 0 else 1.0
    s = float(f"{s:.3g}") if s > 0 and math.isfinite(s) else 1.0
    return frame(f"scale:{s:g}", scene)


def coverage(gaussians: Gaussians, scene: Scene) -> float:
    """Opacity-weighted share of the Gaussians whose centre lies in front of and inside some view."""
    m = gaussians.means.double().numpy()
    w = torch.sigmoid(gaussians.opacities).double().numpy()
    seen = np.zeros(len(m), bool)
    for f in scene.frames:
        c = f.camera
        p = m @ c.w2c[:3, :3].T + c.w2c[:3, 3]
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = c.fx * p[:, 0] / z + c.cx
            v = c.fy * p[:, 1] / z + c.cy
        seen |= (z > 1e-6) & (u >= 0) & (u < c.width) & (v >= 0) & (v < c.height)
    return float((w * seen).sum() / max(w.sum(), 1e-12))


def render_psnr(gaussians: Gaussians, views: list, backend: str = "auto") -> float:
    """Mean PSNR of ``gaussians`` on ``views`` (``saaf.splat.fit.load_views``)."""
    with torch.no_grad():
        scores = [psnr(gaussians.render(v.camera, backend=backend)["rgb"], v.image) for v in views]
    return float(np.mean(scores))


def empty_psnr(views: list, background: tuple[float, float, float]) -> float:
    """PSNR of the background colour alone: what a splat with nothing in view scores."""
    bg = torch.tensor(background, dtype=torch.float32)
    return float(np.mean([psnr(bg.expand_as(v.image), v.image) for v in views]))


def check_views(scene: Scene) -> list[int]:
    """The views a foreign splat is judged on: the held-out ones, else (no split) the train views."""
    train, test = scene.split()
    return test or train


def screen(
    gaussians: Gaussians, scene: Scene, chosen: str, backend: str = "auto"
) -> tuple[Fit, list[Fit], float]:
    """Every candidate frame (the chosen one, FRAMES, a scale guess) scored on the scene: coverage for all,
    a low-resolution held-out PSNR for those with enough coverage. Returns the chosen frame's fit, all
    fits, and the empty render's PSNR on the same views."""
    idx = check_views(scene)[:SCREEN_VIEWS]
    cam = scene.frames[idx[0]].camera
    shrink = max(1, math.ceil(cam.width / scene.downscale / SCREEN_WIDTH))
    views = load_views(scene, idx, scene.downscale * shrink)
    names = list(dict.fromkeys([chosen, *FRAMES]))
    frames = [frame(n, scene) for n in names]
    guess = scale_guess(scene, gaussians)
    if guess.name not in names and abs(guess.scale - 1) > 0.05:
        frames.append(guess)
    scored = []
    for fr in frames:
        g = to_scene(gaussians, fr)
        fit = Fit(fr, coverage(g, scene))
        if fit.coverage >= MIN_COVERAGE:
            fit.psnr = render_psnr(g, views, backend)
        scored.append(fit)
    return scored[0], scored, empty_psnr(views, gaussians.background)


def fits(fit: Fit, empty: float) -> bool:
    return fit.psnr is not None and fit.psnr >= max(MIN_PSNR_DB, empty + MIN_GAIN_DB)


def check_frame(gaussians: Gaussians, scene: Scene, chosen: str, where: str, backend: str = "auto") -> Fit:
    """The chosen frame's fit when the splat fits the scene in it and no other frame fits clearly better;
    else a SaafError naming ``where`` (the PLY) and either the frame that fits or how far off it is."""
    mine, all_fits, empty = screen(gaussians, scene, chosen, backend)
    good = [f for f in all_fits if fits(f, empty)]
    top = max((f.psnr for f in good), default=None)
    # Frames that render alike (nerfstudio's two differ by a turn about the up axis only) tie: the first
    # listed is named, the others mentioned.
    ties = [f for f in good if f.psnr >= top - TIE_DB] if top is not None else []
    best = ties[0] if ties else None
    if fits(mine, empty) and (best is None or best.psnr < mine.psnr + MARGIN_DB):
        return mine
    if best is not None and best is not mine:
        m = np.array2string(best.frame.matrix(), precision=4, suppress_small=True, separator=", ")
        m = " ".join(m.split())
        raise SaafError(
            where,
            f"the PLY looks like it is in {best.frame.what} ({best.psnr:.1f} dB held-out there, against "
            f"{_db(mine)} as given): apply it with --from-frame {best.frame.name} (x_ply = M x_scene, "
            f"M = {m})" + (f"; {', '.join(f.frame.name for f in ties[1:])} fit as well" if ties[1:] else ""),
        )
    raise SaafError(
        where,
        f"does not fit the scene's cameras in any known frame: {100 * mine.coverage:.0f}% of its Gaussians "
        f"lie inside a view (need {100 * MIN_COVERAGE:.0f}%), held-out PSNR {_db(mine)} (the empty "
        f"background alone scores {empty:.1f} dB; need {max(MIN_PSNR_DB, empty + MIN_GAIN_DB):.1f}); "
        f"is it a splat of this scene? (frames tried: {', '.join(f.frame.name for f in all_fits)})",
    )


def _db(fit: Fit) -> str:
    return "n/a (too few Gaussians in view)" if fit.psnr is None else f"{fit.psnr:.1f} dB"


def import_splat(
    scene: Scene, path: str | Path, frame_name: str = "scene", backend: str = "auto"
) -> tuple[Gaussians, dict[str, Any]]:
    """The PLY at ``path`` as the scene's splat: read (any 3DGS layout ``saaf.splat.ply`` reads), brought
    from ``frame_name`` into the scene's frame, checked (:func:`check_frame`), given the scene's background
    colour (foreign tools render on their own), and scored on the held-out and train views at the run's
    resolution; the metrics have the keys of a fitted splat's plus ``source``, ``frame`` and ``coverage``."""
    from saaf.scene.check import require_pinhole

    t0 = time.perf_counter()
    path = Path(path)
    if len(scene.frames) == 0:
        raise SaafError(scene.root, "scene has no frames")
    require_pinhole(scene, "checking a splat against the cameras")  # the rasterizer ignores distortion
    raw = Gaussians.from_ply(path)  # by content, whatever the suffix
    raw.background = tuple(float(c) for c in scene.background_color)
    fit = check_frame(raw, scene, frame_name, str(path), backend)
    g = to_scene(raw, fit.frame)
    train_idx, test_idx = scene.split()
    test = load_views(scene, test_idx, scene.downscale)
    train = load_views(scene, train_idx, scene.downscale)
    with torch.no_grad():
        test_scores = [render_psnr(g, [v], backend) for v in test]
        train_psnr = render_psnr(g, train, backend) if train else None
    metrics = {
        "source": str(path.resolve()),
        "frame": fit.frame.name,
        "frame_matrix": fit.frame.matrix().round(8).tolist(),
        "coverage": round(fit.coverage, 4),
        "train_psnr": None if train_psnr is None else round(train_psnr, 3),
        "test_psnr": round(float(np.mean(test_scores)), 3) if test_scores else None,
        "test_psnr_per_view": {str(v.index): round(s, 3) for v, s in zip(test, test_scores, strict=True)},
        "train_views": train_idx,
        "test_views": test_idx,
        "steps": 0,
        "n_gaussians": len(g),
        "sh_degree": g.sh_degree,
        "resolution": [(test or train)[0].camera.width, (test or train)[0].camera.height],
        "seconds": round(time.perf_counter() - t0, 2),
        "backend": backend,
    }
    return g, metrics
