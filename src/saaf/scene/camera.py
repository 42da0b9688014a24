"""Cameras. Pose conventions are converted here, once, at the scene boundary.

Everything downstream uses ``w2c`` in OpenCV axes (x right, y down, z forward), which is what gsplat
calls ``viewmats``, and ``K`` with the pixel origin at the top-left corner of the top-left pixel (pixel
centres at +0.5), which is both COLMAP's and gsplat's convention. Every stage sees pinhole cameras: a
camera with lens distortion (as a reader found it) is undistorted once by ``saaf.scene.undistort``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# OpenGL camera axes (x right, y up, z backward) <-> OpenCV (x right, y down, z forward).
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True)
class Camera:
    """One view's camera.

    K:      [3, 3] intrinsics in pixels.
    w2c:    [4, 4] world-to-camera, OpenCV axes.
    width, height: image size in pixels.
    dist:   distortion coefficients in OpenCV's order for ``model`` (zeros for a pinhole): k1 k2 p1 p2
            [k3 [k4 k5 k6]] for OPENCV, SIMPLE_RADIAL, RADIAL and FULL_OPENCV; k1 k2 k3 k4 for
            OPENCV_FISHEYE.
    model:  the camera model the coefficients belong to, by COLMAP's name.
    """

    K: np.ndarray
    w2c: np.ndarray
    width: int
    height: int
    dist: np.ndarray = field(default_factory=lambda: np.zeros(4))
    model: str = "PINHOLE"

    @classmethod
    def from_c2w_gl(cls, c2w_gl: np.ndarray, K: np.ndarray, width: int, height: int, **kw) -> Camera:
        """From a nerfstudio/Blender camera-to-world matrix (OpenGL axes)."""
        c2w_cv = np.asarray(c2w_gl, dtype=np.float64) @ GL_TO_CV
        return cls(
            K=np.asarray(K, np.float64), w2c=invert_pose(c2w_cv), width=int(width), height=int(height), **kw
        )

    @staticmethod
    def intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    # Focal lengths and principal point in pixels, read from K.
    fx = property(lambda self: float(self.K[0, 0]))
    fy = property(lambda self: float(self.K[1, 1]))
    cx = property(lambda self: float(self.K[0, 2]))
    cy = property(lambda self: float(self.K[1, 2]))

    @property
    def distorted(self) -> bool:
        """True when the camera has lens distortion (it is then undistorted before any stage uses it)."""
        return bool(np.any(np.asarray(self.dist) != 0))

    @property
    def fisheye(self) -> bool:
        return self.model == "OPENCV_FISHEYE"

    @property
    def c2w(self) -> np.ndarray:
        """[4, 4] camera-to-world, OpenCV axes."""
        return invert_pose(self.w2c)

    @property
    def c2w_gl(self) -> np.ndarray:
        """[4, 4] camera-to-world, OpenGL axes (transforms.json's ``transform_matrix``)."""
        return self.c2w @ GL_TO_CV

    @property
    def center(self) -> np.ndarray:
        """[3] camera position in world coordinates."""
        return self.c2w[:3, 3].copy()

    def scaled(self, factor: float) -> Camera:
        """The same camera at ``factor`` times the resolution (e.g. 0.5 for half size)."""
        K = self.K.copy()
        K[:2] *= factor
        w, h = round(self.width * factor), round(self.height * factor)
        return Camera(K=K, w2c=self.w2c.copy(), width=w, height=h, dist=self.dist.copy(), model=self.model)

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project [N, 3] world points: returns pixel coordinates [N, 2] (corner origin) and depth z [N]."""
        p = points_world @ self.w2c[:3, :3].T + self.w2c[:3, 3]
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (p[:, :2] / z[:, None]) * np.array([self.fx, self.fy]) + np.array([self.cx, self.cy])
        return uv, z

    def unproject(self, depth: np.ndarray) -> np.ndarray:
        """Back-project a [H, W] z-depth map (metres) to world points [H, W, 3] through pixel centres."""
        h, w = depth.shape
        u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        x = (u - self.cx) / self.fx * depth
        y = (v - self.cy) / self.fy * depth
        p_cam = np.stack([x, y, depth], axis=-1)
        c2w = self.c2w
        return p_cam @ c2w[:3, :3].T + c2w[:3, 3]


def look_at_gl(eye: np.ndarray, target: np.ndarray | tuple = (0.0, 0.0, 0.0)) -> np.ndarray:
    """[4, 4] camera-to-world in OpenGL axes for a camera at ``eye`` looking at ``target``, world z up."""
    eye = np.asarray(eye, np.float64)
    back = eye - np.asarray(target, np.float64)
    back /= np.linalg.norm(back)
    right = np.cross([0.0, 0.0, 1.0], back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = right, up, back, eye
    return T


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid [4, 4] transform."""
    T = np.asarray(T, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def is_rotation(R: np.ndarray, tol: float = 1e-4) -> bool:
    """True when ``R`` is a finite proper rotation (orthonormal, det +1) within ``tol``."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        return False
    return bool(np.allclose(R.T @ R, np.eye(3), atol=tol) and abs(np.linalg.det(R) - 1.0) < tol)
