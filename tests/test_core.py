"""Cameras, atomic I/O and the run folder's stage skipping."""

from __future__ import annotations

import numpy as np
import pytest

from saaf.errors import SaafError
from saaf.io import read_json, write_json
from saaf.pipeline import Run
from saaf.scene.camera import Camera, is_rotation, look_at_gl


def test_camera_conventions_and_projection():
    c2w_gl = look_at_gl(np.array([1.0, -2.0, 1.5]))
    cam = Camera.from_c2w_gl(c2w_gl, Camera.intrinsics(100, 100, 32, 24), 64, 48)
    assert np.allclose(cam.c2w_gl, c2w_gl, atol=1e-12)
    assert is_rotation(cam.w2c[:3, :3])
    # The world origin is straight ahead: it projects to the principal point with positive depth.
    uv, z = cam.project(np.zeros((1, 3)))
    assert np.allclose(uv[0], [32, 24], atol=1e-9) and z[0] == pytest.approx(np.linalg.norm([1, -2, 1.5]))
    # Unprojecting a constant depth map and projecting back lands on pixel centres.
    pts = cam.unproject(np.full((48, 64), 2.0))
    uv2, z2 = cam.project(pts.reshape(-1, 3))
    assert np.allclose(uv2[0], [0.5, 0.5]) and np.allclose(z2, 2.0)
    assert not is_rotation(np.diag([1.0, 1.0, -1.0]))


def test_read_json_names_the_file(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{oops")
    with pytest.raises(SaafError, match="bad.json: invalid JSON"):
        read_json(bad)
    write_json(tmp_path / "ok.json", {"a": np.arange(3)})
    assert read_json(tmp_path / "ok.json") == {"a": [0, 1, 2]}


def test_stage_skips_when_unchanged_and_keeps_old_artifacts_on_crash(tmp_path):
    from test_scene_io import make_scene

    scene = make_scene(tmp_path / "scene", n=2)
    run = Run.create(tmp_path / "run", scene)
    calls = []

    def build(out, work):
        calls.append(1)
        (out / "a.txt").write_text("v1")
        return {"n": 1}

    r1 = run.run_stage("splat", {"steps": 1}, ["scene"], build)
    r2 = run.run_stage("splat", {"steps": 1}, ["scene"], build)
    assert not r1.skipped and r2.skipped and len(calls) == 1

    def crash(out, work):
        (out / "a.txt").write_text("half")
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        run.run_stage("splat", {"steps": 2}, ["scene"], crash)
    assert (run.stage_dir("splat") / "a.txt").read_text() == "v1"
    with pytest.raises(SaafError, match="saaf track"):
        run.require("tracks")
    with pytest.raises(SaafError, match="belongs to scene"):
        Run.create(tmp_path / "run", tmp_path)
