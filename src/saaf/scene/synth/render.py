"""A headless table-top world in pybullet: physics to settle objects, TinyRenderer for images.

Conventions handled here, once (docs/SCENE_FORMAT.md):
- ``getCameraImage`` takes column-major OpenGL matrices; we pass ``(GL_TO_CV @ w2c).T`` flattened.
- TinyRenderer samples pixel (i, j) at integer viewport coordinates, i.e. at (i, j + 1) in corner-origin
  image coordinates for a symmetric frustum. We instead build an off-centre frustum from K so that every
  pixel is sampled at its centre (i + 0.5, j + 0.5) of the camera ``K`` we write (checked to < 0.02 px).
- The depth buffer is non-linear: z = f·n / (f − (f − n)·d).
- RGB is rendered at ``supersample`` times the size and area-averaged (TinyRenderer does not
  anti-alias); depth and ids come from a separate render at the output size, so each id is the exact
  surface hit through the pixel centre and agrees with the depth there.
"""

from __future__ import annotations

import ctypes
import os
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from saaf.scene.camera import GL_TO_CV, Camera
from saaf.scene.synth.catalogue import Shape


@dataclass(frozen=True)
class Light:
    """TinyRenderer's single directional light (same for every view of a scene)."""

    direction: tuple[float, float, float]
    ambient: float = 0.5
    diffuse: float = 0.55
    specular: float = 0.08
    shadow: bool = True
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)  # a warm or cool tint in the "varied" style


def projection_matrix(K: np.ndarray, width: int, height: int, near: float, far: float) -> list[float]:
    """pybullet projection (column-major 16 floats) sampling pixel centres of ``K`` at ``width`` x ``height``.

    TinyRenderer evaluates pixel i at viewport x = i; we shift the frustum by half a pixel so that this
    is the ray through u = i + 0.5 of K (and likewise for rows, which pybullet flips).
    """
    import pybullet as p

    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    rl, tb = near * width / fx, near * height / fy
    r_plus_l = near * (width - 2 * cx + 1) / fx
    t_plus_b = near * (2 * cy + 1 - height) / fy
    return list(
        p.computeProjectionMatrix(
            (r_plus_l - rl) / 2, (r_plus_l + rl) / 2, (t_plus_b - tb) / 2, (t_plus_b + tb) / 2, near, far
        )
    )


@contextmanager
def _quiet_native_output() -> Iterator[None]:
    """Silence what pybullet's C code prints on import and connect (build time, argv) on fds 1 and 2.

    Python exceptions raised inside still propagate and are reported once the fds are restored.
    """
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        saved = [os.dup(1), os.dup(2)]
    except OSError:  # no usable stdout/stderr: nothing to silence
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        yield
    finally:
        # C stdio buffers what pybullet printed; flush it while the fds still point at /dev/null.
        ctypes.CDLL(None).fflush(None)
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, devnull):
            os.close(fd)


class World:
    """A pybullet DIRECT client holding the scene's bodies. Use as a context manager."""

    def __init__(self, near: float = 0.02, far: float = 20.0, gravity: float = -9.81) -> None:
        with _quiet_native_output():
            import pybullet as p
            from pybullet_utils.bullet_client import BulletClient

            self.client = BulletClient(connection_mode=p.DIRECT)
        self._p = p
        self.client.setGravity(0, 0, gravity)
        self.client.setTimeStep(1.0 / 240.0)
        self.near, self.far = near, far
        self._tmp = tempfile.TemporaryDirectory(prefix="saaf-synth-")
        self._ntex = 0
        self._com: dict[int, np.ndarray] = {}  # body id -> centre of mass in the body's mesh frame

    def __enter__(self) -> World:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self.client is not None:
            self.client.disconnect()
            self.client = None
            self._tmp.cleanup()

    def add(
        self,
        shape: Shape,
        position: tuple[float, float, float],
        yaw: float = 0.0,
        mass: float = 0.0,
        collision_boxes: list[tuple[np.ndarray, np.ndarray]] | None = None,
    ) -> int:
        """Add a body; returns its pybullet id.

        A body with ``mass > 0`` collides through the convex hull of its mesh; a static body (mass 0)
        through ``collision_boxes`` [(half extents [3], centre [3]), ...] or not at all.
        """
        c = self.client
        m = shape.mesh
        vis = c.createVisualShape(
            self._p.GEOM_MESH,
            vertices=m.vertices.tolist(),
            indices=m.faces.ravel().tolist(),
            uvs=m.uvs.tolist(),
            normals=m.normals.tolist(),
            rgbaColor=list(shape.rgba),
        )
        if mass > 0:
            col = c.createCollisionShape(self._p.GEOM_MESH, vertices=m.vertices.tolist())
            com = [0.0, 0.0, float(m.vertices[:, 2].max()) * 0.4]
        elif collision_boxes:
            col = c.createCollisionShapeArray(
                [self._p.GEOM_BOX] * len(collision_boxes),
                halfExtents=[list(map(float, h)) for h, _ in collision_boxes],
                collisionFramePositions=[list(map(float, o)) for _, o in collision_boxes],
            )
            com = [0.0, 0.0, 0.0]
        else:
            col, com = -1, [0.0, 0.0, 0.0]
        orn = c.getQuaternionFromEuler([0.0, 0.0, yaw])
        body = c.createMultiBody(
            baseMass=mass,
            baseCollisionShapeIndex=col,
            baseVisualShapeIndex=vis,
            basePosition=list(position),
            baseOrientation=orn,
            baseInertialFramePosition=com,
        )
        self._com[body] = np.asarray(com, np.float64)
        if mass > 0:
            c.changeDynamics(body, -1, lateralFriction=0.9, rollingFriction=0.002, spinningFriction=0.002)
        if shape.texture is not None:
            path = Path(self._tmp.name) / f"tex{self._ntex:03d}.png"
            self._ntex += 1
            # A scratch file only pybullet reads: fast compression matters more than size here.
            Image.fromarray(np.ascontiguousarray(shape.texture)).save(path, compress_level=1)
            tex = c.loadTexture(str(path))
            c.changeVisualShape(body, -1, textureUniqueId=tex, rgbaColor=list(shape.rgba))
        return body

    def settle(self, steps: int = 480) -> None:
        """Step the simulation (default 2 s at 240 Hz) so dropped objects come to rest."""
        for _ in range(steps):
            self.client.stepSimulation()

    def pose(self, body: int) -> np.ndarray:
        """[4, 4] mesh-to-world transform of a body (the frame its Shape's vertices are given in)."""
        # pybullet reports the pose of the centre of mass, not of the mesh frame it was created in.
        pos, orn = self.client.getBasePositionAndOrientation(body)
        T = np.eye(4)
        T[:3, :3] = np.asarray(self.client.getMatrixFromQuaternion(orn)).reshape(3, 3)
        T[:3, 3] = np.asarray(pos) - T[:3, :3] @ self._com[body]
        return T

    def _render(self, camera: Camera, light: Light) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        w2c_gl = GL_TO_CV @ camera.w2c
        view = w2c_gl.T.ravel().tolist()
        proj = projection_matrix(camera.K, camera.width, camera.height, self.near, self.far)
        _, _, rgba, depth, seg = self.client.getCameraImage(
            camera.width,
            camera.height,
            view,
            proj,
            renderer=self._p.ER_TINY_RENDERER,
            lightDirection=list(light.direction),
            lightColor=list(light.color),
            lightAmbientCoeff=light.ambient,
            lightDiffuseCoeff=light.diffuse,
            lightSpecularCoeff=light.specular,
            shadow=int(light.shadow),
        )
        h, w = camera.height, camera.width
        return (
            np.asarray(rgba, np.uint8).reshape(h, w, 4)[..., :3],
            np.asarray(depth, np.float64).reshape(h, w),
            np.asarray(seg, np.int64).reshape(h, w),
        )

    def render(
        self, camera: Camera, light: Light, supersample: int = 2
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Render one view.

        Returns rgb [H, W, 3] uint8 (area average of ``supersample``² samples per pixel),
        depth [H, W] float64 z-depth in metres (0 where nothing was hit) and body [H, W] int64
        (pybullet body id, -1 where nothing was hit), both sampled at pixel centres.
        """
        s = int(supersample)
        rgb, dbuf, body = self._render(camera, light)
        depth = self.far * self.near / (self.far - (self.far - self.near) * dbuf)
        depth[body < 0] = 0.0
        if s > 1:
            hi, _, _ = self._render(camera.scaled(s), light)
            h, w = camera.height, camera.width
            rgb = hi.reshape(h, s, w, s, 3).astype(np.float64).mean(axis=(1, 3))
            rgb = np.clip(np.round(rgb), 0, 255).astype(np.uint8)
        return rgb, depth, body
