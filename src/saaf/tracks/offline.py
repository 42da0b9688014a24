"""The offline backend: no model weights and no ground truth, only RGB, depth and the known cameras.

Proposals: large planes (table top, floor, walls) found by RANSAC on the back-projected depth are one
proposal each; the remaining pixels are split into connected regions wherever depth jumps, or depth jumps
a little and colour changes a lot (a colour edge alone never splits: textures would shatter objects).
Propagation: every target pixel is back-projected with the target depth, projected into the source
frames and takes the track id found there if the source depth agrees (occlusion test), so masks follow
the geometry exactly and nothing occluded in the source is copied.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from saaf.errors import SaafError
from saaf.scene.camera import Camera
from saaf.tracks.base import FrameData, Masks, Propagator, Segmenter


@dataclass
class OfflineSegmenterConfig:
    """Thresholds of the geometric segmenter (relative ones scale with depth, so scenes of any size work).

    Attributes:
        depth_jump: neighbouring pixels whose depths differ by more than this fraction of their depth are cut.
        color_jump: RGB distance (0..sqrt 3) that, weighted with the depth jump, cuts an edge:
            ``dz / depth_jump + drgb / color_jump > 1``; > sqrt 3 means colour alone never cuts.
        plane_min_frac: a plane is a proposal when it holds at least this fraction of the image.
        plane_dist: inlier distance to a plane as a fraction of depth.
        plane_normal_deg: inliers' surface normals lie within this angle of the plane normal.
        max_planes: at most this many planes per frame.
        min_area: proposals smaller than this fraction of the image are dropped.
        ransac_iters: RANSAC hypotheses per plane.
        concave_fold: ``1 - cos`` of the angle between neighbours' normals at a concave crease that cuts
            (0.3: about 45 degrees), weighted with the depth and colour terms.
        fold_px: the normals compared at an edge are taken this many pixels either side of it (0: the
            edge's own pixels, whose normals straddle the crease). 1 cut the room's objects from the
            shelf boards they stand on (proposals merging two objects, 12 frames of the 30-object room:
            5 -> 0) but also cut ducks at the neck and mugs at the handle on table tops (4 objects
            split over 3 table-top scenes), so it stays 0 by default.
        bridge_px: regions joined by a neck thinner than about twice this many pixels are split there.
        surface_planes: a region made mostly (``surface_frac``) of up to this many planes (each holding
            at least a tenth of it: the boards and panels of a shelf, a small table top RANSAC missed) is
            a surface; what is left off its planes, standing in front of one of them and much smaller
            than the surface (``standing_ratio``), is cut from it as objects of their own (0: never).
        surface_frac: fraction of a region's pixels its planes must hold for it to be a surface.
        standing_ratio: a part left off the planes is an object on the surface when it stands in front of
            one of the surface's planes whose extent (the 5-95 % box diagonal of its points) is at least
            this many times the part's; each plane of a surface spans at least 1/this of the region.
        smooth_px: radius of the median filter applied to depth first (0: none).
        seed: RANSAC seed (proposals are deterministic).
    """

    depth_jump: float = 0.03
    color_jump: float = 2.0
    plane_min_frac: float = 0.06
    plane_dist: float = 0.008
    plane_normal_deg: float = 20.0
    max_planes: int = 4
    min_area: float = 0.001
    ransac_iters: int = 200
    concave_fold: float = 0.3
    fold_px: int = 0
    bridge_px: int = 2
    surface_planes: int = 8
    surface_frac: float = 0.6
    standing_ratio: float = 4.0
    smooth_px: int = 0
    seed: int = 0


def _normals(points: np.ndarray, valid: np.ndarray, step: int = 2) -> np.ndarray:
    """[H, W, 3] unit normals from central differences (``step`` pixels either side) of [H, W, 3]
    points; zeros where undefined."""
    p = np.where(valid[..., None], points, np.nan)
    du = np.full_like(p, np.nan)
    dv = np.full_like(p, np.nan)
    du[:, step:-step] = p[:, 2 * step :] - p[:, : -2 * step]
    dv[step:-step] = p[2 * step :] - p[: -2 * step]
    n = np.cross(dv, du)  # faces the camera (OpenCV axes: x right, y down, z forward)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = n / norm
    return np.nan_to_num(n)


class OfflineSegmenter(Segmenter):
    """Planes + depth/colour-connected regions; needs depth and the camera, never ground truth."""

    name = "offline"

    def __init__(self, cfg: OfflineSegmenterConfig | None = None) -> None:
        self.cfg = cfg or OfflineSegmenterConfig()

    def propose(
        self, image: np.ndarray, depth: np.ndarray | None = None, camera: Camera | None = None
    ) -> list[np.ndarray]:
        if depth is None or camera is None:
            raise SaafError("offline segmenter", "needs a depth map and the camera of every frame")
        h, w = depth.shape
        valid = depth > 0
        if not valid.any():
            return []
        if self.cfg.smooth_px > 0:
            # A median keeps depth edges sharp while removing the speckle of rendered (splat) depth, which
            # would otherwise cut surfaces apart through noisy normals.
            size = 2 * self.cfg.smooth_px + 1
            depth = np.where(valid, ndimage.median_filter(depth, size=size), 0).astype(np.float32)
        points = camera.unproject(depth)
        normals = _normals(points, valid)
        has_normal = valid & np.any(normals != 0, -1)
        planes = self._planes(points, normals, has_normal, depth)
        # Pixels without a normal (the image border, next to unknown depth) join a neighbour at the end.
        rest = has_normal.copy()
        for m in planes:
            rest &= ~m
        regions = self._regions(image, depth, points, normals, rest, camera.center)
        min_px = self._min_px(h, w)
        props = [(m, True) for m in planes] + [(m, False) for m in regions]
        props = [p for p in props if p[0].sum() >= min_px]
        props.sort(key=lambda p: -int(p[0].sum()))
        return self._fill_gaps([m for m, _ in props], [flat for _, flat in props], valid)

    def _min_px(self, h: int, w: int) -> float:
        """Smallest proposal in pixels: ``min_area`` of the image, and never less than a square of
        ``2 bridge_px + 1`` pixels a side (normals come from differences 2 px either side; a smaller
        region has no interior and is an edge artefact, as rendered depth shows on tiny images)."""
        return max(self.cfg.min_area * h * w, (2 * self.cfg.bridge_px + 1) ** 2)

    def _fill_gaps(
        self, props: list[np.ndarray], is_plane: list[bool], valid: np.ndarray
    ) -> list[np.ndarray]:
        """Give unclaimed pixels near a proposal (the image border, where normals are undefined, and
        thin cracks) to the nearest proposal.

        A plane never grows over an unclaimed blob thicker than a crack (it survives an opening of
        ``bridge_px``): that is what was too small to propose here, typically a small object, and the
        table's rim over it would hand it to the table's track in the next frames (measured: a sphere
        of ~200 px at 320x240 went 95 % into the floor's track). An object's proposal still takes the
        blobs beside it: its own small parts (a mug's handle cut off at the crease).
        """
        if not props:
            return props
        lab = np.zeros(valid.shape, np.int32)
        for k, m in enumerate(props):
            lab[m] = k + 1
        dist, (ri, ci) = ndimage.distance_transform_edt(lab == 0, return_indices=True)
        blobs = ndimage.binary_opening(valid & (lab == 0), iterations=self.cfg.bridge_px)
        plane_lab = np.array([False, *is_plane])
        grow = valid & (lab == 0) & (dist <= self.cfg.bridge_px)
        grow &= ~(blobs & plane_lab[lab[ri, ci]])
        lab[grow] = lab[ri[grow], ci[grow]]
        return [lab == k + 1 for k in range(len(props))]

    def _planes(self, points: np.ndarray, normals: np.ndarray, usable: np.ndarray, depth: np.ndarray):
        """Masks of the large planes, each the union of its inliers (a floor split by a table is one)."""
        cfg = self.cfg
        rng = np.random.default_rng(cfg.seed)
        h, w = depth.shape
        min_px = cfg.plane_min_frac * h * w
        cos_tol = np.cos(np.deg2rad(cfg.plane_normal_deg))
        free = usable.copy()
        out = []
        for _ in range(cfg.max_planes):
            idx = np.flatnonzero(free)
            if idx.size < min_px:
                break
            pts, nrm, z = points.reshape(-1, 3)[idx], normals.reshape(-1, 3)[idx], depth.reshape(-1)[idx]
            sample = rng.choice(idx.size, size=min(idx.size, 3000), replace=False)
            # All hypotheses at once: [iters, 3] normals scored against the sample in one product.
            tri = pts[rng.integers(0, idx.size, size=(cfg.ransac_iters, 3))]  # [iters, 3 points, 3]
            n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            norm = np.linalg.norm(n, axis=1)
            ok = norm > 1e-12
            n = n[ok] / norm[ok, None]
            d = -np.einsum("ij,ij->i", n, tri[ok, 0])
            ps, ns, zs = pts[sample], nrm[sample], z[sample]
            dist = np.abs(ps @ n.T + d)  # [sample, hypotheses]
            tol = cfg.plane_dist * zs[:, None]
            inl = (dist < tol / 3) | ((dist < tol) & (np.abs(ns @ n.T) > cos_tol))
            counts = inl.sum(0)
            best, best_count = None, 0
            if counts.size:
                k = int(np.argmax(counts))
                best, best_count = (n[k], float(d[k])), int(counts[k])
            if best is None or best_count / sample.size * idx.size < min_px:
                break
            inl = self._inliers(pts, nrm, z, *best, cos_tol)
            # Least-squares refit on the inliers, then the final inlier set.
            q = pts[inl]
            centre = q.mean(0)
            n = np.linalg.svd(q - centre, full_matrices=False)[2][-1]
            inl = self._inliers(pts, nrm, z, n, -n @ centre, cos_tol)
            mask = np.zeros(h * w, bool)
            mask[idx[inl]] = True
            mask = ndimage.binary_opening(mask.reshape(h, w), iterations=1)
            free &= ~mask
            if mask.sum() < min_px:
                continue
            out.append(mask)
        return out

    def _inliers(self, pts, nrm, z, n, d, cos_tol) -> np.ndarray:
        # Points very close to the plane count whatever their normal: far, grazing parts of a floor have
        # normals too noisy (quantised depth) for the angle test.
        dist = np.abs(pts @ n + d)
        tol = self.cfg.plane_dist * z
        return (dist < tol / 3) | ((dist < tol) & (np.abs(nrm @ n) > cos_tol))

    def _regions(
        self,
        image: np.ndarray,
        depth: np.ndarray,
        points: np.ndarray,
        normals: np.ndarray,
        rest: np.ndarray,
        center: np.ndarray | None = None,
    ) -> list[np.ndarray]:
        """Connected regions of ``rest``: neighbours are joined unless depth jumps, the surface folds
        inwards (where two objects touch the crease is concave; an object's own edges are convex), or
        colour changes together with one of those."""
        cfg = self.cfg
        h, w = depth.shape
        ids = np.arange(h * w).reshape(h, w)
        rows, cols = [], []
        g = cfg.fold_px
        for axis, sl_a, sl_b in (
            (1, (slice(None), slice(0, -1)), (slice(None), slice(1, None))),
            (0, (slice(0, -1), slice(None)), (slice(1, None), slice(None))),
        ):
            za, zb = depth[sl_a], depth[sl_b]
            dz = np.abs(za - zb) / np.maximum(np.minimum(za, zb), 1e-6)
            dc = np.linalg.norm(image[sl_a] - image[sl_b], axis=-1)
            # Normals and points a few pixels either side of the edge: the normals next to it come from
            # differences straddling the crease and are blends of both sides (at a can's base on a board
            # they differed by under a degree, and the can stayed joined to the shelf).
            na, nb = _shifted(normals, sl_a, axis, -g), _shifted(normals, sl_b, axis, g)
            pa, pb = _shifted(points, sl_a, axis, -g), _shifted(points, sl_b, axis, g)
            concave = np.sum((nb - na) * (pb - pa), -1) < 0
            fold = np.where(concave, 1.0 - np.sum(na * nb, -1), 0.0)
            score = dz / cfg.depth_jump + dc / cfg.color_jump + fold / cfg.concave_fold
            keep = rest[sl_a] & rest[sl_b] & (score < 1.0)
            rows.append(ids[sl_a][keep])
            cols.append(ids[sl_b][keep])
        r, c = np.concatenate(rows), np.concatenate(cols)
        graph = coo_matrix((np.ones(r.size, np.int8), (r, c)), shape=(h * w, h * w))
        _, labels = connected_components(graph, directed=False)
        labels = labels.reshape(h, w)
        labels[~rest] = -1
        uniq, counts = np.unique(labels[rest], return_counts=True)
        min_px = self._min_px(h, w)
        out, surfaces = [], []
        for u, n in zip(uniq, counts, strict=True):
            if n >= min_px:
                for part in self._split_bridges(labels == u, min_px):
                    cut = self._split_standing(part, points, normals, depth, center, min_px)
                    surfaces += [len(cut) > 1] + [False] * (len(cut) - 1)
                    out += cut
        return _merge_enclosed(out, points, depth, cfg.plane_dist, surfaces)

    def _split_standing(
        self,
        region: np.ndarray,
        points: np.ndarray,
        normals: np.ndarray,
        depth: np.ndarray,
        center: np.ndarray | None,
        min_px: float,
    ) -> list[np.ndarray]:
        """Cut the objects standing on a surface from the surface's region.

        An object standing on a shelf board or in front of its back panel meets it with continuous depth
        and often no crease the normals resolve, so one region holds the shelf and everything on it
        (the 30-object room, seed 0: a shelf proposal held a bottle, a mug and two balls in 12 frames,
        and the four were never tracked). Geometry tells them apart: the region is peeled into planes;
        when at most ``surface_planes`` planes hold ``surface_frac`` of it, it is a surface, and each
        connected part left off all its planes that lies in front of one of them (on the cameras' side:
        standing on it or before it, a concave meeting) and is ``standing_ratio`` times smaller than
        that plane is a proposal of its own. The parts of a convex object (a box's second face, a
        mug's curved sides) lie behind its planes, and a mug's handle is not that much smaller than
        its body, so objects are not cut up; pieces below ``min_px`` stay with the surface.
        """
        cfg = self.cfg
        if center is None or cfg.surface_planes <= 0 or region.sum() < 2 * min_px:
            return [region]
        total = int(region.sum())
        size = _extent(points[region])
        cos_tol = np.cos(np.deg2rad(cfg.plane_normal_deg))
        left = region.copy()
        planes: list[tuple[np.ndarray, float, float]] = []  # normal, offset, extent of its piece
        for _ in range(cfg.surface_planes):
            if left.sum() < max(min_px, 0.05 * total):
                break
            n, d, _, _ = fit_plane(points[left], cfg.plane_dist * depth[left])
            # The plane's part: its inliers (the rule of the RANSAC planes) in pieces of at least min_px
            # (a plane through the leftovers of several things crosses each of them in a thin strip).
            dist, tol = np.abs(points @ n + d), cfg.plane_dist * depth
            on = left & ((dist < tol / 3) | ((dist < tol) & (np.abs(normals @ n) > cos_tol)))
            pieces, count = ndimage.label(on)
            sizes = ndimage.sum_labels(on, pieces, np.arange(1, count + 1))
            on = np.isin(pieces, 1 + np.flatnonzero(sizes >= min_px))
            # A plane of the surface spans much of it; the largest plane left being small (a book's
            # cover, a box's face) means what is left are the things on it.
            piece = _extent(points[on])
            if on.sum() < max(min_px, 0.05 * total) or cfg.standing_ratio * piece < size:
                break
            planes.append((n, d, piece))
            left &= ~on
        if not planes or left.sum() > (1.0 - cfg.surface_frac) * total:
            return [region]
        parts, count = ndimage.label(ndimage.binary_opening(left, iterations=1))
        cut = []
        for k, box in enumerate(ndimage.find_objects(parts), start=1):
            blob = np.zeros_like(region)
            blob[box] = parts[box] == k
            # Back the rim the opening took off (what of it is off the planes).
            blob = ndimage.binary_dilation(blob, iterations=1) & left
            if blob.sum() < min_px:
                continue
            for part in self._split_bridges(blob, min_px):  # two objects side by side on it
                # An object has a body: a strip (a board's front edge, a rim whose normals are blends)
                # has no core left after eroding ``bridge_px``, as in _split_bridges.
                core = ndimage.binary_erosion(part, iterations=cfg.bridge_px)
                if part.sum() < min_px or core.sum() < min_px / 2:
                    continue
                # In front of a plane much larger than the part: most of the part lies beyond twice
                # the inlier tolerance on the camera's side of a plane whose piece is ``standing_ratio``
                # times its size (a faceted mug's handle stands before a facet little larger than it:
                # a table-top mug was cut so with the surface's size as the measure).
                pp, tol = points[part], cfg.plane_dist * depth[part]
                need = cfg.standing_ratio * _extent(pp)
                if any(
                    e >= need and np.median(np.sign(center @ n + d) * (pp @ n + d) / tol) > 2.0
                    for n, d, e in planes
                ):
                    cut.append(part)
        if not cut:
            return [region]
        # The surface first: _regions marks it as one, so that _merge_enclosed never puts back in what
        # was cut from it (the objects lie in its holes).
        rest = region.copy()
        for part in cut:
            rest &= ~part
        return [rest, *cut]

    def _split_bridges(self, region: np.ndarray, min_px: float) -> list[np.ndarray]:
        """Cut thin bridges (two touching objects meet in a few pixels where depth is continuous).

        The region is eroded; when it falls apart into several large cores, every pixel goes to its
        nearest core.
        """
        box = ndimage.find_objects(region.astype(np.int8))[0]
        core = np.zeros_like(region)
        core[box] = ndimage.binary_erosion(region[box], iterations=self.cfg.bridge_px)
        parts, n = ndimage.label(core)
        if n < 2:
            return [region]
        sizes = ndimage.sum_labels(core, parts, index=np.arange(1, n + 1))
        big = [k + 1 for k in range(n) if sizes[k] >= min_px / 2]
        if len(big) < 2:
            return [region]
        seeds = np.where(np.isin(parts, big), parts, 0)
        nearest = ndimage.distance_transform_edt(seeds == 0, return_distances=False, return_indices=True)
        owner = seeds[nearest[0], nearest[1]]
        return [region & (owner == k) for k in big]


def _extent(points: np.ndarray) -> float:
    """Size of [N, 3] points: the diagonal of their 5-95 % box (a few stray pixels do not count)."""
    if len(points) == 0:
        return 0.0
    lo, hi = np.percentile(points, [5, 95], axis=0)
    return float(np.linalg.norm(hi - lo))


def _shifted(a: np.ndarray, sl: tuple[slice, slice], axis: int, by: int) -> np.ndarray:
    """``a[sl]`` with every pixel taken ``by`` pixels further along ``axis`` (clamped at the border)."""
    if by == 0:
        return a[sl]
    n = a.shape[axis]
    idx = np.clip(np.arange(n) + by, 0, n - 1)
    return np.take(a, idx, axis=axis)[sl]


def _merge_enclosed(
    regions: list[np.ndarray],
    points: np.ndarray,
    depth: np.ndarray,
    plane_dist: float,
    surfaces: list[bool] | None = None,
) -> list[np.ndarray]:
    """Merge a region lying in a hole of another into it: the inside of a mug or bowl is cut from its
    outside by the depth jump at the rim, yet it belongs to the same object.

    Planes found by RANSAC are not passed here (every object lies in a hole of the table), and a region
    that is itself flat (a surface RANSAC missed: a fifth plane, a patch of noisy depth) never takes in
    what lies in its holes: a small object standing on it is not its cavity. ``surfaces`` (one flag per
    region) marks regions known to be surfaces (``OfflineSegmenter._split_standing`` cut objects from
    them): they count as flat, whatever their planes.
    """
    flags = surfaces if surfaces is not None else [False] * len(regions)
    order = sorted(range(len(regions)), key=lambda k: -int(regions[k].sum()))
    regions = [regions[k] for k in order]
    filled = [ndimage.binary_fill_holes(m) for m in regions]
    flat: dict[int, bool] = {j: True for j, k in enumerate(order) if flags[k]}
    owner = list(range(len(regions)))
    for i in range(len(regions)):
        for j in range(len(regions)):
            if i != j and owner[j] == j and not np.any(regions[i] & ~filled[j]):
                if j not in flat:
                    flat[j] = _is_flat(points[regions[j]], depth[regions[j]], plane_dist)
                if flat[j]:
                    continue
                owner[i] = j
                break
    out = []
    for j in range(len(regions)):
        if owner[j] == j:
            m = regions[j].copy()
            for i in range(len(regions)):
                if owner[i] == j:
                    m |= regions[i]
            out.append(m)
    return out


def _is_flat(points: np.ndarray, z: np.ndarray, plane_dist: float, min_on: float = 0.8) -> bool:
    """Whether ``min_on`` of [N, 3] points lie within ``plane_dist`` x depth of one plane."""
    return len(points) >= 10 and fit_plane(points, plane_dist * z)[2] >= min_on


def fit_plane(
    points: np.ndarray, tol: np.ndarray, rounds: int = 2, hypotheses: int = 64, seed: int = 0
) -> tuple[np.ndarray, float, float, float]:
    """Robust plane through [N, 3] points: (unit normal, offset, fraction of points within ``tol`` [N]
    of it, in-plane spread of those inliers (second singular value per sqrt point, metres)).

    RANSAC first (``hypotheses`` planes through random point triples and the least-squares plane,
    scored on up to 2000 points; seeded, so deterministic), then least-squares refits on the inliers: a
    track that went round a room's corner holds two walls, whose least-squares plane is neither.
    """
    rng = np.random.default_rng(seed)
    num = len(points)
    centre = points.mean(0)
    cands = [np.linalg.svd(points - centre, full_matrices=False)[2][2]]
    offsets = [float(-cands[0] @ centre)]
    if num >= 3:
        tri = points[rng.integers(0, num, size=(hypotheses, 3))]
        nh = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        norm = np.linalg.norm(nh, axis=1)
        ok = norm > 1e-12
        nh = nh[ok] / norm[ok, None]
        cands += list(nh)
        offsets += list(-np.einsum("ij,ij->i", nh, tri[ok, 0]))
    normals, offs = np.array(cands), np.array(offsets)
    sub = rng.choice(num, size=min(num, 2000), replace=False)
    score = (np.abs(points[sub] @ normals.T + offs) < tol[sub, None]).sum(0)
    k = int(np.argmax(score))
    n, d = normals[k], float(offs[k])
    for _ in range(rounds):
        on = np.abs(points @ n + d) < tol
        if on.sum() < 3:
            break
        q = points[on]
        c = q.mean(0)
        n = np.linalg.svd(q - c, full_matrices=False)[2][2]
        d = float(-n @ c)
    on = np.abs(points @ n + d) < tol
    q = points[on] if on.sum() >= 3 else points
    sv = np.linalg.svd(q - q.mean(0), full_matrices=False)[1]
    return n, d, float(on.mean()), float(sv[1] / np.sqrt(len(q)))


@dataclass
class OfflinePropagatorConfig:
    """Reprojection settings.

    Attributes:
        depth_tol: a target pixel takes a source id when the reprojected depth agrees with the source depth
            within this fraction of the depth (the occlusion test).
        close_px: radius of the morphological closing that fills pinholes of reprojected masks.
    """

    depth_tol: float = 0.03
    close_px: int = 1


class OfflinePropagator(Propagator):
    """Backward reprojection with an occlusion test against the source depth."""

    name = "offline"

    def __init__(self, frames: FrameData, cfg: OfflinePropagatorConfig | None = None) -> None:
        self.frames = frames
        self.cfg = cfg or OfflinePropagatorConfig()

    def propagate(self, sources: Mapping[int, Masks], target: int) -> Masks:
        cam_t = self.frames.camera(target)
        depth_t = self.frames.require_depth(target)
        h, w = depth_t.shape
        valid = depth_t > 0
        world = cam_t.unproject(depth_t)[valid]  # [P, 3]
        labels = np.zeros(world.shape[0], np.int64)
        for src, masks in sources.items():
            if not masks:
                continue
            cam_s = self.frames.camera(src)
            depth_s = self.frames.require_depth(src)
            id_map = np.zeros(depth_s.shape, np.int64)
            for tid, m in masks.items():
                id_map[m] = tid
            uv, z = cam_s.project(world)
            todo = labels == 0
            with np.errstate(invalid="ignore"):
                col = np.floor(uv[:, 0])
                row = np.floor(uv[:, 1])
                inside = todo & (z > 0) & (col >= 0) & (col < cam_s.width) & (row >= 0) & (row < cam_s.height)
            ii = np.flatnonzero(inside)
            r0, c0, zi = row[ii].astype(int), col[ii].astype(int), z[ii]
            # Of the 3x3 source pixels around the projection, the one whose depth agrees best: a single
            # nearest pixel fails on surfaces seen at grazing angles and next to silhouettes.
            best_err = np.full(ii.size, np.inf)
            best_lab = np.zeros(ii.size, np.int64)
            for dr in (0, -1, 1):
                for dc in (0, -1, 1):
                    r = np.clip(r0 + dr, 0, cam_s.height - 1)
                    c = np.clip(c0 + dc, 0, cam_s.width - 1)
                    ds = depth_s[r, c]
                    err = np.where(ds > 0, np.abs(ds - zi) / zi, np.inf)
                    better = err < best_err
                    best_err[better] = err[better]
                    best_lab[better] = id_map[r[better], c[better]]
            seen = best_err < self.cfg.depth_tol
            labels[ii[seen]] = best_lab[seen]
        out_map = np.zeros((h, w), np.int64)
        out_map[valid] = labels
        out: Masks = {}
        r = self.cfg.close_px
        for tid, box in enumerate(ndimage.find_objects(out_map.astype(np.int32)), start=1):
            if box is None:
                continue
            m = out_map == tid
            if r > 0:
                # Close inside the mask's box (padded by the radius) only: far cheaper than the full frame.
                rows = slice(max(box[0].start - r, 0), box[0].stop + r)
                cols = slice(max(box[1].start - r, 0), box[1].stop + r)
                closed = ndimage.binary_closing(m[rows, cols], iterations=r)
                m[rows, cols] |= closed & (out_map[rows, cols] == 0)
            out[tid] = m
        return out
