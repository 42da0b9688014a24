"""Lens distortion: a synthetic capture ray-cast through a distorting lens, written as COLMAP text, is
served undistorted, and its masks line up with the exact pinhole rendering of the camera saaf chose.

The distorted views are exact: each pixel's ray is found by inverting the lens model in numpy (written
from COLMAP's camera models, independently of OpenCV), then ray-cast against two boxes and a sphere on
a floor tiled in squares of two ids (so that boundaries run through every part of the image, its corners
included, where the lens moves pixels most). The ground truth for the undistorted view is the same scene
ray-cast through the pinhole camera saaf serves, so the only error left is saaf's own resampling.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.ndimage import distance_transform_edt, maximum_filter, minimum_filter

from saaf.errors import SaafError
from saaf.io import write_png
from saaf.scene.camera import Camera, look_at_gl
from saaf.scene.formats.colmap import ColmapCamera, ColmapModel, model_from_cameras, write_model
from saaf.scene.load import SceneSpec, load_scene

W, H, F = 320, 240, 260.0
FLOOR, BACKGROUND, TILE = 10, 0, 0.2  # the floor's squares are ids 10 and 11
BOXES = [((-0.35, -0.25, 0.0), (-0.05, 0.05, 0.3), 1), ((0.05, 0.1, 0.0), (0.3, 0.35, 0.2), 2)]
SPHERE = ((0.25, -0.25, 0.12), 0.12, 3)
PALETTE = np.zeros((16, 3), np.uint8)
PALETTE[[BACKGROUND, 1, 2, 3, FLOOR, FLOOR + 1]] = [
    [20, 20, 20], [220, 40, 40], [40, 200, 60], [50, 60, 230], [200, 200, 190], [120, 110, 100]
]  # fmt: skip
LENSES = {
    "OPENCV": [-0.2, 0.05, 0.002, -0.0015],
    "SIMPLE_RADIAL": [-0.15],
    "OPENCV_FISHEYE": [0.08, -0.02, 0.01, -0.002],
}


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("SAAF_CACHE", str(tmp_path / "cache"))


def ideal_rays(model: str, coeffs: list[float], u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Normalised pinhole coordinates [..., 2] of the pixel positions (u, v) (corner origin) seen through
    a lens of ``model`` with fx = fy = F and the principal point at the image centre: the lens model
    inverted by fixed-point / Newton iteration, checked by distorting the result again."""
    xd, yd = (u - W / 2) / F, (v - H / 2) / F
    if model == "OPENCV_FISHEYE":
        k = coeffs
        theta_d = np.hypot(xd, yd)
        theta = theta_d.copy()
        for _ in range(50):
            t2 = theta * theta
            f = theta * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3])))) - theta_d
            df = 1 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + 9 * t2 * k[3])))
            theta = theta - f / df
        scale = np.where(theta_d > 0, np.tan(theta) / np.maximum(theta_d, 1e-12), 1.0)
        x, y = xd * scale, yd * scale
    else:
        k1, k2, p1, p2 = (list(coeffs) + [0.0] * 4)[:4]
        x, y = xd.copy(), yd.copy()
        for _ in range(200):
            r2 = x * x + y * y
            radial = 1 + k1 * r2 + k2 * r2 * r2
            dx, dy = 2 * p1 * x * y + p2 * (r2 + 2 * x * x), p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            x, y = (xd - dx) / radial, (yd - dy) / radial
    back = distort(model, coeffs, x, y)
    assert np.abs(back[0] - xd).max() < 1e-9 and np.abs(back[1] - yd).max() < 1e-9  # the inverse is exact
    return np.stack([x, y], -1)


def distort(model: str, coeffs: list[float], x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """COLMAP's forward lens models on normalised coordinates."""
    if model == "OPENCV_FISHEYE":
        r = np.hypot(x, y)
        theta = np.arctan(r)
        t2 = theta * theta
        k = coeffs
        theta_d = theta * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))
        s = np.where(r > 0, theta_d / np.maximum(r, 1e-12), 1.0)
        return x * s, y * s
    k1, k2, p1, p2 = (list(coeffs) + [0.0] * 4)[:4]
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2
    return (
        x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
        y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y,
    )


def raycast(c2w: np.ndarray, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """z-depth and instance id along camera rays [..., 2] (normalised coordinates, OpenCV axes)."""
    d_cam = np.concatenate([rays, np.ones(rays.shape[:-1] + (1,))], -1)
    d, o = d_cam @ c2w[:3, :3].T, c2w[:3, 3]  # t along d is the z-depth, since d_cam.z = 1
    best = np.full(rays.shape[:-1], np.inf)
    ids = np.full(rays.shape[:-1], BACKGROUND, np.int32)

    def take(t: np.ndarray, iid: int) -> None:
        hit = np.isfinite(t) & (t > 0) & (t < best)
        best[hit], ids[hit] = t[hit], iid

    with np.errstate(divide="ignore", invalid="ignore"):
        t_floor = np.where(d[..., 2] < 0, -o[2] / d[..., 2], np.inf)
        xy = o[:2] + np.where(np.isfinite(t_floor), t_floor, 0.0)[..., None] * d[..., :2]
        # A floor of 2 x 2 m: tiles far away would be a pixel wide, which no resampling keeps.
        take(np.where(np.abs(xy).max(-1) < 1.0, t_floor, np.inf), FLOOR)
        on_floor = ids == FLOOR
        tiles = (np.floor(xy[..., 0] / TILE) + np.floor(xy[..., 1] / TILE)).astype(np.int64) % 2
        ids[on_floor] += tiles[on_floor]
        for lo, hi, iid in BOXES:
            t1, t2 = (np.asarray(lo) - o) / d, (np.asarray(hi) - o) / d
            tmin, tmax = np.minimum(t1, t2).max(-1), np.maximum(t1, t2).min(-1)
            take(np.where(tmax >= np.maximum(tmin, 0), tmin, np.inf), iid)
        c, r, iid = SPHERE
        oc = o - np.asarray(c)
        a, b, cc = (d * d).sum(-1), 2 * (d @ oc), oc @ oc - r * r
        disc = b * b - 4 * a * cc
        take(np.where(disc >= 0, (-b - np.sqrt(disc)) / (2 * a), np.inf), iid)
    return np.where(np.isfinite(best), best, 0.0), ids


def pinhole_render(cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    u, v = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    return raycast(cam.c2w, np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy], -1))


def poses(n: int = 6) -> list[np.ndarray]:
    return [
        look_at_gl([1.25 * math.cos(a), 1.25 * math.sin(a), 0.85])
        for a in np.linspace(0, 2 * np.pi, n, False)
    ]


def colmap_params(model: str, coeffs: list[float]) -> list[float]:
    if model == "SIMPLE_RADIAL":
        return [F, W / 2, H / 2, *coeffs]
    return [F, F, W / 2, H / 2, *coeffs]


def write_distorted_capture(
    root: Path, model: str, views: int = 6, coeffs: list[float] | None = None
) -> Path:
    """A COLMAP text scene of ``views`` views ray-cast through the lens ``model`` (coefficients from
    LENSES unless given)."""
    coeffs = LENSES[model] if coeffs is None else coeffs
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    rays = ideal_rays(model, coeffs, u, v)
    for sub in ("images", "depth", "instance"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    named = []
    K = Camera.intrinsics(F, F, W / 2, H / 2)
    for k, c2w_gl in enumerate(poses(views)):
        cam = Camera.from_c2w_gl(c2w_gl, K, W, H)
        depth, ids = raycast(cam.c2w, rays)
        name = f"frame_{k:03d}.png"
        write_png(root / "images" / name, PALETTE[ids])
        write_png(root / "depth" / name, np.round(depth * 1000).astype(np.uint16))
        write_png(root / "instance" / name, ids.astype(np.uint8))
        named.append((name, cam))
    model_pin = model_from_cameras(named)
    cam = ColmapCamera(1, model, W, H, np.array(colmap_params(model, coeffs)))
    for im in model_pin.images.values():
        im.camera_id = 1
    write_model(ColmapModel({1: cam}, model_pin.images), root / "sparse" / "0")
    return root


def off_by(got: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """For every pixel whose id is wrong, its distance in pixels to the nearest pixel that truly has it."""
    out = np.zeros(got.shape)
    for k in np.unique(got):
        wrong = (got == k) & (got != truth)
        out[wrong] = distance_transform_edt(truth != k)[wrong]
    return out[got != truth]


def iou(got: np.ndarray, truth: np.ndarray, ids=(1, 2, 3)) -> float:
    """The worst IoU of the objects' masks."""
    return min(float(((got == i) & (truth == i)).sum() / ((got == i) | (truth == i)).sum()) for i in ids)


def ideal_nearest(raw_ids: np.ndarray, model: str, view: Camera) -> np.ndarray:
    """What a perfect nearest-pixel undistortion into ``view`` gives: each pixel takes the source pixel
    its ray passes through (the lens model in numpy, not OpenCV)."""
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    xd, yd = distort(model, LENSES[model], (u - view.cx) / view.fx, (v - view.cy) / view.fy)
    ix = np.clip(np.floor(xd * F + W / 2).astype(int), 0, W - 1)
    iy = np.clip(np.floor(yd * F + H / 2).astype(int), 0, H - 1)
    return raw_ids[iy, ix]


@pytest.mark.parametrize("model", sorted(LENSES))
def test_distorted_capture_is_served_undistorted_and_masks_line_up(tmp_path, model):
    root = write_distorted_capture(tmp_path / "scene", model)
    raw = load_scene(root)
    assert all(f.camera.distorted and f.camera.model == model and f.lens is None for f in raw.frames)
    scene = SceneSpec(root).load()  # what every stage of a run reads
    cam = scene.frames[0].camera
    assert not cam.distorted and scene.frames[0].lens is not None
    assert (cam.width, cam.height) == (W, H)
    # alpha = 0: every pixel of the pinhole view sees through the lens into the distorted image.
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    xd, yd = distort(model, LENSES[model], (u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy)
    ud, vd = xd * F + W / 2, yd * F + H / 2
    assert ud.min() > -0.5 and ud.max() < W + 0.5 and vd.min() > -0.5 and vd.max() < H + 0.5
    assert min(ud.min(), vd.min(), W - ud.max(), H - vd.max()) < 2  # and no more of it is cropped away
    np.testing.assert_allclose(cam.w2c, raw.frames[0].camera.w2c)
    source_ids = {BACKGROUND, FLOOR, FLOOR + 1, 1, 2, 3}
    for i, f in enumerate(scene.frames):
        depth_true, ids_true = pinhole_render(f.camera)
        ids, raw_ids = scene.load_instance(i), raw.load_instance(i)
        assert set(np.unique(ids).tolist()) <= source_ids  # nearest: ids never blend into new ones
        # Exactly the source pixel each ray passes through (float32 maps may round a tie the other way).
        assert (ids == ideal_nearest(raw_ids, model, f.camera)).mean() > 0.999
        # Against the exact rendering: a wrong id is one pixel off (diagonals included) at a boundary; the
        # few others lie at the image border, where the lens squeezes more than one pixel into one.
        off = off_by(ids, ids_true)
        assert (ids != ids_true).mean() < 0.02 and (off <= 1.5).mean() > 0.99 and off.max() <= 2.5, i
        assert iou(ids, ids_true) > 0.89, f"view {i}: IoU {iou(ids, ids_true):.3f}"  # 30-60 px objects
        # The distorted map taken for a pinhole view is many pixels off: what the checks above rule out.
        raw_ids_true = pinhole_render(raw.frames[i].camera)[1]
        raw_off = off_by(raw_ids, raw_ids_true)
        assert (
            (raw_ids != raw_ids_true).mean() > 0.05 and (raw_off <= 1.5).mean() < 0.6 and raw_off.max() > 10
        )
        depth = scene.load_depth(i)
        inner = (maximum_filter(ids_true, 5) == minimum_filter(ids_true, 5)) & (depth_true > 0)  # 2 px in
        rel = np.abs(depth[inner] - depth_true[inner]) / depth_true[inner]
        assert np.median(rel) < 0.005 and rel.max() < 0.05
        colour_ok = (scene.load_image_u8(i) == PALETTE[ids_true]).all(-1)
        assert colour_ok[inner].mean() > 0.99


def test_undistorted_frames_are_cached_once_and_reused(tmp_path, monkeypatch):
    import saaf.scene.undistort as und

    root = write_distorted_capture(tmp_path / "scene", "OPENCV", views=2)
    scene = SceneSpec(root).load()
    first = [scene.load_image(0), scene.load_depth(0), scene.load_instance(0)]
    cached = sorted(p for p in und.cache_folder().rglob("*") if p.is_file())
    assert len(cached) == 3 and all(p.suffix == ".png" for p in cached)

    def no_remap(*a, **k):
        raise AssertionError("remapped again: the cache was not used")

    monkeypatch.setattr(und, "remap", no_remap)
    again = SceneSpec(root).load()
    for a, b in zip(first, [again.load_image(0), again.load_depth(0), again.load_instance(0)], strict=True):
        assert np.array_equal(a, b)
    # A changed file is undistorted anew (keyed by content), never served from the old entry.
    monkeypatch.undo()
    monkeypatch.setenv("SAAF_CACHE", str(tmp_path / "cache"))
    ids = np.asarray(load_scene(root).load_instance(0))
    ids[:10, :10] = 3
    write_png(root / "instance" / "frame_000.png", ids.astype(np.uint8))
    assert (SceneSpec(root).load().load_instance(0) == 3).sum() > (first[2] == 3).sum()


def test_scene_check_says_what_it_will_do_and_checks_undistorted_views(tmp_path, capsys):
    from saaf.scene.check import check_scene

    root = write_distorted_capture(tmp_path / "scene", "OPENCV")
    report = check_scene(load_scene(root), neighbours=2)
    assert report.ok and report.warnings == []
    assert report.notes == [
        f"6 cameras OPENCV: will be undistorted once into {tmp_path / 'cache' / 'undistorted'} (pinhole "
        "cameras of the same size, every pixel valid; images bilinear, depth and instance maps nearest)"
    ]
    # Checked as the stages see them: undistorted views agree with each other as well as views taken
    # through a pinhole do; taken for pinhole views, the distorted ones agree much less.
    pin = write_distorted_capture(tmp_path / "pinhole", "OPENCV", coeffs=[0.0, 0.0, 0.0, 0.0])
    baseline = check_scene(load_scene(pin), neighbours=2)
    assert baseline.notes == [] and baseline.consistency > 0.95
    assert report.consistency > baseline.consistency - 0.01 and report.checked_pixels > 100_000
    raw = load_scene(root)
    raw.frames = [
        dataclasses.replace(f, camera=dataclasses.replace(f.camera, dist=np.zeros(4))) for f in raw.frames
    ]
    assert check_scene(raw, neighbours=2).consistency < baseline.consistency - 0.05

    code, out, _ = run_cli(["scene", "check", str(root)], capsys)
    assert code == 0 and "note: 6 cameras OPENCV: will be undistorted once into" in out


def test_absurd_coefficients_are_a_structural_problem(tmp_path):
    from saaf.scene.check import check_scene

    root = write_distorted_capture(tmp_path / "scene", "OPENCV", views=2)
    cams = root / "sparse" / "0" / "cameras.txt"
    cams.write_text(cams.read_text().replace(" -0.2 0.05 ", " -9.0 0.05 "))
    report = check_scene(load_scene(root))
    assert not report.ok and "cannot be undistorted" in str(report.problems[0])
    with pytest.raises(SaafError, match="cannot be undistorted"):
        SceneSpec(root).load()


def test_writers_keep_the_lens_of_an_undistorted_scene(tmp_path):
    from saaf.scene.load import write_colmap, write_transforms

    root = write_distorted_capture(tmp_path / "scene", "OPENCV_FISHEYE", views=2)
    scene = SceneSpec(root).load()
    write_colmap(scene, tmp_path / "copy")
    assert (
        "OPENCV_FISHEYE 320 240 260.0 260.0 160.0 120.0 0.08 -0.02 0.01 -0.002"
        in (tmp_path / "copy" / "cameras.txt").read_text()
    )
    back = load_scene(write_transforms(scene, root / "transforms.json"))
    assert back.frames[0].camera.model == "OPENCV_FISHEYE"
    np.testing.assert_allclose(back.frames[0].camera.dist, LENSES["OPENCV_FISHEYE"])


def run_cli(args: list[str], capsys) -> tuple[int, str, str]:
    """``saaf ARGS`` in this process: (exit code, stdout, stderr)."""
    import sys

    from saaf.app.cli import main

    capsys.readouterr()
    old = sys.argv
    sys.argv = ["saaf", *args]
    try:
        main()
        code = 0
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    finally:
        sys.argv = old
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize("case", ["unsupported-model", "truncated-depth"])
def test_a_refused_scene_leaves_no_run_behind(tmp_path, capsys, case):
    root = write_distorted_capture(tmp_path / "scene", "OPENCV", views=2)
    if case == "unsupported-model":
        cams = root / "sparse" / "0" / "cameras.txt"
        cams.write_text(cams.read_text().replace(" OPENCV ", " THIN_PRISM_FISHEYE "))
        needle = "THIN_PRISM_FISHEYE"
    else:
        depth = root / "depth" / "frame_001.png"
        depth.write_bytes(depth.read_bytes()[:60])
        needle = "frame_001.png"
    out = tmp_path / "run"
    code, _, err = run_cli(["splat", str(root), "--out", str(out), "--steps", "2"], capsys)
    assert code == 2 and needle in err and "Traceback" not in err
    assert not out.exists()
