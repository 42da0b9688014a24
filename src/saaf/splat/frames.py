"""The frames other tools write splats in, as similarities of the scene's world (``x_ply = s R x_scene +
t``), and bringing Gaussians from one into the scene's: means, rotations, scales and view-dependent colours
(SH bands rotate with the Gaussians). Each frame but ``scale:S`` is computed from the scene's cameras the way
its tool computes it, so naming it reproduces it (``saaf splat --from FILE --from-frame NAME``);
``saaf.splat.foreign`` finds which one a PLY is in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from saaf.errors import SaafError
from saaf.scene.scene import Scene
from saaf.splat.gaussians import Gaussians
from saaf.splat.sh import eval_sh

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
