"""``check_scene``: structural validation of a scene and the reprojection consistency of its ground truth.

Structure: every referenced file exists, image / depth / instance sizes match the intrinsics, poses are
finite rotations, intrinsics are positive, queries name known instances. Consistency: for each view and
its nearest views (by camera centre), the object pixels of view a are lifted to 3D with a's depth,
projected into view b and depth-tested against b's depth. A point at b's surface depth must land on the
same instance id; a point clearly in front of everything b sees around that pixel contradicts b's depth
(a free-space violation: this is what a wrong pose produces, and what an id test alone would miss, since
the depth test would discard such points as occluded); a point behind b's surface is occluded and not
counted. The fraction of counted points that keep their id says whether poses, depth and ids agree.
Views taken through a distorting lens are checked as the stages see them: undistorted (``saaf.scene.
undistort``), which the check does once and caches for the runs that follow.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np
from scipy.ndimage import minimum_filter
from tqdm import tqdm

from saaf.errors import SaafError
from saaf.scene.camera import is_rotation
from saaf.scene.load import SceneSpec, undistort_plan, undistort_scene
from saaf.scene.scene import Scene
from saaf.scene.undistort import pinhole

# PIL modes that hold one channel of integers: 8- and 16-bit PNG grey, and PIL's 32-bit integer mode.
_SINGLE_CHANNEL_MODES = ("L", "I", "I;16", "I;16B", "I;16L")


@dataclass
class Problem:
    """A structural problem: the file (or folder) at fault and what is wrong."""

    where: str
    problem: str

    def __str__(self) -> str:
        return f"{self.where}: {self.problem}"


@dataclass
class PairConsistency:
    """Reprojection of view ``a``'s object pixels into view ``b``.

    checked:    object pixels of a that are counted: inside b and either at b's surface depth (visible)
                or in front of every surface b sees in the 3x3 pixels around (free-space violations).
    same:       visible ones that land on the same instance id in b.
    violations: the free-space violations among ``checked`` (they count as mismatches).
    """

    a: int
    b: int
    checked: int
    same: int
    violations: int = 0

    @property
    def fraction(self) -> float:
        return self.same / self.checked if self.checked else float("nan")


@dataclass
class CheckReport:
    """What ``check_scene`` found. ``consistency`` is None when the scene lacks depth or instance maps;
    ``notes`` say what a run will do to the scene (undistort its cameras)."""

    frames: int
    problems: list[Problem] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    pairs: list[PairConsistency] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """True when there is no structural problem."""
        return not self.problems

    @property
    def checked_pixels(self) -> int:
        return sum(p.checked for p in self.pairs)

    @property
    def violations(self) -> int:
        return sum(p.violations for p in self.pairs)

    @property
    def consistency(self) -> float | None:
        """Fraction of counted reprojected object pixels (over all pairs) that keep their instance id."""
        n = self.checked_pixels
        return sum(p.same for p in self.pairs) / n if n else None

    def error(self) -> SaafError | None:
        """The first structural problem as a SaafError (naming how many more there are), or None."""
        if not self.problems:
            return None
        first = self.problems[0]
        more = f" (and {len(self.problems) - 1} more problems)" if len(self.problems) > 1 else ""
        return SaafError(first.where, first.problem + more)


def _check_map_file(path: Path, cam, kind: str, problems: list[Problem]) -> None:
    """Existence, readability, size and channel count of an image, depth or instance file."""
    from PIL import Image, UnidentifiedImageError

    if not path.is_file():
        problems.append(Problem(str(path), f"{kind} file not found"))
        return
    try:
        with Image.open(path) as im:
            (w, h), mode = im.size, im.mode
            # Decoded in full: a truncated or garbled PNG has a sound header and fails only here.
            im.load()
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, Image.DecompressionBombError) as e:
        problems.append(Problem(str(path), f"unreadable {kind} ({e})"))
        return
    if (w, h) != (cam.width, cam.height):
        problems.append(
            Problem(str(path), f"{kind} size {w}x{h} does not match the intrinsics {cam.width}x{cam.height}")
        )
    if kind != "image" and mode not in _SINGLE_CHANNEL_MODES:
        problems.append(
            Problem(str(path), f"{kind} map must be a single-channel integer PNG, got mode {mode}")
        )


def distorted_views(scene: Scene) -> list[int]:
    """Indices of frames whose camera still has lens distortion (not yet served undistorted)."""
    return [f.index for f in scene.frames if f.camera.distorted]


def require_sound(scene: Scene) -> None:
    """The first structural problem of ``scene`` (``check_structure``: a missing, truncated or wrongly
    sized image, depth or instance file, a bad pose) as a SaafError. Called before a splat, so a broken
    depth map stops the fit at once rather than at the stage that reads it, after the splat's minutes."""
    error = CheckReport(len(scene.frames), check_structure(scene)).error()
    if error is not None:
        raise error


def require_readable(spec: SceneSpec) -> None:
    """A SaafError unless ``spec``'s scene reads as a run reads it (cameras undistortable included) and
    ``require_sound`` passes: what a command calls before it creates a run folder, so that a refused
    scene leaves no run.json or .work/ behind."""
    require_sound(spec.load())


def _check_options(neighbours: int, abs_tol: float, rel_tol: float, max_pixels: int | None) -> None:
    """A SaafError naming the ``saaf scene check`` option: a negative neighbour count skipped the
    reprojection test and reported a valid scene."""
    for option, v, lo, integer in (
        ("--neighbours", neighbours, 1, True),
        ("--tolerance", abs_tol, 0, False),
        ("--rel-tolerance", rel_tol, 0, False),
        ("max_pixels", max_pixels, 1, True),
    ):
        if v is None and option == "max_pixels":
            continue
        bad = isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v < lo
        if bad or (integer and v != int(v)):
            kind = "a whole number" if integer else "a finite number"
            raise SaafError(option, f"must be {kind} >= {lo}, got {v!r}")


def require_pinhole(scene: Scene, purpose: str) -> None:
    """A SaafError when a frame still has lens distortion: saaf renders and reprojects pinhole cameras,
    and fitting distorted images to them would silently misplace every Gaussian near the image border. A
    run's scene (``SceneSpec.load``) never has one; a scene read with ``load_scene`` may."""
    bad = distorted_views(scene)
    if bad:
        f = scene.frames[bad[0]]
        k = " ".join(f"{v:g}" for v in f.camera.dist)
        raise SaafError(
            scene.extra.get("cameras_file", scene.root),
            f"{len(bad)} of {len(scene.frames)} views have lens distortion (view {f.index}: {f.camera.model} "
            f"{k}); {purpose} needs pinhole cameras: read the scene with SceneSpec(...).load() or pass it "
            "through saaf.scene.load.undistort_scene, which undistort its views once",
        )


def check_structure(scene: Scene) -> list[Problem]:
    """Every structural problem of ``scene`` (an empty list when it is valid)."""
    problems: list[Problem] = []
    cameras_file = str(scene.extra.get("cameras_file", scene.root))
    if not scene.frames:
        problems.append(Problem(cameras_file, "the scene has no frames"))
    for f in scene.frames:
        cam = f.camera
        what = f"frame {f.index} ({f.name})"
        if cam.width <= 0 or cam.height <= 0:
            problems.append(Problem(cameras_file, f"{what}: zero-size image ({cam.width}x{cam.height})"))
        elif not (np.all(np.isfinite(cam.K)) and cam.fx > 0 and cam.fy > 0):
            problems.append(
                Problem(
                    cameras_file,
                    f"{what}: intrinsics must be finite and positive (fx={cam.fx}, fy={cam.fy}, "
                    f"size {cam.width}x{cam.height})",
                )
            )
        if not is_rotation(cam.w2c[:3, :3]) or not np.all(np.isfinite(cam.w2c)):
            problems.append(Problem(cameras_file, f"{what}: pose is not a finite rotation and translation"))
        if cam.distorted and np.all(np.isfinite(cam.K)) and cam.fx > 0 and cam.fy > 0:
            try:
                pinhole(cam, cameras_file)
            except SaafError as e:
                problems.append(Problem(cameras_file, f"{what}: {e.problem}"))
        _check_map_file(Path(f.image_path), cam, "image", problems)
        if f.depth_path is not None:
            _check_map_file(Path(f.depth_path), cam, "depth", problems)
        if f.instance_path is not None:
            _check_map_file(Path(f.instance_path), cam, "instance", problems)
    known = {i.id for i in scene.instances}
    if known:
        for q in scene.queries:
            unknown = sorted(set(q.ids) - known)
            if unknown:
                problems.append(
                    Problem(
                        str(scene.root / "queries.json"),
                        f"query {q.text!r} names unknown instance ids {unknown}",
                    )
                )
    return problems


def neighbour_pairs(scene: Scene, frames: list[int], neighbours: int) -> list[tuple[int, int]]:
    """(a, b) for each frame a and its ``neighbours`` nearest other frames by camera centre."""
    if len(frames) < 2 or neighbours <= 0:
        return []
    centres = np.stack([scene.frames[i].camera.center for i in frames])
    d = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    order = np.argsort(d, axis=1, kind="stable")[:, : min(neighbours, len(frames) - 1)]
    return [(frames[i], frames[j]) for i in range(len(frames)) for j in order[i]]


def reproject_pair(
    scene: Scene,
    a: int,
    b: int,
    maps: dict | None = None,
    object_ids: np.ndarray | None = None,
    abs_tol: float = 0.02,
    rel_tol: float = 0.01,
    max_pixels: int | None = None,
) -> PairConsistency:
    """Reproject view a's object pixels into view b (see the module docstring).

    maps:       optional ``index -> (depth [H,W] metres, instance [H,W] int32)`` loader (a callable).
    object_ids: instance ids that count as objects; default every id but ``scene.background_id``.
    abs_tol, rel_tol: depth test ``|z_a->b - depth_b| <= max(abs_tol, rel_tol * z)`` (metres).
    max_pixels: evenly subsample a's object pixels to at most this many.
    """
    load = maps or (lambda i: (scene.load_depth(i), scene.load_instance(i)))
    depth_a, inst_a = load(a)
    depth_b, inst_b = load(b)
    is_obj = np.isin(inst_a, object_ids) if object_ids is not None else inst_a != scene.background_id
    ys, xs = np.nonzero(is_obj & (depth_a > 0))
    if max_pixels is not None and len(ys) > max_pixels:
        keep = np.linspace(0, len(ys) - 1, max_pixels).astype(np.int64)
        ys, xs = ys[keep], xs[keep]
    cam_a, cam_b = scene.frames[a].camera, scene.frames[b].camera
    z_a = depth_a[ys, xs].astype(np.float64)
    p_cam = np.stack(
        [(xs + 0.5 - cam_a.cx) / cam_a.fx * z_a, (ys + 0.5 - cam_a.cy) / cam_a.fy * z_a, z_a], -1
    )
    c2w = cam_a.c2w
    uv, z = cam_b.project(p_cam @ c2w[:3, :3].T + c2w[:3, 3])
    with np.errstate(invalid="ignore"):
        u = np.floor(uv[:, 0])
        v = np.floor(uv[:, 1])
        inside = (z > 0) & (u >= 0) & (u < cam_b.width) & (v >= 0) & (v < cam_b.height)
    u, v, z = u[inside].astype(np.int64), v[inside].astype(np.int64), z[inside]
    tol = np.maximum(abs_tol, rel_tol * z)
    d_b = depth_b[v, u]
    visible = (d_b > 0) & (np.abs(z - d_b) <= tol)
    # The 3x3 minimum keeps sub-pixel misses at silhouettes (the point's own surface is a pixel away)
    # from counting as violations; unknown depth (0) never proves free space.
    nearest = minimum_filter(np.where(depth_b > 0, depth_b, np.inf), size=3, mode="nearest")[v, u]
    violation = ~visible & (z + tol < nearest)
    same = inst_b[v, u][visible] == inst_a[ys[inside], xs[inside]][visible]
    n_viol = int(violation.sum())
    return PairConsistency(a, b, int(visible.sum()) + n_viol, int(same.sum()), n_viol)


def check_scene(
    scene: Scene,
    neighbours: int = 2,
    abs_tol: float = 0.02,
    rel_tol: float = 0.01,
    max_pixels: int | None = 200_000,
    progress: bool = False,
) -> CheckReport:
    """Validate ``scene``: structural problems first; then, when every file is sound and frames carry
    depth and instance maps, reprojection consistency between each view and its ``neighbours`` nearest.

    Object pixels are those whose id is an instance of kind "object" in scene.json (every non-background
    id when the scene has no scene.json). Views with lens distortion are checked undistorted, as every
    stage of a run sees them, and ``notes`` says so.
    """
    _check_options(neighbours, abs_tol, rel_tol, max_pixels)
    report = CheckReport(frames=len(scene.frames), problems=check_structure(scene))
    if not report.ok:
        return report
    note = undistort_plan(scene)
    if note is not None:
        report.notes.append(note)
        scene = undistort_scene(dataclasses.replace(scene, frames=list(scene.frames)))
    usable = [f.index for f in scene.frames if f.depth_path is not None and f.instance_path is not None]
    if len(usable) < 2:
        return report

    object_ids = np.array([i.id for i in scene.objects]) if scene.instances else None
    seen_ids: set[int] = set()

    @lru_cache(maxsize=4 * (neighbours + 1))
    def maps(i: int) -> tuple[np.ndarray, np.ndarray]:
        depth, inst = scene.load_depth(i), scene.load_instance(i)
        seen_ids.update(np.unique(inst).tolist())
        return depth, inst

    pairs = neighbour_pairs(scene, usable, neighbours)
    for a, b in tqdm(pairs, desc="reprojection", unit="pair", disable=not progress):
        report.pairs.append(reproject_pair(scene, a, b, maps, object_ids, abs_tol, rel_tol, max_pixels))
    if scene.instances:
        unknown = sorted(seen_ids - {i.id for i in scene.instances} - {scene.background_id})
        if unknown:
            report.warnings.append(f"instance maps hold ids that scene.json does not list: {unknown[:10]}")
    return report
