"""Scene folders: transforms.json, NeRF-synthetic and COLMAP (text and binary) readers and writers."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from saaf.errors import SaafError
from saaf.io import write_png
from saaf.scene.camera import look_at_gl
from saaf.scene.formats.colmap import ColmapCamera, ColmapModel, read_model, write_model
from saaf.scene.load import load_scene, write_colmap, write_transforms

W, H = 16, 12


def ring_poses(n: int, radius: float = 2.0, height: float = 1.0) -> list[np.ndarray]:
    return [
        look_at_gl([radius * math.cos(2 * math.pi * k / n), radius * math.sin(2 * math.pi * k / n), height])
        for k in range(n)
    ]


INTRINSICS = {
    "camera_model": "OPENCV",
    "fl_x": 20.5,
    "fl_y": 21.25,
    "cx": 8.1,
    "cy": 5.9,
    "w": W,
    "h": H,
    "k1": 0.01,
    "k2": -0.002,
    "p1": 0.0005,
    "p2": -0.0003,
}


def make_scene(root: Path, n: int = 4, meta: dict | None = None, frames: list[dict] | None = None) -> Path:
    """A transforms.json scene with ``n`` random 16x12 RGB images; ``meta`` overrides top-level keys."""
    rng = np.random.default_rng(0)
    (root / "images").mkdir(parents=True, exist_ok=True)
    for k in range(n):
        write_png(root / "images" / f"frame_{k:03d}.png", rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
    if frames is None:
        frames = [
            {"file_path": f"images/frame_{k:03d}.png", "transform_matrix": c2w.tolist()}
            for k, c2w in enumerate(ring_poses(n))
        ]
    out = {**INTRINSICS, "depth_unit_scale_factor": 0.001, **(meta or {}), "frames": frames}
    (root / "transforms.json").write_text(json.dumps(out))
    return root


def assert_same_cameras(a, b, tol: float = 1e-6) -> None:
    assert len(a.frames) == len(b.frames)
    for fa, fb in zip(a.frames, b.frames, strict=True):
        assert fa.image_path == fb.image_path
        np.testing.assert_allclose(fb.camera.c2w_gl, fa.camera.c2w_gl, atol=tol, rtol=0)
        np.testing.assert_allclose(fb.camera.K, fa.camera.K, atol=tol, rtol=0)
        np.testing.assert_allclose(fb.camera.dist, fa.camera.dist, atol=tol, rtol=0)
        assert (fb.camera.width, fb.camera.height) == (fa.camera.width, fa.camera.height)


def test_transforms_colmap_text_binary_transforms_round_trip(tmp_path):
    root = make_scene(tmp_path / "a")
    s0 = load_scene(root)
    assert s0.source_format == "transforms" and len(s0) == 4
    cam = s0.frames[1].camera
    assert cam.K[0, 0] == 20.5 and cam.K[1, 1] == 21.25 and cam.K[0, 2] == 8.1 and cam.K[1, 2] == 5.9
    np.testing.assert_allclose(cam.dist, [0.01, -0.002, 0.0005, -0.0003])
    # The pose is converted once: w2c in OpenCV axes puts the world origin straight ahead.
    uv, z = cam.project(np.zeros((1, 3)))
    assert z[0] == pytest.approx(math.sqrt(5.0)) and np.allclose(uv[0], [8.1, 5.9])

    rng = np.random.default_rng(1)
    s0.points_xyz = rng.normal(size=(50, 3))
    s0.points_rgb = rng.integers(0, 256, (50, 3), dtype=np.uint8)
    sparse = root / "sparse" / "0"
    write_colmap(s0, sparse)
    assert "1 OPENCV 16 12 20.5 21.25 8.1 5.9" in (sparse / "cameras.txt").read_text()
    names = [ln.split()[-1] for ln in (sparse / "images.txt").read_text().splitlines() if ln and ln[0] != "#"]
    assert names == [f"frame_{k:03d}.png" for k in range(4)]  # relative to images/
    s1 = load_scene(root, format="colmap")
    assert s1.source_format == "colmap-text"
    assert_same_cameras(s0, s1)
    np.testing.assert_allclose(s1.points_xyz, s0.points_xyz, atol=1e-12)
    assert np.array_equal(s1.points_rgb, s0.points_rgb)

    for p in sparse.glob("*.txt"):
        p.unlink()
    write_colmap(s1, sparse, binary=True)
    assert sorted(p.name for p in sparse.iterdir()) == ["cameras.bin", "images.bin", "points3D.bin"]
    s2 = load_scene(root, format="colmap")
    assert s2.source_format == "colmap-binary"
    assert_same_cameras(s0, s2)
    np.testing.assert_allclose(s2.points_xyz, s0.points_xyz, atol=1e-12)

    out = write_transforms(s2, tmp_path / "c")
    assert out == tmp_path / "c" / "transforms.json"
    s3 = load_scene(tmp_path / "c")
    assert_same_cameras(s0, s3)
    # With transforms.json and sparse/ both present, the transforms file gives the cameras, COLMAP the points.
    both = load_scene(root)
    assert both.source_format == "transforms" and len(both.points_xyz) == 50


def test_per_frame_intrinsics_and_colmap_cameras(tmp_path):
    poses = ring_poses(3)
    per = [{"fl_x": 18.0 + k, "fl_y": 18.0 + k, "cx": 8.0, "cy": 6.0} for k in range(3)]
    per[2] = per[1]
    frames = [
        {"file_path": f"images/frame_{k:03d}", "transform_matrix": poses[k][:3].tolist(), **per[k]}
        for k in range(3)
    ]
    root = make_scene(tmp_path / "s", n=3, frames=frames, meta={"camera_model": "PINHOLE", "k1": 0, "k2": 0})
    meta = json.loads((root / "transforms.json").read_text())
    for key in ("fl_x", "fl_y", "cx", "cy", "p1", "p2"):
        meta.pop(key)
    (root / "transforms.json").write_text(json.dumps(meta))
    s = load_scene(root)
    assert [f.camera.fx for f in s.frames] == [18.0, 19.0, 19.0]
    assert s.frames[0].image_path.name == "frame_000.png"  # file_path without extension
    write_colmap(s, root / "sparse" / "0")
    cams = read_model(root / "sparse" / "0").cameras
    assert len(cams) == 2 and {c.model for c in cams.values()} == {"PINHOLE"}
    back = write_transforms(s, tmp_path / "t" / "transforms.json")
    written = json.loads(back.read_text())
    assert "fl_x" not in written and written["frames"][1]["fl_x"] == 19.0
    assert_same_cameras(s, load_scene(back))


@pytest.mark.parametrize("binary", [False, True])
def test_colmap_camera_models(tmp_path, binary):
    cams = {
        1: ColmapCamera(1, "SIMPLE_PINHOLE", W, H, np.array([30.0, 8.0, 6.0])),
        2: ColmapCamera(2, "SIMPLE_RADIAL", W, H, np.array([31.0, 7.5, 6.5, 0.02])),
        3: ColmapCamera(3, "RADIAL", W, H, np.array([32.0, 8.0, 6.0, 0.03, -0.01])),
        4: ColmapCamera(4, "PINHOLE", W, H, np.array([33.0, 34.0, 8.0, 6.0])),
    }
    write_model(ColmapModel(cams, {}), tmp_path, binary=binary)
    got = read_model(tmp_path).cameras
    K, dist = got[1].intrinsics()
    assert K[0, 0] == K[1, 1] == 30.0 and K[0, 2] == 8.0 and not dist.any()
    K, dist = got[2].intrinsics()
    assert K[1, 1] == 31.0 and K[1, 2] == 6.5 and np.array_equal(dist, [0.02, 0, 0, 0])
    assert np.array_equal(got[3].intrinsics()[1], [0.03, -0.01, 0, 0])
    assert got[4].intrinsics()[0][1, 1] == 34.0


def test_depth_instance_by_stem_and_ground_truth(tmp_path):
    root = make_scene(tmp_path / "s", n=2, meta={"depth_unit_scale_factor": 0.0005})
    (root / "depth").mkdir()
    (root / "instance").mkdir()
    for k in range(2):
        write_png(root / "depth" / f"frame_{k:03d}.png", np.full((H, W), 2000, np.uint16))
        write_png(root / "instance" / f"frame_{k:03d}.png", np.full((H, W), 3 + k, np.uint16))
    (root / "scene.json").write_text(
        json.dumps(
            {
                "background_id": 0,
                "instances": [
                    {
                        "id": 3,
                        "label": "red apple",
                        "category": "apple",
                        "supercategories": ["fruit"],
                        "x": 1,
                    },
                    {"id": 4, "label": "table", "kind": "background", "aabb_world": [[0, 0, 0], [1, 1, 1]]},
                ],
                "extra_key": True,
            }
        )
    )
    (root / "queries.json").write_text(
        json.dumps([{"text": "apple", "ids": [3]}, {"text": "x", "ids": [3, 4]}])
    )
    s = load_scene(root)
    assert s.has_depth and s.has_instances
    assert float(s.load_depth(1)[0, 0]) == pytest.approx(1.0)
    assert s.load_instance(1).dtype == np.int32 and int(s.load_instance(1)[0, 0]) == 4
    assert [i.kind for i in s.instances] == ["object", "background"] and [o.id for o in s.objects] == [3]
    assert s.instances[1].aabb_world.shape == (2, 3)
    assert [q.ambiguous for q in s.queries] == [False, True]


def test_nerf_synthetic_rgba_split(tmp_path):
    root = tmp_path / "lego"
    angle = 0.6911112070083618
    rgba = np.zeros((6, 8, 4), np.uint8)
    rgba[..., 0] = 255
    rgba[..., 3] = 51  # alpha 0.2
    rgba[0, 0] = (0, 0, 255, 255)
    poses = ring_poses(3, radius=4.0)
    for split, ks in (("train", [0, 1]), ("test", [2])):
        (root / split).mkdir(parents=True)
        frames = []
        for j, k in enumerate(ks):
            write_png(root / split / f"r_{j}.png", rgba)
            frames.append(
                {"file_path": f"./{split}/r_{j}", "rotation": 0.01, "transform_matrix": poses[k].tolist()}
            )
        (root / f"transforms_{split}.json").write_text(
            json.dumps({"camera_angle_x": angle, "frames": frames})
        )
    s = load_scene(root)
    assert s.source_format == "nerf-synthetic" and len(s) == 3
    f = 0.5 * 8 / math.tan(0.5 * angle)
    np.testing.assert_allclose(s.frames[2].camera.K, [[f, 0, 4.0], [0, f, 3.0], [0, 0, 1]])
    assert s.frames[2].image_path == (root / "test" / "r_0.png").resolve()
    assert s.split() == ([0, 1], [2]) and s.split(2) == ([0, 1], [2])
    assert [f.name for f in s.frames] == ["train_r_0", "train_r_1", "test_r_0"]
    np.testing.assert_allclose(s.frames[2].camera.c2w_gl, poses[2], atol=1e-12)
    im = s.load_image(0)
    assert im.shape == (6, 8, 3) and im.dtype == np.float32
    np.testing.assert_allclose(im[1, 1], [1.0, 0.8, 0.8], atol=1e-6)  # 0.2 red over white
    np.testing.assert_allclose(im[0, 0], [0, 0, 1.0])
    dark = load_scene(root, background=(0.0, 0.0, 0.0)).load_image(0)
    np.testing.assert_allclose(dark[1, 1], [0.2, 0.0, 0.0], atol=1e-6)


def _break(case: str, root: Path) -> str:
    """Make scene ``root`` malformed in one way; return a regex the error must match."""
    tj = root / "transforms.json"
    meta = json.loads(tj.read_text())
    if case == "missing image":
        (root / "images" / "frame_002.png").unlink()
        return r"frame_002\.png: image file not found"
    if case == "bad json":
        tj.write_text(tj.read_text()[:-5])
        return r"transforms\.json: invalid JSON"
    if case == "non-rotation":
        meta["frames"][1]["transform_matrix"][0][0] *= 1.5
        tj.write_text(json.dumps(meta))
        return r"transforms\.json: frame 1 .*not a rigid pose"
    if case == "missing intrinsics":
        for key in ("fl_x", "fl_y"):
            meta.pop(key)
        tj.write_text(json.dumps(meta))
        return r"transforms\.json: frame 0 .*missing intrinsics"
    if case == "empty frames":
        meta["frames"] = []
        tj.write_text(json.dumps(meta))
        return r"transforms\.json: the 'frames' list is empty"
    if case == "unknown format":
        tj.unlink()
        return r"unknown scene format"
    if case == "bad scene.json":
        (root / "scene.json").write_text(json.dumps({"instances": [{"id": 1}]}))
        return r"scene\.json: instances\[0\]: needs a 'label'"
    if case == "truncated colmap":
        tj.unlink()
        write_colmap(load_scene_from(meta, root), root / "sparse" / "0", binary=True)
        p = root / "sparse" / "0" / "images.bin"
        p.write_bytes(p.read_bytes()[:-30])
        return r"images\.bin: malformed COLMAP model file"
    raise AssertionError(case)


def load_scene_from(meta: dict, root: Path):
    """The scene of ``meta`` written back to ``root`` (used to build a COLMAP model before breaking it)."""
    (root / "transforms.json").write_text(json.dumps(meta))
    scene = load_scene(root)
    (root / "transforms.json").unlink()
    return scene


CASES = [
    "missing image",
    "bad json",
    "non-rotation",
    "missing intrinsics",
    "empty frames",
    "unknown format",
    "bad scene.json",
    "truncated colmap",
]


@pytest.mark.parametrize("case", CASES)
def test_malformed_scene_raises_and_cli_prints_one_line(tmp_path, case, monkeypatch, capsys):
    root = make_scene(tmp_path / "s")
    pattern = _break(case, root)
    with pytest.raises(SaafError, match=pattern):
        load_scene(root)
    from saaf.app import cli

    for command in ("check", "info"):
        monkeypatch.setattr(sys, "argv", ["saaf", "scene", command, str(root)])
        with pytest.raises(SystemExit) as exc:
            cli.main()
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: ")
        assert re.search(pattern, err[0]), err[0]


def test_size_mismatch_is_reported_by_check_and_on_load(tmp_path):
    root = make_scene(tmp_path / "s", meta={"w": W + 4})
    s = load_scene(root)
    with pytest.raises(SaafError, match=r"frame_000\.png: size 16x12 does not match the intrinsics 20x12"):
        s.load_image(0)
    from saaf.scene.check import check_scene

    report = check_scene(s)
    assert not report.ok and len(report.problems) == 4
    assert "frame_000.png" in report.problems[0].where and "does not match the intrinsics" in str(
        report.error()
    )
    # The real console script: exit 2, one line on stderr, no traceback.
    proc = subprocess.run(
        [sys.executable, "-m", "saaf.app.cli", "scene", "check", str(root)], capture_output=True, text=True
    )
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "frame_000.png: image size 16x12 does not match" in lines[0]
    assert "(and 3 more problems)" in lines[0] and "Traceback" not in proc.stderr


def test_scene_info_prints_summary(tmp_path):
    from typer.testing import CliRunner

    from saaf.app.cli import app

    root = make_scene(tmp_path / "s", n=9)
    res = CliRunner().invoke(app, ["scene", "info", str(root)], terminal_width=200)
    assert res.exit_code == 0, res.output
    assert "transforms" in res.output and "16x12" in res.output and "fx 20.5" in res.output
    assert "train 7, test 2" in res.output


def test_colmap_files_with_keypoints_and_tracks(tmp_path):
    """Models from real captures carry keypoints and point tracks, which the reader must skip over."""
    import struct

    root = make_scene(tmp_path / "s", n=2)
    (root / "transforms.json").unlink()
    q = [0.9238795325112867, 0.0, 0.3826834323650898, 0.0]  # 45 degrees about y
    text, binary = root / "sparse" / "0", root / "bin" / "sparse" / "0"
    text.mkdir(parents=True)
    binary.mkdir(parents=True)
    (text / "cameras.txt").write_text("# Camera list\n7 SIMPLE_RADIAL 16 12 20.0 8.0 6.0 0.05\n")
    (text / "images.txt").write_text(
        "# Image list\n"
        f"3 {' '.join(map(str, q))} 0.1 0.2 0.3 7 frame_001.png\n"
        "1.5 2.5 11 3.5 4.5 -1\n"
        "1 1 0 0 0 0 0 1 7 frame_000.png\n"
        "\n"
    )
    (text / "points3D.txt").write_text(
        "# points\n11 0.5 -0.5 2.0 10 20 30 0.7 3 0 1 1\n12 1 2 3 4 5 6 0.1 1 0\n"
    )
    with open(binary / "cameras.bin", "wb") as f:
        f.write(struct.pack("<QiiQQdddd", 1, 7, 2, 16, 12, 20.0, 8.0, 6.0, 0.05))
    with open(binary / "images.bin", "wb") as f:
        f.write(struct.pack("<Q", 2))
        f.write(struct.pack("<idddddddi", 3, *q, 0.1, 0.2, 0.3, 7) + b"frame_001.png\x00")
        f.write(struct.pack("<Q", 2) + struct.pack("<ddq", 1.5, 2.5, 11) + struct.pack("<ddq", 3.5, 4.5, -1))
        f.write(
            struct.pack("<idddddddi", 1, 1, 0, 0, 0, 0, 0, 1, 7) + b"frame_000.png\x00" + struct.pack("<Q", 0)
        )
    with open(binary / "points3D.bin", "wb") as f:
        f.write(struct.pack("<Q", 2))
        f.write(
            struct.pack("<QdddBBBdQ", 11, 0.5, -0.5, 2.0, 10, 20, 30, 0.7, 2)
            + struct.pack("<iiii", 3, 0, 1, 1)
        )
        f.write(struct.pack("<QdddBBBdQ", 12, 1, 2, 3, 4, 5, 6, 0.1, 1) + struct.pack("<ii", 1, 0))
    (root / "bin" / "images").symlink_to(root / "images")
    a, b = load_scene(root), load_scene(root / "bin")
    assert (a.source_format, b.source_format) == ("colmap-text", "colmap-binary")
    for s in (a, b):
        assert [f.name for f in s.frames] == ["frame_000", "frame_001"]  # sorted by name, not by COLMAP id
        cam = s.frames[1].camera
        assert cam.fx == cam.fy == 20.0 and np.array_equal(cam.dist, [0.05, 0, 0, 0])
        r = math.sqrt(0.5)
        np.testing.assert_allclose(cam.w2c[:3, :3], [[r, 0, r], [0, 1, 0], [-r, 0, r]], atol=1e-12)
        np.testing.assert_allclose(cam.center, -cam.w2c[:3, :3].T @ [0.1, 0.2, 0.3], atol=1e-12)
        np.testing.assert_allclose(s.points_xyz, [[0.5, -0.5, 2.0], [1, 2, 3]])
        assert s.points_rgb.tolist() == [[10, 20, 30], [4, 5, 6]]


def test_nerfstudio_applied_transform_moves_colmap_points(tmp_path):
    root = make_scene(tmp_path / "s", n=2)
    meta = json.loads((root / "transforms.json").read_text())
    meta["applied_transform"] = [[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0]]  # ns-process-data's rotation
    (root / "transforms.json").write_text(json.dumps(meta))
    scene = load_scene(root)
    scene.points_xyz = np.array([[1.0, 2.0, 3.0]])
    scene.points_rgb = np.array([[1, 2, 3]], np.uint8)
    write_colmap(scene, root / "sparse" / "0")
    np.testing.assert_allclose(load_scene(root).points_xyz, [[1.0, 3.0, -2.0]])


def test_a_registered_format_is_detected_before_the_later_ones_and_read(tmp_path, monkeypatch):
    """A new layout is a detect/read pair plus one registration line: load_scene detects it in registry
    order, SceneSpec accepts its name, and an unknown name lists the registered ones."""
    from saaf.scene.formats import FORMATS, SceneFormat
    from saaf.scene.formats.transforms import read_transforms
    from saaf.scene.load import SceneSpec

    root = make_scene(tmp_path / "s")
    (root / "transforms.json").rename(root / "cameras.mine.json")

    def read(r: Path, background):
        scene = read_transforms(r / "cameras.mine.json", background)
        scene.source_format = "mine"
        return scene, [r / "cameras.mine.json"]

    with pytest.raises(SaafError, match="unknown scene format"):
        load_scene(root)
    monkeypatch.setitem(FORMATS, "mine", SceneFormat(lambda r: (r / "cameras.mine.json").is_file(), read))
    scene = load_scene(root)
    assert scene.source_format == "mine" and len(scene) == 4
    assert root / "cameras.mine.json" in scene.meta_files
    assert SceneSpec(root, format="mine").load().source_format == "mine"
    with pytest.raises(
        SaafError, match="unknown scene format 'nope'; choose one of transforms, nerf-synthetic"
    ):
        SceneSpec(root, format="nope")
