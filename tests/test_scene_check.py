"""check_scene: structure, and reprojection consistency on a scene ray-cast analytically in the test."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from saaf.io import write_png
from saaf.scene.camera import Camera, look_at_gl
from saaf.scene.check import check_scene, neighbour_pairs, reproject_pair
from saaf.scene.load import load_scene, write_transforms
from saaf.scene.scene import Frame, Scene

W, H, F = 120, 90, 105.0
FLOOR = 10
BOXES = [((-0.35, -0.25, 0.0), (-0.05, 0.05, 0.3), 1), ((0.05, 0.1, 0.0), (0.3, 0.35, 0.2), 2)]
SPHERE = ((0.25, -0.25, 0.12), 0.12, 3)


def raycast(cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Exact z-depth [H, W] metres and instance ids [H, W] of a floor, two boxes and a sphere."""
    u, v = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    d_cam = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], -1)
    c2w = cam.c2w
    d = d_cam @ c2w[:3, :3].T  # ray parameter t along d is the z-depth, since d_cam.z = 1
    o = c2w[:3, 3]
    best = np.full(u.shape, np.inf)
    ids = np.zeros(u.shape, np.int32)

    def take(t: np.ndarray, iid: int) -> None:
        hit = np.isfinite(t) & (t > 0) & (t < best)
        best[hit] = t[hit]
        ids[hit] = iid

    with np.errstate(divide="ignore", invalid="ignore"):
        take(np.where(d[..., 2] < 0, -o[2] / d[..., 2], np.inf), FLOOR)
        for lo, hi, iid in BOXES:
            t1, t2 = (np.asarray(lo) - o) / d, (np.asarray(hi) - o) / d
            tmin, tmax = np.minimum(t1, t2).max(-1), np.maximum(t1, t2).min(-1)
            take(np.where(tmax >= np.maximum(tmin, 0), tmin, np.inf), iid)
        c, r, iid = SPHERE
        oc = o - np.asarray(c)
        a, b, cc = (d * d).sum(-1), 2 * (d @ oc), oc @ oc - r * r
        disc = b * b - 4 * a * cc
        take(np.where(disc >= 0, (-b - np.sqrt(disc)) / (2 * a), np.inf), iid)
    depth = np.where(np.isfinite(best), best, 0.0)
    return depth, ids


def render_scene(root: Path, views: int = 8, with_gt: bool = True) -> Path:
    """Write a scene folder of ``views`` ring views with exact depth (mm) and instance maps."""
    K = Camera.intrinsics(F, F, W / 2, H / 2)
    frames = []
    for k in range(views):
        ang = 2 * math.pi * k / views
        cam = Camera.from_c2w_gl(look_at_gl([1.3 * math.cos(ang), 1.3 * math.sin(ang), 0.9]), K, W, H)
        depth, ids = raycast(cam)
        paths = [root / sub / f"frame_{k:03d}.png" for sub in ("images", "depth", "instance")]
        write_png(paths[0], (ids[..., None] * np.array([20, 50, 90]) % 256).astype(np.uint8))
        write_png(paths[1], np.round(depth * 1000).astype(np.uint16))
        write_png(paths[2], ids.astype(np.uint16))
        frames.append(Frame(k, paths[0].stem, paths[0], cam, depth_path=paths[1], instance_path=paths[2]))
    write_transforms(Scene(root=root, frames=frames, source_format="transforms"), root)
    if with_gt:
        insts = [{"id": i, "label": f"box {i}"} for i in (1, 2)] + [{"id": 3, "label": "ball"}]
        insts.append({"id": FLOOR, "label": "floor", "kind": "background"})
        (root / "scene.json").write_text(json.dumps({"background_id": 0, "instances": insts}))
    return root


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> Path:
    return render_scene(tmp_path_factory.mktemp("check") / "scene")


def test_consistent_scene_reprojects_onto_the_same_ids(rendered):
    scene = load_scene(rendered)
    assert scene.has_depth and scene.has_instances
    report = check_scene(scene)
    assert report.ok and not report.warnings
    assert len(report.pairs) == 16 and {(p.a, p.b) for p in report.pairs} >= {(0, 1), (0, 7), (3, 2), (3, 4)}
    assert report.checked_pixels > 10_000
    assert report.consistency >= 0.97
    assert min(p.fraction for p in report.pairs) >= 0.95
    # A view reprojected onto itself is exact: every object pixel is checked and keeps its id.
    self_pair = reproject_pair(scene, 2, 2, object_ids=np.array([1, 2, 3]))
    n_obj = int(np.isin(scene.load_instance(2), [1, 2, 3]).sum())
    assert self_pair.checked == n_obj and self_pair.same == n_obj


def test_background_kind_is_not_counted(rendered, tmp_path):
    with_gt = check_scene(load_scene(rendered))
    no_gt = render_scene(tmp_path / "nogt", with_gt=False)
    without = check_scene(load_scene(no_gt))
    # Without scene.json the floor counts as an object: many more pixels are checked.
    assert without.checked_pixels > 2 * with_gt.checked_pixels


def test_wrong_pose_and_swapped_ids_are_caught(rendered, tmp_path):
    bad = tmp_path / "bad"
    render_scene(bad)
    meta = json.loads((bad / "transforms.json").read_text())
    c2w = np.asarray(meta["frames"][3]["transform_matrix"])
    a = math.radians(4.0)
    Rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    c2w[:3, :3] = Rz @ c2w[:3, :3]
    meta["frames"][3]["transform_matrix"] = c2w.tolist()
    (bad / "transforms.json").write_text(json.dumps(meta))
    ids = np.asarray(load_scene(bad).load_instance(6))
    swapped = np.where(ids == 1, 2, np.where(ids == 2, 1, ids)).astype(np.uint16)
    write_png(bad / "instance" / "frame_006.png", swapped)

    good = check_scene(load_scene(rendered))
    report = check_scene(load_scene(bad))
    assert report.ok and report.consistency < good.consistency - 0.05
    frac = {(p.a, p.b): p.fraction for p in report.pairs}
    involved = [f for (a, b), f in frac.items() if {3, 6} & {a, b}]
    clean = [f for (a, b), f in frac.items() if not {3, 6} & {a, b}]
    assert max(involved) < 0.9 and min(clean) >= 0.95
    # The wrong pose shows up as points in front of the other view's surface, not only as occlusion.
    assert good.violations == 0
    assert all(p.violations > 50 for p in report.pairs if 3 in (p.a, p.b))
    assert all(p.violations == 0 for p in report.pairs if 3 not in (p.a, p.b))

    from typer.testing import CliRunner

    from saaf.app.cli import app

    runner = CliRunner()
    ok = runner.invoke(app, ["scene", "check", str(rendered)])
    assert ok.exit_code == 0, ok.output
    assert f"reprojection: {100 * good.consistency:.2f} %" in ok.output
    low = runner.invoke(app, ["scene", "check", str(bad), "--pairs"], terminal_width=200)
    assert low.exit_code == 1 and "below --min-consistency 90.00 %" in low.output
    assert runner.invoke(app, ["scene", "check", str(bad), "--min-consistency", "0.5"]).exit_code == 0


def test_neighbours_are_nearest_camera_centres(rendered):
    scene = load_scene(rendered)
    pairs = neighbour_pairs(scene, list(range(8)), 2)
    assert [b for a, b in pairs if a == 0] in ([1, 7], [7, 1])
    assert len(neighbour_pairs(scene, [0], 2)) == 0


def test_scene_without_depth_is_valid_but_unchecked(rendered, tmp_path):
    scene = load_scene(rendered)
    for f in scene.frames:
        f.depth_path = None
    report = check_scene(scene)
    assert report.ok and report.consistency is None and report.pairs == []
    scene.frames[1].instance_path = tmp_path / "nope.png"
    report = check_scene(scene)
    assert not report.ok and report.problems[0].where.endswith("nope.png")
    assert "instance file not found" in report.problems[0].problem


def test_small_scene_reprojects_consistently(small_scene):
    """The issue's check on the shared synthetic scene (pybullet render): >= 95 % of object pixels."""
    scene = load_scene(small_scene)
    report = check_scene(scene)
    assert report.ok and len(report.pairs) == 2 * len(scene.frames)
    assert report.checked_pixels > 50_000
    assert report.consistency >= 0.95
    assert report.violations <= 0.01 * report.checked_pixels
