"""Triangle meshes for the synthetic scenes: an OBJ reader for the shipped assets and procedural shapes.

pybullet's ``createVisualShape`` takes one index per corner, so every mesh here is stored *unified*:
each vertex carries its own position, texture coordinate and normal (OBJ's separate v/vt/vn indices are
merged on load). Meshes are in metres, z up, resting on z = 0 unless stated otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from saaf.errors import SaafError


@dataclass
class Mesh:
    """A unified triangle mesh.

    vertices: [V, 3] float64 positions (metres).
    uvs:      [V, 2] float64 texture coordinates (u right, v up, OBJ convention).
    normals:  [V, 3] float64 unit normals.
    faces:    [F, 3] int32 vertex indices, counter-clockwise seen from outside (pybullet culls back faces).
    """

    vertices: np.ndarray
    uvs: np.ndarray
    normals: np.ndarray
    faces: np.ndarray

    def transformed(self, R: np.ndarray | None = None, scale: float | np.ndarray = 1.0) -> Mesh:
        """The mesh scaled (per axis if ``scale`` is [3]) then rotated by ``R`` [3, 3]."""
        R = np.eye(3) if R is None else np.asarray(R, np.float64)
        s = np.broadcast_to(np.asarray(scale, np.float64), (3,))
        v = (self.vertices * s) @ R.T
        # Normals transform with the inverse transpose of the linear map.
        n = (self.normals / s) @ R.T
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        faces = self.faces if np.prod(s) > 0 else self.faces[:, ::-1]
        return Mesh(v, self.uvs.copy(), n, faces.copy())

    def rest_on_ground(self, center_xy: bool = True) -> Mesh:
        """The mesh shifted so that its lowest point is at z = 0 (and its xy box centred at the origin)."""
        lo, hi = self.vertices.min(0), self.vertices.max(0)
        shift = np.array([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
        if not center_xy:
            shift[:2] = 0
        return Mesh(self.vertices + shift, self.uvs, self.normals, self.faces)

    @property
    def extent(self) -> np.ndarray:
        """[3] size of the axis-aligned bounding box."""
        return self.vertices.max(0) - self.vertices.min(0)


def merge(meshes: list[Mesh]) -> Mesh:
    """One mesh holding all of ``meshes`` (they share one texture)."""
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return Mesh(
        np.concatenate([m.vertices for m in meshes]),
        np.concatenate([m.uvs for m in meshes]),
        np.concatenate([m.normals for m in meshes]),
        np.concatenate([m.faces + o for m, o in zip(meshes, offsets, strict=True)]).astype(np.int32),
    )


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """[V, 3] area-weighted vertex normals of a triangle mesh."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def load_obj(path: str | Path) -> Mesh:
    """Read a Wavefront OBJ (v, vt, vn, polygon faces) into a unified mesh; missing normals are computed.

    Written by hand because it is ~40 lines and the shipped assets only use this subset of the format.
    """
    path = Path(path)
    if not path.is_file():
        raise SaafError(path, "mesh file not found")
    pos: list[list[float]] = []
    tex: list[list[float]] = []
    nrm: list[list[float]] = []
    corners: dict[tuple[int, int, int], int] = {}
    faces: list[list[int]] = []
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        parts = line.split()
        if not parts:
            continue
        tag = parts[0]
        if tag == "v":
            pos.append([float(x) for x in parts[1:4]])
        elif tag == "vt":
            tex.append([float(x) for x in parts[1:3]])
        elif tag == "vn":
            nrm.append([float(x) for x in parts[1:4]])
        elif tag == "f":
            ids = []
            for c in parts[1:]:
                fields = (c.split("/") + ["", ""])[:3]
                key = tuple(
                    _obj_index(f, n) for f, n in zip(fields, (len(pos), len(tex), len(nrm)), strict=True)
                )
                ids.append(corners.setdefault(key, len(corners)))
            faces.extend([ids[0], ids[k], ids[k + 1]] for k in range(1, len(ids) - 1))
    if not faces:
        raise SaafError(path, "OBJ file has no faces")
    keys = np.array(list(corners.keys()), dtype=np.int64)
    P = np.asarray(pos, np.float64)
    T = np.asarray(tex, np.float64) if tex else np.zeros((1, 2))
    F = np.asarray(faces, np.int32)
    vertices = P[keys[:, 0]]
    uvs = np.where(keys[:, 1:2] >= 0, T[np.maximum(keys[:, 1], 0)], 0.0)
    if nrm and np.all(keys[:, 2] >= 0):
        normals = np.asarray(nrm, np.float64)[keys[:, 2]]
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    else:
        normals = vertex_normals(vertices, F)
    return Mesh(vertices, uvs, normals, F)


def _obj_index(field: str, count: int) -> int:
    """0-based index of an OBJ reference (1-based, negative = from the end), -1 when absent."""
    if not field:
        return -1
    i = int(field)
    return i - 1 if i > 0 else count + i


def lathe(radius: np.ndarray, height: np.ndarray, segments: int = 48) -> Mesh:
    """Surface of revolution about z of the profile (radius [K], height [K]), bottom to top.

    Texture coordinates: u goes once around (seam at +x), v runs along the profile's arc length from
    0 at its first point to 1 at its last, so textures are painted in horizontal bands.
    Profile points with radius 0 close the surface at the axis.
    """
    r = np.asarray(radius, np.float64)
    z = np.asarray(height, np.float64)
    seg = np.r_[0.0, np.cumsum(np.hypot(np.diff(r), np.diff(z)))]
    v = seg / seg[-1]
    theta = np.linspace(0.0, 2 * np.pi, segments + 1)
    ct, st = np.cos(theta), np.sin(theta)
    X = r[:, None] * ct[None]
    Y = r[:, None] * st[None]
    Z = np.repeat(z[:, None], segments + 1, axis=1)
    verts = np.stack([X, Y, Z], -1).reshape(-1, 3)
    uvs = np.stack(np.broadcast_arrays(theta[None] / (2 * np.pi), v[:, None]), -1).reshape(-1, 2)
    # Profile normal (dz, -dr) rotated about the axis: outward for a bottom-to-top profile.
    dr = np.gradient(r)
    dz = np.gradient(z)
    pn = np.stack([dz, -dr], -1)
    pn /= np.maximum(np.linalg.norm(pn, axis=1, keepdims=True), 1e-12)
    N = np.stack(np.broadcast_arrays(pn[:, :1] * ct[None], pn[:, :1] * st[None], pn[:, 1:2]), -1)
    normals = N.reshape(-1, 3)
    K, S = len(r), segments + 1
    i, j = np.meshgrid(np.arange(K - 1), np.arange(segments), indexing="ij")
    a = (i * S + j).ravel()
    b = (i * S + j + 1).ravel()
    c = ((i + 1) * S + j + 1).ravel()
    d = ((i + 1) * S + j).ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    tri = verts[faces]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    return Mesh(verts, uvs, normals, faces[area > 1e-14].astype(np.int32))


def sphere(radius: float, rings: int = 24, segments: int = 48, squash: tuple = (1.0, 1.0, 1.0)) -> Mesh:
    """A UV sphere (an ellipsoid with ``squash`` per-axis factors) resting on z = 0."""
    phi = np.linspace(-np.pi / 2, np.pi / 2, rings + 1)
    m = lathe(radius * np.cos(phi), radius * np.sin(phi), segments)
    m.vertices[np.abs(m.vertices) < 1e-12] = 0.0
    return m.transformed(scale=np.asarray(squash)).rest_on_ground()


def apple(radius: float, stem_length: float = 0.018, rings: int = 28, segments: int = 48) -> Mesh:
    """An apple with dimples at both poles and a stem, as one lathe profile.

    v < 0.88 of the texture is the skin; the stem occupies the top of the profile (v > 0.9).
    """
    t = np.linspace(0.0, np.pi, rings)
    # Heart-ish profile: wider above the equator, with a dimple at the top and a shallower one below.
    r = radius * np.sin(t) * (1.0 + 0.08 * np.sin(t - 0.3))
    z = -radius * np.cos(t) * 0.92
    dimple = radius * 0.18 * np.exp(-(((np.pi - t) / 0.35) ** 2))
    z -= dimple
    z += radius * 0.08 * np.exp(-((t / 0.3) ** 2))
    stem_r = radius * 0.06
    top = z[-1]
    sr = np.array([stem_r, stem_r, stem_r * 0.8, 0.0])
    sz = top + np.array([0.0, stem_length * 0.6, stem_length, stem_length])
    m = lathe(np.r_[r[:-1], sr], np.r_[z[:-1], sz], segments)
    return m.rest_on_ground()


def bottle(radius: float, height: float, neck_radius: float, neck_length: float, segments: int = 48) -> Mesh:
    """A bottle: flat bottom, straight body, rounded shoulder, neck and a cap (bands bottom to top)."""
    body = height - neck_length
    shoulder = np.linspace(0, np.pi / 2, 8)
    sh_h = 0.25 * body
    r = np.r_[
        0.0,
        radius * 0.9,
        radius,
        np.full(1, radius),
        neck_radius + (radius - neck_radius) * np.cos(shoulder),
        neck_radius,
        neck_radius * 1.12,
        neck_radius * 1.12,
        0.0,
    ]
    z = np.r_[
        0.0,
        0.0,
        radius * 0.1,
        body - sh_h,
        body - sh_h + sh_h * np.sin(shoulder),
        height - neck_length * 0.3,
        height - neck_length * 0.3,
        height,
        height,
    ]
    return lathe(r, z, segments)


def cylinder(radius: float, height: float, bevel: float = 0.003, segments: int = 48) -> Mesh:
    """A closed cylinder with slightly bevelled rims (a can)."""
    r = np.array([0.0, radius - bevel, radius, radius, radius - bevel, 0.0])
    z = np.array([0.0, 0.0, bevel, height - bevel, height, height])
    return lathe(r, z, segments)


def box(size: tuple[float, float, float]) -> Mesh:
    """An axis-aligned box of ``size`` (x, y, z) resting on z = 0, centred in xy.

    Each face maps the whole texture (u, v in [0, 1]) so a photo or pattern shows on every side.
    """
    hx, hy, hz = (s / 2 for s in size)
    # For each face: normal, and two in-plane axes (u, v) with u x v = normal (counter-clockwise).
    faces_def = [
        ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
        ((-1, 0, 0), (0, -1, 0), (0, 0, 1)),
        ((0, 1, 0), (-1, 0, 0), (0, 0, 1)),
        ((0, -1, 0), (1, 0, 0), (0, 0, 1)),
        ((0, 0, 1), (1, 0, 0), (0, 1, 0)),
        ((0, 0, -1), (1, 0, 0), (0, -1, 0)),
    ]
    half = np.array([hx, hy, hz])
    verts, uvs, normals, faces = [], [], [], []
    for n, u, v in faces_def:
        n, u, v = (np.array(a, np.float64) for a in (n, u, v))
        base = len(verts)
        for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
            verts.append((n + su * u + sv * v) * half)
            uvs.append(((su + 1) / 2, (sv + 1) / 2))
            normals.append(n)
        faces += [[base, base + 1, base + 2], [base, base + 2, base + 3]]
    m = Mesh(np.array(verts), np.array(uvs, np.float64), np.array(normals), np.array(faces, np.int32))
    m.vertices[:, 2] += hz
    return m
