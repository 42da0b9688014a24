"""Offline tracker: proposals, reprojection, the tracking loop, artifacts and metrics.

Most tests use a tiny ray-cast scene built here (floor, wall, spheres, a box; exact depth and instance
maps) so that they are fast and do not depend on the synthetic-scene renderer; one test runs the full
check of the issue on the shared ``small_scene``.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from saaf.errors import SaafError
from saaf.io import write_json, write_png
from saaf.scene.camera import GL_TO_CV, Camera, look_at_gl
from saaf.scene.formats.transforms import write_transforms
from saaf.scene.load import SceneSpec
from saaf.scene.scene import Frame, Instance, Scene

# (id, kind, centre, radius, rgb, checkered) for spheres; boxes as (id, min, max, rgb).
SPHERES = [
    (3, (0.10, 0.02, 0.05), 0.05, (0.85, 0.1, 0.1), False),
    (4, (-0.13, 0.06, 0.045), 0.045, (0.2, 0.75, 0.2), False),
    (6, (-0.04, -0.13, 0.06), 0.06, (0.95, 0.95, 0.95), True),
]
BOXES = [(5, (0.02, -0.20, 0.0), (0.10, -0.13, 0.12), (0.15, 0.25, 0.85))]
FLOOR_ID, WALL_ID, WALL_Y = 1, 2, 0.35


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """[4, 4] camera-to-world in OpenCV axes looking from ``eye`` at ``target`` with world z up."""
    return look_at_gl(eye, target) @ GL_TO_CV


def render_toy(cam: Camera, spheres: list = SPHERES) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray-cast the toy scene: rgb [H,W,3] float32, z-depth [H,W] metres, instance ids [H,W] int32."""
    h, w = cam.height, cam.width
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    d_cam = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], -1).reshape(-1, 3)
    c2w = cam.c2w
    dirs = d_cam @ c2w[:3, :3].T
    o = c2w[:3, 3]
    n_px = dirs.shape[0]
    t_best = np.full(n_px, np.inf)
    ids = np.zeros(n_px, np.int32)
    normal = np.zeros((n_px, 3))
    with np.errstate(divide="ignore", invalid="ignore"):
        for pid, axis, k, sign in ((FLOOR_ID, 2, 0.0, 1.0), (WALL_ID, 1, WALL_Y, -1.0)):
            t = (k - o[axis]) / dirs[:, axis]
            hit = (t > 0) & (t < t_best)
            t_best[hit], ids[hit] = t[hit], pid
            normal[hit] = 0.0
            normal[hit, axis] = sign
        for sid, c, r, _, _ in spheres:
            oc = o - np.asarray(c)
            b = dirs @ oc
            a = np.sum(dirs * dirs, 1)
            disc = b * b - a * (oc @ oc - r * r)
            t = (-b - np.sqrt(np.maximum(disc, 0))) / a
            hit = (disc > 0) & (t > 0) & (t < t_best)
            t_best[hit], ids[hit] = t[hit], sid
            normal[hit] = (o + t[hit, None] * dirs[hit] - c) / r
        for bid, lo, hi, _ in BOXES:
            t0 = (np.asarray(lo) - o) / dirs
            t1 = (np.asarray(hi) - o) / dirs
            tn = np.max(np.minimum(t0, t1), 1)
            tf = np.min(np.maximum(t0, t1), 1)
            hit = (tn < tf) & (tn > 0) & (tn < t_best)
            t_best[hit], ids[hit] = tn[hit], bid
            ax = np.argmax(np.minimum(t0, t1)[hit], 1)
            nrm = np.zeros((hit.sum(), 3))
            nrm[np.arange(len(ax)), ax] = -np.sign(dirs[hit][np.arange(len(ax)), ax])
            normal[hit] = nrm
    p = o + np.where(np.isfinite(t_best), t_best, 0)[:, None] * dirs
    base = np.zeros((n_px, 3))
    base[ids == FLOOR_ID] = (0.55, 0.45, 0.3)
    stripes = (ids == FLOOR_ID) & (np.sin(p[:, 0] * 90) > 0.6)
    base[stripes] = (0.48, 0.38, 0.25)
    base[ids == WALL_ID] = (0.75, 0.75, 0.8)
    for sid, c, _, rgb, checkered in spheres:
        m = ids == sid
        base[m] = rgb
        if checkered:
            q = p[m] - c
            lon, lat = (
                np.arctan2(q[:, 1], q[:, 0]),
                np.arcsin(np.clip(q[:, 2] / np.linalg.norm(q, axis=1), -1, 1)),
            )
            dark = (np.floor(lon / 0.7) + np.floor(lat / 0.7)) % 2 == 0
            base[np.flatnonzero(m)[dark]] = (0.05, 0.05, 0.05)
    for bid, _, _, rgb in BOXES:
        base[ids == bid] = rgb
    light = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    shade = 0.45 + 0.55 * np.clip(normal @ light, 0, 1)
    rgb = np.clip(base * shade[:, None], 0, 1).astype(np.float32).reshape(h, w, 3)
    z = np.where(np.isfinite(t_best), t_best, 0.0).reshape(h, w)  # z-depth: d_cam has z = 1
    return rgb, z.astype(np.float32), ids.reshape(h, w)


def make_toy_scene(
    root: Path,
    views: int = 12,
    size: tuple[int, int] = (96, 72),
    depth: bool = True,
    spheres: list = SPHERES,
    background_zero: bool = False,
) -> Scene:
    """Write the toy scene's images (and depth / instance maps) under ``root`` and return its Scene.

    ``background_zero``: floor and wall are written as id 0 with no instance entry, as scenes from other
    tools are (the tracker never reads them either way).
    """
    w, h = size
    f = 0.9 * w
    K = Camera.intrinsics(f, f, w / 2, h / 2)
    frames = []
    for i, a in enumerate(np.linspace(-1.2, 1.2, views)):
        eye = np.array([0.55 * np.sin(a), -0.55 * np.cos(a), 0.32])
        cam = Camera(K=K, w2c=np.linalg.inv(_look_at(eye, np.array([0.0, -0.03, 0.04]))), width=w, height=h)
        rgb, z, ids = render_toy(cam, spheres)
        if background_zero:
            ids[(ids == FLOOR_ID) | (ids == WALL_ID)] = 0
        name = f"frame_{i:03d}.png"
        write_png(root / "images" / name, (rgb * 255 + 0.5).astype(np.uint8))
        write_png(root / "instance" / name, ids.astype(np.uint16))
        if depth:
            write_png(root / "depth" / name, np.round(z * 1000).astype(np.uint16))
        frames.append(
            Frame(
                index=i,
                name=name,
                image_path=root / "images" / name,
                camera=cam,
                depth_path=root / "depth" / name if depth else None,
                instance_path=root / "instance" / name,
            )
        )
    instances = [Instance(FLOOR_ID, "floor", kind="background"), Instance(WALL_ID, "wall", kind="background")]
    if background_zero:
        instances = []
    instances += [Instance(s[0], f"sphere {s[0]}") for s in spheres] + [Instance(b[0], "box") for b in BOXES]
    return write_scene_folder(Scene(root=root, frames=frames, source_format="test", instances=instances))


def write_scene_folder(scene: Scene) -> Scene:
    """``scene`` written into its root as transforms.json and scene.json (background 0), so that the folder
    loads like any scene (the CLI reads it through saaf.scene.load)."""
    write_transforms(scene, scene.root)
    instances = [{"id": i.id, "label": i.label, "kind": i.kind} for i in scene.instances]
    write_json(scene.root / "scene.json", {"background_id": 0, "instances": instances})
    return scene


@pytest.fixture(scope="module")
def toy_scene(tmp_path_factory) -> Scene:
    return make_toy_scene(tmp_path_factory.mktemp("toy"))


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_proposals_cover_each_instance_and_do_not_overlap(toy_scene):
    from saaf.tracks.offline import OfflineSegmenter

    gt = toy_scene.load_instance(3)
    props = OfflineSegmenter().propose(
        toy_scene.load_image(3), toy_scene.load_depth(3), toy_scene.frames[3].camera
    )
    assert np.sum(props, axis=0).max() == 1
    for g in np.unique(gt):
        assert max(_iou(p, gt == g) for p in props) > 0.85, f"instance {g} has no matching proposal"
    assert len(props) <= len(np.unique(gt)) + 1


def test_reprojection_follows_geometry_and_respects_occlusion(toy_scene):
    from saaf.tracks.base import FrameData
    from saaf.tracks.offline import OfflinePropagator

    src, dst = toy_scene.load_instance(2), toy_scene.load_instance(3)
    out = OfflinePropagator(FrameData(toy_scene)).propagate(
        {2: {int(g): src == g for g in np.unique(src)}}, 3
    )
    for g in (3, 4, 5, 6):
        assert _iou(out[g], dst == g) > 0.85
    labelled = np.zeros(dst.shape, np.int32)
    for g, m in out.items():
        labelled[m] = g
    wrong = (labelled > 0) & (labelled != dst)
    assert wrong.sum() < 0.02 * (labelled > 0).sum()


def test_camera_order_is_a_chain_along_the_orbit(toy_scene):
    from saaf.tracks.base import FrameData
    from saaf.tracks.geometry import camera_order

    order = camera_order(FrameData(toy_scene), [5, 0, 1, 2, 3, 4, 6, 7])
    assert order[0] == 5 and sorted(order) == [0, 1, 2, 3, 4, 5, 6, 7]
    # Greedy nearest-neighbour: one walk to an end of the orbit, one jump back, then the other side.
    assert sum(abs(a - b) != 1 for a, b in zip(order, order[1:], strict=False)) == 1


def test_tracking_gives_one_track_per_instance(toy_scene):
    from saaf.tracks.config import TracksConfig
    from saaf.tracks.stage import track_scene

    ts, summary = track_scene(replace(toy_scene, test_every=0), TracksConfig(), progress=False)
    s = ts.metrics["summary"]
    assert s["object"]["exactly_one_track"] == s["object"]["eligible"] == 4
    assert s["object"]["mean_iou"] >= 0.85 and s["spurious_tracks"] <= 1
    assert s["object"]["id_switches"] == 0
    assert ts.ids == list(range(1, len(ts.tracks) + 1))
    for t in ts.tracks:
        assert t.best_frame == max(t.areas, key=t.areas.get) and t.top_frames[0] == t.best_frame
        assert len(t.top_frames) == min(5, t.num_frames)
        assert int(ts.mask(t.id, t.best_frame).sum()) == t.areas[t.best_frame]


def test_run_track_writes_artifacts_and_skips_when_unchanged(toy_scene, tmp_path):
    from saaf.io import read_json
    from saaf.pipeline import Run
    from saaf.tracks import TracksConfig, TrackSet, run_tracks

    run = Run.create(tmp_path / "run", toy_scene.root)
    scene = replace(toy_scene, test_every=4)
    res = run_tracks(run, TracksConfig(), scene=scene, progress=False)
    meta = read_json(res.dir / "tracks.json")
    assert set(meta) == {"backend", "frames", "tracks", "metrics"}
    assert meta["frames"] == toy_scene.split(4)[0]
    ts = TrackSet.load(res.dir)
    assert ts.frames == meta["frames"] and ts.id_map(1).dtype == np.int32
    with pytest.raises(SaafError, match="not tracked"):
        ts.id_map(0)  # a held-out view
    again = run_tracks(run, TracksConfig(), scene=scene, progress=False)
    assert again.skipped


def test_scene_without_depth_asks_for_the_splat(tmp_path):
    from saaf.pipeline import Run
    from saaf.tracks import TracksConfig, run_tracks

    scene = make_toy_scene(tmp_path / "nodepth", views=4, size=(32, 24), depth=False)
    run = Run.create(tmp_path / "run", scene.root)
    with pytest.raises(SaafError, match="scene has no depth maps: run saaf splat first"):
        run_tracks(run, TracksConfig(), scene=scene)


def test_empty_frames_are_reported(toy_scene, capsys):
    from saaf.tracks.base import FrameData
    from saaf.tracks.config import TracksConfig
    from saaf.tracks.loop import track_frames
    from saaf.tracks.offline import OfflinePropagator, OfflineSegmenter

    seg = OfflineSegmenter()
    assert (
        seg.propose(
            np.zeros((24, 32, 3), np.float32), np.zeros((24, 32), np.float32), toy_scene.frames[0].camera
        )
        == []
    )
    empty = FrameData(toy_scene, depth_fn=lambda i: None if i == 99 else np.zeros((72, 96), np.float32))
    with pytest.raises(SaafError, match="found no object in any"):
        track_frames([0, 1], empty, seg, OfflinePropagator(empty), TracksConfig(), progress=False)
    one_empty = FrameData(
        toy_scene, depth_fn=lambda i: np.zeros((72, 96), np.float32) if i == 1 else toy_scene.load_depth(i)
    )
    maps, summary = track_frames(
        [0, 1, 2], one_empty, seg, OfflinePropagator(one_empty), TracksConfig(), progress=False
    )
    assert summary["no_proposals"] == [1] and maps[1].max() == 0
    assert "frame 1" in capsys.readouterr().out


def test_builtin_scene_check(small_scene):
    """The issue's check on the built-in synthetic scene; background surfaces marked, none on an object."""
    from saaf.scene.load import load_scene
    from saaf.tracks.config import TracksConfig
    from saaf.tracks.metrics import surface_metrics
    from saaf.tracks.stage import track_scene

    scene = load_scene(small_scene)
    ts, _ = track_scene(scene, TracksConfig(), progress=False)
    summary = ts.metrics["summary"]
    obj = summary["object"]
    assert obj["eligible"] >= 5
    assert obj["exactly_one_track"] == obj["eligible"]
    assert obj["mean_iou"] >= 0.85
    assert summary["spurious_tracks"] <= 1
    # Table, floor and walls are instances here: each of their tracks is marked, no object track is on one.
    assert summary["background_tracks"] >= 3 and summary["background_tracks_on_objects"] == 0
    assert summary["object_tracks_on_background"] <= 1
    # One track per surface: table top, floor and each wall seen (the "wall" instance is four planes).
    surf = surface_metrics(ts, scene)["summary"]
    assert surf["surfaces"] >= 5 and surf["with_exactly_one_track"] == surf["surfaces"]
    assert surf["tracks_on_surfaces"] == surf["surfaces"] == summary["background_tracks"]


def test_metrics_count_duplicates_spurious_tracks_and_switches(toy_scene):
    from saaf.tracks.metrics import track_metrics
    from saaf.tracks.trackset import TrackSet

    maps = {}
    for f in range(6):
        gt = toy_scene.load_instance(f)
        m = gt.copy()
        m[gt == 5] = 7 if f < 3 else 5  # the box changes id half-way: 3 switches against its majority
        m[(gt == 6) & (np.arange(gt.shape[1]) < gt.shape[1] // 2)] = 8  # sphere 6 split in two tracks
        m[:2] = 9  # a strip on top of everything
        maps[f] = m.astype(np.int32)
    toy_scene.background_id = 1  # treat the floor as "nothing", so a track on it is spurious
    try:
        ts = TrackSet.from_maps(maps, "test")
        m = track_metrics(ts, toy_scene)
    finally:
        toy_scene.background_id = 0
    rows = {r["gt_id"]: r for r in m["instances"]}
    assert rows[5]["id_switches"] == 3 and rows[5]["iou"] < 0.9
    assert rows[3]["iou"] == pytest.approx(1.0) and rows[3]["tracks"] == 1
    assert 1 not in rows and 1 in m["spurious"]
    assert m["summary"]["duplicate_tracks"]["object"] >= 1


def test_contained_fragments_merge_only_on_repeated_evidence():
    from saaf.tracks.loop import FrameEvents, _merge_contained

    maps = {f: np.array([[1, 1, 2], [3, 3, 0]], np.int32) for f in range(5)}
    events = [FrameEvents(contained=[(2, 1)], refined={1}) for _ in range(4)] + [FrameEvents(refined={1, 3})]
    events[0].contained.append((3, 1))  # one leaky proposal: not enough to merge track 3
    assert _merge_contained(maps, events) == 1
    assert all(set(np.unique(m)) == {0, 1, 3} for m in maps.values())


def _toy_splat(scene: Scene):
    """Gaussians on the toy scene's surfaces: one flat disc per pixel of every view, along the surface."""
    import torch

    from saaf.splat import Gaussians

    means, colours, sizes, quats = [], [], [], []
    for fr in scene.frames:
        rgb, z, _ = render_toy(fr.camera)
        pts = fr.camera.unproject(z)
        n = np.cross(np.gradient(pts, axis=0), np.gradient(pts, axis=1)).reshape(-1, 3)
        n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
        # Quaternion (wxyz) turning +z onto the normal: the disc's thin axis.
        q = np.concatenate([1.0 + n[:, 2:3], -n[:, 1:2], n[:, 0:1], np.zeros_like(n[:, :1])], axis=1)
        q[q[:, 0] < 1e-6] = (0.0, 1.0, 0.0, 0.0)
        quats.append(q / np.linalg.norm(q, axis=1, keepdims=True))
        means.append(pts.reshape(-1, 3))
        colours.append(rgb.reshape(-1, 3))
        sizes.append((z / fr.camera.fx).reshape(-1))
    s = np.concatenate(sizes)[:, None] * np.array([0.7, 0.7, 0.02])
    return Gaussians(
        means=torch.tensor(np.concatenate(means), dtype=torch.float32),
        quats=torch.tensor(np.concatenate(quats), dtype=torch.float32),
        scales=torch.log(torch.tensor(s, dtype=torch.float32)),
        opacities=torch.full((len(s),), -1.0),
        sh0=((torch.tensor(np.concatenate(colours)) - 0.5) / 0.28209479)[:, None],
        shN=torch.zeros(len(s), 0, 3),
    )


def test_scene_without_depth_uses_the_splat_depth(tmp_path):
    """Depth rendered from a fitted splat stands in for missing depth maps (here a splat built from the
    toy scene's surfaces), and the stage then depends on the splat stage."""
    from saaf.pipeline import Run
    from saaf.tracks import TracksConfig, TrackSet, run_tracks

    scene = make_toy_scene(tmp_path / "nodepth", views=6, size=(64, 48), depth=False)
    g = _toy_splat(scene)
    run = Run.create(tmp_path / "run", scene.root)
    run.run_stage("splat", {"test": True}, ["scene"], lambda out, work: g.save(out) or {})
    res = run_tracks(run, TracksConfig(min_frames=2), scene=replace(scene, test_every=0), progress=False)
    metrics = TrackSet.load(res.dir).metrics
    # Rendered depth is biased on slanted surfaces (opaque splats sorted by centre depth), so this checks
    # that reprojection with it holds objects together, not the exact-depth quality of the other tests.
    objects = [r for r in metrics["instances"] if r["kind"] == "object"]
    assert len(objects) == 4 and all(r["fraction"] > 0.8 for r in objects)
    assert metrics["summary"]["object"]["mean_iou"] > 0.6
    assert metrics["summary"]["spurious_tracks"] == 0
    assert run.meta["stages"]["tracks"]["inputs"].keys() == {"scene", "splat"}


def test_cli_track_prints_the_table_and_errors_in_one_line(toy_scene, tmp_path, monkeypatch, capsys):
    from typer.testing import CliRunner

    from saaf.app.cli import app, main
    from saaf.pipeline import Run

    run = Run.create(tmp_path / "run", SceneSpec(toy_scene.root, test_every=4))
    res = CliRunner().invoke(app, ["tracks", str(run.path), "--min-frames", "2"])
    assert res.exit_code == 0, res.output
    assert "tracks over 9 frames" in res.output and "exactly one track" in res.output
    assert "2 of them background surfaces" in res.output  # floor and wall
    assert (run.path / "tracks" / "masks.npz").is_file()
    monkeypatch.setattr("sys.argv", ["saaf", "tracks", str(tmp_path / "missing")])
    with pytest.raises(SystemExit) as e:
        main()
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "run folder not found" in err[0]
    # The old name runs the same command for one release, after one note on stderr.
    monkeypatch.setattr("sys.argv", ["saaf", "track", str(tmp_path / "missing")])
    with pytest.raises(SystemExit) as e:
        main()
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and "renamed 'saaf tracks'" in err[0] and "run folder not found" in err[1]


# A sphere of ~150-215 px at 320x240 (0.0019-0.0028 of the image), on the floor beside the box: the size
# of the ~220 px lemon that once went into the table's track.
SMALL_ID = 7
SMALL_SPHERE = (SMALL_ID, (0.16, -0.10, 0.013), 0.013, (0.9, 0.8, 0.2), False)


@pytest.fixture(scope="module")
def bg0_scene(tmp_path_factory) -> Scene:
    """The toy scene with floor and wall as background id 0 (no instance entry) and a small sphere;
    every view is tracked."""
    scene = make_toy_scene(
        tmp_path_factory.mktemp("bg0"),
        views=12,
        size=(192, 144),
        spheres=[*SPHERES, SMALL_SPHERE],
        background_zero=True,
    )
    return replace(scene, test_every=0)


def test_background_as_zero_gives_surfaces_no_object_track_and_a_small_object_its_own(bg0_scene, tmp_path):
    from saaf.io import read_json, write_json
    from saaf.tracks.config import TracksConfig
    from saaf.tracks.stage import track_scene
    from saaf.tracks.trackset import TrackSet

    gt0 = bg0_scene.load_instance(6)
    frac = [(bg0_scene.load_instance(f) == SMALL_ID).mean() for f in range(12)]
    assert 0.0015 < max(frac) < 0.003 and (gt0 == 0).mean() > 0.5  # the scene is what the test claims

    ts, summary = track_scene(bg0_scene, TracksConfig(), progress=False)
    s = ts.metrics["summary"]
    rows = {r["gt_id"]: r for r in ts.metrics["instances"]}
    assert s["object"]["exactly_one_track"] == s["object"]["eligible"] == 5
    assert rows[SMALL_ID]["tracks"] == 1 and rows[SMALL_ID]["iou"] > 0.9
    # Floor and wall: one track per surface, each marked background; no object track lies on them.
    assert summary["surfaces"] == 2 and ts.background_ids and len(ts.background_ids) == 2
    assert s["background_tracks"] == 2 and s["background_tracks_on_objects"] == 0
    assert s["spurious_tracks"] == 0 and s["object_tracks_on_background"] == 0
    for t in ts.background_ids:
        gt = np.concatenate([bg0_scene.load_instance(f)[ts.mask(t, f)] for f in ts.track(t).areas])
        assert (gt == 0).mean() > 0.98 and ts.kind(t) == "background"
    assert sorted(ts.object_ids + ts.background_ids) == ts.ids

    ts.save(tmp_path / "tracks")
    back = TrackSet.load(tmp_path / "tracks")
    assert [back.kind(t) for t in back.ids] == [ts.kind(t) for t in ts.ids]
    # tracks.json written before kinds existed reads as all objects.
    meta = read_json(tmp_path / "tracks" / "tracks.json")
    for t in meta["tracks"]:
        del t["kind"]
    write_json(tmp_path / "tracks" / "tracks.json", meta)
    assert TrackSet.load(tmp_path / "tracks").object_ids == ts.ids


def test_a_surface_never_takes_a_small_object_over_its_rim(bg0_scene):
    """Where the small sphere is too small to be proposed (min_area raised above it), its pixels stay
    unclaimed: the floor's plane must not grow over its rim (the old gap filling handed ~60 % of it to
    the floor, and the floor's track then absorbed it view after view)."""
    from saaf.tracks.offline import OfflineSegmenter, OfflineSegmenterConfig

    f = int(np.argmax([(bg0_scene.load_instance(i) == SMALL_ID).sum() for i in range(12)]))
    small = bg0_scene.load_instance(f) == SMALL_ID
    args = (bg0_scene.load_image(f), bg0_scene.load_depth(f), bg0_scene.frames[f].camera)
    props = OfflineSegmenter().propose(*args)
    assert max(_iou(p, small) for p in props) > 0.8
    hidden = OfflineSegmenter(OfflineSegmenterConfig(min_area=2.0 * small.mean())).propose(*args)
    assert max(int((p & small).sum()) for p in hidden) < 0.15 * small.sum()


def test_a_flat_region_does_not_swallow_what_lies_in_its_holes():
    """_merge_enclosed joins a region lying in a hole of another (the inside of a mug) unless the
    enclosing region is flat: a surface RANSAC missed, with a small object standing in it."""
    from saaf.tracks.offline import _merge_enclosed

    h = w = 40
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    inner = (np.abs(v - 20) < 5) & (np.abs(u - 20) < 5)
    outer = ~inner
    x, y = (u - 20) * 0.01, (v - 20) * 0.01
    for bumpy, expect in ((False, 2), (True, 1)):
        z = 1.0 + 0.2 * y + (0.05 * np.sin(u / 2.0) * np.cos(v / 3.0) if bumpy else 0.0)
        points = np.stack([x * z, y * z, z], -1)
        out = _merge_enclosed([outer, inner], points, z, plane_dist=0.008)
        assert len(out) == expect
        assert sum(int(m.sum()) for m in out) == h * w


def test_background_off_marks_nothing(bg0_scene):
    from saaf.tracks.config import TracksConfig
    from saaf.tracks.stage import track_scene

    ts, _ = track_scene(bg0_scene, TracksConfig(background=False), progress=False)
    assert ts.background_ids == [] and ts.metrics["summary"]["spurious_tracks"] == 2


def test_merge_3d_tolerates_tracks_without_a_sampled_pixel(toy_scene):
    """Issue 17: a track with no pixel on the every-other-pixel depth grid (a one-pixel SAM2 mask) and a
    merge in the same scene once raised KeyError in _merge_3d's root()."""
    from saaf.tracks.base import FrameData
    from saaf.tracks.config import TracksConfig
    from saaf.tracks.loop import _merge_3d, merge_and_filter

    maps = {}
    for f in range(4):
        m = toy_scene.load_instance(f).astype(np.int32)
        left = (m == FLOOR_ID) & (np.arange(m.shape[1]) < m.shape[1] // 2)
        m[left] = 11  # the floor tracked as two halves: coplanar, they must merge
        m[1, 1] = 12  # on no sampled pixel (odd row and column)
        maps[f] = m
    frames = FrameData(toy_scene)
    merged_maps = {f: m.copy() for f, m in maps.items()}
    assert _merge_3d(merged_maps, frames, TracksConfig()) >= 1
    assert all(not np.any(m == 11) or not np.any(m == FLOOR_ID) for m in merged_maps.values())
    assert all(m[1, 1] == 12 for m in merged_maps.values())
    out, stats = merge_and_filter(maps, frames, [0, 1, 2, 3], TracksConfig(min_area=0.0))
    # floor (its halves one track), wall, four objects and the one-pixel track, renumbered 1..7
    assert stats["merged"] >= 1 and stats["tracks"] == 7
    assert sorted(np.unique(out[0]).tolist()) == list(range(1, 8))


def test_what_holds_a_surface_up_is_background_what_stands_beside_or_on_it_is_not():
    """_under_a_surface: points on the far side of a table top from the cameras and within its extent
    (a leg) are background; an object on the floor beside the table, or on the table, is not."""
    from saaf.tracks.surfaces import _under_a_surface

    rng = np.random.default_rng(0)
    top = np.c_[rng.uniform(-0.5, 0.5, (2000, 2)), np.full(2000, 0.75)]
    surfaces = {1: [(np.array([0.0, 0.0, 1.0]), -0.75)]}
    centres = np.array([[1.5 * np.cos(a), 1.5 * np.sin(a), 1.4] for a in np.linspace(0, 6, 12)])

    def column(x: float, y: float, z0: float, z1: float) -> np.ndarray:
        return np.c_[rng.normal(x, 0.01, 300), rng.normal(y, 0.01, 300), rng.uniform(z0, z1, 300)]

    tol = np.full(300, 0.01)
    leg = column(0.42, 0.42, 0.0, 0.71)
    beside = column(0.8, 0.0, 0.0, 0.3)  # on the floor, outside the table's extent
    on_top = column(0.0, 0.0, 0.76, 0.85)
    up = np.array([0.0, 0.0, 1.0])

    def under(points, pts=None, cams=centres, planes=surfaces, cam_up=up):
        pts = {1: top} if pts is None else pts
        return _under_a_surface(
            points, tol, planes, pts, {1: cams}, 0.8, {1: np.full(len(pts[1]), 0.01)}, cam_up
        )

    assert under(leg)
    assert not under(beside)
    assert not under(on_top)
    # Seen from below (cameras under the plane) the same leg is in front of the surface: not marked.
    assert not under(leg, cams=centres * [1, 1, -1])
    # The table's track also took in floor pixels out to x = 1: only its own points on its plane count,
    # so what stands on the floor beside the table is still not beneath it.
    floor = np.c_[rng.uniform(-0.5, 1.0, (500, 2)), np.zeros(500)]
    assert not under(beside, pts={1: np.r_[top, floor]})
    # A vertical surface (a counter's front face, seen head-on) has nothing beneath it: what is behind
    # it stands on the counter's top.
    face = np.c_[np.full(2000, 0.5), rng.uniform(-0.5, 0.5, 2000), rng.uniform(0.0, 0.9, 2000)]
    behind = column(0.3, 0.0, 0.2, 0.6)
    cams = np.array([[2.0, 0.3 * np.sin(a), 1.2] for a in np.linspace(-1, 1, 12)])
    vertical = {1: [(np.array([1.0, 0.0, 0.0]), -0.5)]}
    assert not under(behind, pts={1: face}, cams=cams, planes=vertical)
    assert under(behind, pts={1: face}, cams=cams, planes=vertical, cam_up=None)  # without an up: as before


def _crease_frame(h: int = 48, w: int = 40, shift: float = 0.0):
    """Depth of a box's front face (z = 1 above row 24) standing on a floor that comes towards the
    camera below it: a concave crease with continuous depth; ``shift`` moves the face's right half back
    by that fraction of the depth (a second box beside it). One colour everywhere."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    z = np.where(v < 24, 1.0 + shift * (u >= w // 2), 1.0 - 0.03 * (v - 24))
    K = Camera.intrinsics(60.0, 60.0, w / 2, h / 2)
    cam = Camera(K=K, w2c=np.eye(4), width=w, height=h)
    image = np.full((h, w, 3), 0.5, np.float32)
    return image, z.astype(np.float32), cam, v


def test_an_object_on_a_surface_of_its_colour_is_cut_at_the_crease():
    """A can on a board of its own colour meets it with continuous depth: only the concave crease tells
    them apart, and the normals right next to it straddle it: with ``fold_px`` 1 the crease cuts, with
    0 (the edge's own normals) the two stay one region."""
    from saaf.tracks.offline import OfflineSegmenter, OfflineSegmenterConfig

    image, z, cam, v = _crease_frame()
    no_planes = {"plane_min_frac": 1.0, "min_area": 0.01}
    props = OfflineSegmenter(OfflineSegmenterConfig(**no_planes, fold_px=1)).propose(image, z, cam)
    face = [m for m in props if (m & (v < 22)).sum() > 0.8 * m.sum()]
    assert len(face) == 1 and not np.any(face[0] & (v > 26))
    old = OfflineSegmenter(OfflineSegmenterConfig(**no_planes, fold_px=0)).propose(image, z, cam)
    assert len(old) < len(props)


def test_two_touching_boxes_of_one_colour_at_different_depths_stay_two():
    from saaf.tracks.offline import OfflineSegmenter, OfflineSegmenterConfig

    image, z, cam, v = _crease_frame(shift=0.05)
    props = OfflineSegmenter(OfflineSegmenterConfig(plane_min_frac=1.0, min_area=0.01)).propose(image, z, cam)
    faces = [m for m in props if (m & (v < 22)).sum() > 0.8 * m.sum()]
    assert len(faces) == 2


def test_background_pixels_regroup_into_one_track_per_plane(toy_scene):
    """Two background tracks that each went round the room's corner (left and right halves of floor and
    wall, as proposals at a corner do) become one floor track and one wall track; objects untouched."""
    from saaf.tracks.base import FrameData
    from saaf.tracks.config import TracksConfig
    from saaf.tracks.surfaces import mark_background

    frames = list(range(len(toy_scene.frames)))
    gts = {f: toy_scene.load_instance(f) for f in frames}
    maps = {}
    for f, gt in gts.items():
        m = np.where(gt > WALL_ID, gt, 0).astype(np.int32)  # objects keep their ids as track ids
        left = np.zeros_like(m, bool)
        left[:, : m.shape[1] // 2] = True
        m[(gt >= FLOOR_ID) & (gt <= WALL_ID) & left] = 10
        m[(gt >= FLOOR_ID) & (gt <= WALL_ID) & ~left] = 11
        maps[f] = m

    def check(cfg: TracksConfig) -> tuple[dict, dict]:
        out, kinds, stats = mark_background(
            {f: m.copy() for f, m in maps.items()}, FrameData(toy_scene), frames, cfg
        )
        bg = sorted(t for t, k in kinds.items() if k == "background")
        share = {}
        for t in bg:
            gt = np.concatenate([gts[f][out[f] == t] for f in frames])
            share[t] = {g: float((gt == g).mean()) for g in (FLOOR_ID, WALL_ID)}
        return share, {"out": out, "kinds": kinds, "stats": stats}

    share, info = check(TracksConfig())
    assert info["stats"]["surface_planes"] == 2 and len(share) == 2
    assert sorted(max(s, key=s.get) for s in share.values()) == [FLOOR_ID, WALL_ID]
    assert all(max(s.values()) > 0.98 for s in share.values())
    out = info["out"]
    for g in [sp[0] for sp in SPHERES] + [b[0] for b in BOXES]:  # each object still exactly its own track
        held = {int(x) for f in frames for x in np.unique(out[f][gts[f] == g])}
        assert len(held) == 1 and info["kinds"].get(held.pop(), "object") == "object"
        t = next(int(x) for f in frames for x in np.unique(out[f][gts[f] == g]))
        assert all((gts[f][out[f] == t] == g).all() for f in frames)
    # per_surface=False: the two corner tracks stay as tracked, each half floor, half wall.
    share, _ = check(TracksConfig(per_surface=False))
    assert len(share) == 2 and all(max(s.values()) < 0.9 for s in share.values())


def test_a_pair_inside_one_proposal_merges_whichever_was_smaller():
    """A duck tracked as head and body: one proposal held both in most frames, sometimes with the head
    the smaller, sometimes the body; counted together that is enough, split apart it was not."""
    from saaf.tracks.loop import FrameEvents, _merge_contained

    maps = {f: np.array([[1, 1, 2, 2], [3, 3, 0, 0]], np.int32) for f in range(10)}
    events = [FrameEvents(contained=[(2, 1)], refined={1}) for _ in range(4)]
    events += [FrameEvents(contained=[(1, 2)], refined={2}) for _ in range(4)]
    events += [FrameEvents(refined={1, 2, 3}) for _ in range(2)]
    assert _merge_contained(maps, events) == 1
    assert all(set(np.unique(m)) == {0, 3, int(m[0, 0])} and m[0, 0] == m[0, 2] for m in maps.values())
    # Seen apart as often as together: no merge.
    maps = {f: np.array([[1, 1, 2, 2]], np.int32) for f in range(8)}
    events = [FrameEvents(contained=[(2, 1)], refined={1}) for _ in range(2)]
    events += [FrameEvents(contained=[(1, 2)], refined={2}) for _ in range(2)]
    events += [FrameEvents(refined={1, 2}) for _ in range(4)]
    assert _merge_contained(maps, events) == 0


def test_a_large_second_proposal_inside_a_refined_track_starts_its_own():
    """A loaf and the apple against it were one proposal in the first view: in the next, the loaf's
    proposal refines the track and the apple's (a third of it) starts a track; a handle-sized fragment
    still joins, and split_frac 0 keeps the old behaviour."""
    from saaf.tracks.config import TracksConfig
    from saaf.tracks.loop import associate

    shape = (40, 40)
    loaf = np.zeros(shape, bool)
    loaf[5:25, 5:25] = True  # 400 px
    apple = np.zeros(shape, bool)
    apple[5:17, 25:35] = True  # 120 px
    handle = np.zeros(shape, bool)
    handle[27:31, 10:14] = True  # 16 px, below the loaf
    track = loaf | apple | handle
    cfg = TracksConfig(min_area=0.005)
    id_map, next_id, stats, _ = associate({1: track}, [loaf, apple, handle], 2, cfg)
    assert stats["split"] == 1 and next_id == 3
    assert (id_map[apple] == 2).all() and (id_map[loaf] == 1).all() and (id_map[handle] == 1).all()
    id_map, next_id, stats, _ = associate({1: track}, [loaf, apple, handle], 2, TracksConfig(split_frac=0.0))
    assert stats["split"] == 0 and next_id == 2 and (id_map[track] == 1).all()


def _fake_backends(cfg, frames, work_dir):
    return ("segmenter", cfg.backend), ("propagator", frames)


def test_a_tracker_is_one_registration(monkeypatch):
    """A new tracking backend is its builder plus one TRACKERS line: the config accepts its name, the stage
    builds it, and its digest hook adds to the stage digest; an unknown name lists the registered ones."""
    from saaf.errors import SaafError
    from saaf.tracks.config import TRACKERS, TrackerBackend, TracksConfig, build_backends

    with pytest.raises(SaafError, match="choose one of offline, sam2"):
        TracksConfig(backend="fake")
    monkeypatch.setitem(
        TRACKERS, "fake", TrackerBackend(f"{__name__}:_fake_backends", digest=lambda cfg: {"weights": "abc"})
    )
    cfg = TracksConfig(backend="fake")
    seg, prop = build_backends(cfg, frames="FRAMES")
    assert seg == ("segmenter", "fake") and prop == ("propagator", "FRAMES")
    assert not TRACKERS["fake"].needs_depth and TRACKERS["offline"].needs_depth
    assert TRACKERS["fake"].digest(cfg) == {"weights": "abc"}
