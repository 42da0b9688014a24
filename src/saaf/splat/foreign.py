"""A splat trained elsewhere (INRIA 3DGS, gsplat, nerfstudio's ``ns-export gaussian-splat``), checked
against the scene's cameras before any later stage reads it.

A foreign PLY is only useful in the scene's own world frame: the tracks, the features and the field all
project Gaussians through the scene's cameras. Tools often write their splat in a frame of their own (a
normalised world, y-up instead of z-up, a flipped y/z); such a splat renders nothing in the scene's views
and every later stage would fail obscurely. So the import renders the held-out views, and when the splat
does not fit as it is it tries the frames those tools are known to use, each computed from the scene's own
cameras as the tool computes it, and names the one that fits (``--from-frame NAME`` applies it).

A frame is a similarity ``x_ply = s R x_scene + t``; importing applies its inverse to the means, rotations,
scales and view-dependent colours (SH bands rotate with the Gaussians).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from saaf.errors import SaafError
from saaf.scene.scene import Scene
from saaf.splat.gaussians import Gaussians
from saaf.splat.sh import eval_sh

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

# Named world rotations (x_ply = R x_scene).
_FIXED = {
    "scene": ("the scene's own frame", np.eye(3)),
    "flip-yz": ("a frame with y and z flipped (OpenGL vs OpenCV axes)", np.diag([1.0, -1, -1])),
    "y-up": ("a y-up frame (the scene is z-up)", np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])),
    "z-up": ("a z-up frame (the scene is y-up)", np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])),
}  # fmt: skip
FRAMES = (*_FIXED, "nerfstudio", "nerfstudio-colmap", "gsplat")


@dataclass(frozen=True)
class Frame:
    """A candidate frame of a PLY: ``x_ply = scale * rotation @ x_scene + translation``."""

    name: str
    what: str
    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    def matrix(self) -> np.ndarray:
        """[4, 4] scene -> PLY."""
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m


@dataclass
class Fit:
    """How well the splat, brought back from one candidate frame, fits the scene."""

    frame: Frame
    coverage: float
    psnr: float | None = None  # screened at low resolution; None when coverage alone rules it out


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """nerfstudio's ``rotation_matrix_between``: the rotation taking direction ``a`` onto ``b``."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v = np.cross(a, b)
    if np.abs(v).sum() < 1e-6:
        x = np.array([1.0, 0, 0]) if abs(a[0]) < 1e-6 else np.array([0, 1.0, 0])
        v = np.cross(a, x)
    v = v / np.linalg.norm(v)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    theta = math.acos(float(np.clip(a @ b, -1, 1)))
    return np.eye(3) + math.sin(theta) * k + (1 - math.cos(theta)) * (k @ k)


def _nerfstudio(c2w_gl: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """nerfstudio's dataparser transform with its defaults (``auto_orient_and_center_poses`` with
    orientation "up" and centre "poses", then ``auto_scale_poses``) of OpenGL camera-to-world poses."""
    centre = c2w_gl[:, :3, 3].mean(0)
    up = c2w_gl[:, :3, 1].mean(0)
    R = _rotation_between(up, np.array([0.0, 0, 1]))
    t = -R @ centre
    moved = c2w_gl[:, :3, 3] @ R.T + t
    s = 1.0 / float(np.abs(moved).max())
    return s, R, s * t


def _gsplat(c2w_cv: np.ndarray, points: np.ndarray | None) -> tuple[float, np.ndarray, np.ndarray]:
    """gsplat's ``normalize_world_space`` (examples/datasets/normalize.py: ``similarity_from_cameras``
    with centre "focus", then ``align_principle_axes`` of the sparse points when the scene has them)."""
    R_cam, t_cam = c2w_cv[:, :3, :3], c2w_cv[:, :3, 3]
    world_up = (R_cam @ np.array([0.0, -1.0, 0])).mean(0)
    world_up /= np.linalg.norm(world_up)
    up_cam = np.array([0.0, -1.0, 0])
    c = float(up_cam @ world_up)
    cr = np.cross(world_up, up_cam)
    skew = np.array([[0.0, -cr[2], cr[1]], [cr[2], 0.0, -cr[0]], [-cr[1], cr[0], 0.0]])
    R = np.eye(3) + skew + (skew @ skew) / (1 + c) if c > -1 else np.diag([-1.0, 1, 1])
    fwds = (R @ R_cam)[:, :, 2]
    t = t_cam @ R.T
    nearest = t + ((fwds * -t).sum(-1))[:, None] * fwds
    translate = -np.median(nearest, axis=0)
    s = 1.0 / float(np.median(np.linalg.norm(t + translate, axis=-1)))
    T1 = np.eye(4)
    T1[:3, :3], T1[:3, 3] = s * R, s * translate
    if points is not None and len(points) >= 3:
        p = points @ T1[:3, :3].T + T1[:3, 3]
        centroid = np.median(p, axis=0)
        vals, vecs = np.linalg.eigh(np.cov(p - centroid, rowvar=False))
        vecs = vecs[:, vals.argsort()[::-1]]
        if np.linalg.det(vecs) < 0:
            vecs[:, 0] *= -1
        T2 = np.eye(4)
        T2[:3, :3], T2[:3, 3] = vecs.T, -vecs.T @ centroid
        T1 = T2 @ T1
    return s, T1[:3, :3] / s, T1[:3, 3]


def _content_radius(scene: Scene) -> tuple[np.ndarray, float]:
    """Centre and radius of what the cameras look at: the sparse points' spread when the scene has them,
    else the cube of ``saaf.splat.fit.camera_box``."""
    if scene.points_xyz is not None and len(scene.points_xyz) >= 3:
        p = np.asarray(scene.points_xyz, np.float64)
        centre = np.median(p, axis=0)
        return centre, float(np.median(np.linalg.norm(p - centre, axis=1)))
    from saaf.splat.fit import camera_box

    box = camera_box([f.camera for f in scene.frames])
    return (box[:3] + box[3:]) / 2, float(box[3] - box[0]) / 4


def check_frame_name(name: str) -> None:
    """A SaafError for ``--from-frame`` unless ``name`` is one of FRAMES or ``scale:S`` with S > 0."""
    if name in FRAMES:
        return
    if not isinstance(name, str) or not name.startswith("scale:"):
        raise SaafError("--from-frame", f"unknown frame {name!r}; frames are {', '.join(FRAMES)} or scale:S")
    try:
        s = float(name.split(":", 1)[1])
    except ValueError:
        s = float("nan")
    if not (math.isfinite(s) and s > 0):
        raise SaafError("--from-frame", f"scale:S needs a positive number S, got {name!r}")


def frame(name: str, scene: Scene) -> Frame:
    """The candidate frame ``name`` (one of FRAMES, or ``scale:S``) of ``scene``; each is computed from the
    scene's cameras (all frames, as those tools do), so naming it reproduces it."""
    if name in _FIXED:
        what, R = _FIXED[name]
        return Frame(name, what, 1.0, R, np.zeros(3))
    check_frame_name(name)
    if name.startswith("scale:"):
        s = float(name.split(":", 1)[1])
        return Frame(name, f"a world scaled by {s:g}", s, np.eye(3), np.zeros(3))
    c2w_cv = np.stack([f.camera.c2w for f in scene.frames])
    if name in ("nerfstudio", "nerfstudio-colmap"):
        c2w_gl = np.stack([f.camera.c2w_gl for f in scene.frames])
        A = np.eye(3)
        if name == "nerfstudio-colmap":  # ns-process-data's applied_transform of a COLMAP world
            A = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])
            c2w_gl = c2w_gl.copy()
            c2w_gl[:, :3, :] = np.einsum("ij,njk->nik", A, c2w_gl[:, :3, :])
        s, R, t = _nerfstudio(c2w_gl)
        what = "nerfstudio's dataparser frame (oriented, centred and scaled to the unit cube)"
        if name == "nerfstudio-colmap":
            what = "nerfstudio's dataparser frame of a COLMAP capture (ns-process-data's axes first)"
        return Frame(name, what, s, R @ A, t)
    s, R, t = _gsplat(c2w_cv, scene.points_xyz)
    return Frame(name, "gsplat's normalised world (normalize_world_space)", s, R, t)


def scale_guess(scene: Scene, gaussians: Gaussians) -> Frame:
    """A pure scale about the origin that matches the splat's spread to the scene's content (the
    case of a capture reconstructed at another scale), rounded to 3 significant digits."""
    w = torch.sigmoid(gaussians.opacities).numpy() > 0.1
    m = gaussians.means.numpy()[w] if w.sum() >= 3 else gaussians.means.numpy()
    centre, radius = _content_radius(scene)
    mc = np.median(m, axis=0)
    spread = float(np.median(np.linalg.norm(m - mc, axis=1)))
    s = spread / radius if radius > 0 else 1.0
    s = float(f"{s:.3g}") if s > 0 and math.isfinite(s) else 1.0
    return frame(f"scale:{s:g}", scene)


def _sh_rotation(R: np.ndarray, degree: int) -> list[np.ndarray]:
    """Per band l = 1..degree, the matrix ``M`` [2l+1, 2l+1] with ``coef' = M @ coef`` for Gaussians rotated
    by ``R``: found by least squares on sampled directions from saaf's own SH basis (``eval_sh``)."""
    rng = np.random.default_rng(0)
    dirs = rng.normal(size=(64, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    n = (degree + 1) ** 2
    small = 0.1  # one-hot coefficients this small keep eval_sh's output clear of its clamp at 0

    def basis(d: np.ndarray) -> np.ndarray:
        """[len(d), n]: basis function k at each direction (coefficient k alone, all channels alike)."""
        one_hot = (torch.eye(n, dtype=torch.float64) * small)[None, :, :, None].expand(len(d), n, n, 3)
        dd = torch.as_tensor(d, dtype=torch.float64)[:, None, :].expand(len(d), n, 3)
        return ((eval_sh(degree, one_hot, dd)[..., 0] - 0.5) / small).numpy()

    Y = basis(dirs)
    Y_rot = basis(dirs @ R)  # Y(R^T d): the rotated colour at d is the old colour at R^T d
    out = []
    for band in range(1, degree + 1):
        sl = slice(band * band, (band + 1) ** 2)
        # Y_rot[:, sl] = Y[:, sl] @ B  ->  c'(d) = sum_k c_k Y_k(R^T d) = sum_j (B @ c)_j Y_j(d)
        B, *_ = np.linalg.lstsq(Y[:, sl], Y_rot[:, sl], rcond=None)
        out.append(B)
    return out


def to_scene(gaussians: Gaussians, fr: Frame) -> Gaussians:
    """``gaussians`` written in frame ``fr``, brought into the scene's frame (the inverse similarity)."""
    if fr.name == "scene":
        return gaussians
    R_inv = fr.rotation.T
    s_inv = 1.0 / fr.scale
    m = gaussians.means.double().numpy()
    means = s_inv * (m - fr.translation) @ R_inv.T
    q = gaussians.quats.double().numpy()
    q_xyzw = np.concatenate([q[:, 1:], q[:, :1]], axis=1)
    rot = Rotation.from_matrix(R_inv) * Rotation.from_quat(q_xyzw)
    norms = np.linalg.norm(q, axis=1, keepdims=True)
    r = rot.as_quat()
    quats = np.concatenate([r[:, 3:], r[:, :3]], axis=1) * norms
    shN = gaussians.shN.double().numpy().copy()
    for band, B in enumerate(_sh_rotation(R_inv, gaussians.sh_degree), start=1):
        sl = slice(band * band - 1, (band + 1) ** 2 - 1)  # shN omits the constant band
        shN[:, sl] = np.einsum("jk,nkc->njc", B, shN[:, sl])
    f = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    return Gaussians(
        means=f(means),
        quats=f(quats),
        scales=gaussians.scales + math.log(s_inv),
        opacities=gaussians.opacities,
        sh0=gaussians.sh0,
        shN=f(shN),
        sh_degree=gaussians.sh_degree,
        step=gaussians.step,
        background=gaussians.background,
    )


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
    from saaf.splat.fit import psnr

    with torch.no_grad():
        scores = [psnr(gaussians.render(v.camera, backend=backend)["rgb"], v.image) for v in views]
    return float(np.mean(scores))


def empty_psnr(views: list, background: tuple[float, float, float]) -> float:
    """PSNR of the background colour alone: what a splat with nothing in view scores."""
    from saaf.splat.fit import psnr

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
    from saaf.splat.fit import load_views

    idx = check_views(scene)[:SCREEN_VIEWS]
    cam = scene.frames[idx[0]].camera
    shrink = max(1, math.ceil(cam.width / scene.downscale / SCREEN_WIDTH))
    views = load_views(scene, idx, scene.downscale * shrink)
    names = list(dict.fromkeys([chosen, *FRAMES]))
    frames = [frame(n, scene) for n in names]
    guess = scale_guess(scene, gaussians)
    if guess.name not in names and abs(guess.scale - 1) > 0.05:
        frames.append(guess)
    fits = []
    for fr in frames:
        g = to_scene(gaussians, fr)
        fit = Fit(fr, coverage(g, scene))
        if fit.coverage >= MIN_COVERAGE:
            fit.psnr = render_psnr(g, views, backend)
        fits.append(fit)
    return fits[0], fits, empty_psnr(views, gaussians.background)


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
    from saaf.splat.fit import load_views

    t0 = time.perf_counter()
    path = Path(path)
    if len(scene.frames) == 0:
        raise SaafError(scene.root, "scene has no frames")
    require_pinhole(scene, "checking a splat against the cameras")  # the rasterizer ignores distortion
    raw = Gaussians.load(path)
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
