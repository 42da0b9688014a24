"""The run owns its scene: SceneSpec in run.json, one cached scene, one split, the digest from its files."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from saaf.errors import SaafError
from saaf.io import write_png
from saaf.pipeline import Run, scene_digest
from saaf.scene.load import SceneSpec, load_scene
from test_scene_io import make_scene, ring_poses


def make_nerf_synthetic(root: Path) -> Path:
    """Train views 0-3 in train/, test views in test/, val view in val/ (8x6 RGBA)."""
    rng = np.random.default_rng(1)
    poses = iter(ring_poses(7, radius=4.0))
    for split, n in (("train", 4), ("val", 1), ("test", 2)):
        (root / split).mkdir(parents=True)
        frames = []
        for j in range(n):
            write_png(root / split / f"r_{j}.png", rng.integers(0, 256, (6, 8, 4), dtype=np.uint8))
            frames.append({"file_path": f"./{split}/r_{j}", "transform_matrix": next(poses).tolist()})
        (root / f"transforms_{split}.json").write_text(json.dumps({"camera_angle_x": 0.7, "frames": frames}))
    return root


def test_run_records_the_spec_and_hands_every_stage_one_cached_scene(tmp_path):
    root = make_scene(tmp_path / "s", n=6)
    run = Run.create(tmp_path / "run", SceneSpec(root, test_every=3, downscale=1, background=(0, 0, 0)))
    meta = json.loads((run.path / "run.json").read_text())
    assert meta["scene"] == {
        "path": str(root.resolve()),
        "format": None,
        "background": [0.0, 0.0, 0.0],
        "test_every": 3,
        "downscale": 1,
    }
    scene = run.scene()
    assert run.scene() is scene
    assert scene.split() == ([1, 2, 4, 5], [0, 3]) and scene.downscale == 1
    assert scene.background_color == (0.0, 0.0, 0.0)
    reopened = Run.open(run.path)
    assert reopened.spec == run.spec and reopened.scene().split() == scene.split()
    # A bare path keeps the recorded spec; a spec replaces it (and with it the scene's digest).
    d3 = run.digest_of(["scene"])["scene"]
    assert Run.create(run.path, root).spec.test_every == 3
    again = Run.create(run.path, SceneSpec(root, test_every=2, downscale=1, background=(0, 0, 0)))
    assert again.scene().split() == ([1, 3, 5], [0, 2, 4])
    assert again.digest_of(["scene"])["scene"] != d3
    with pytest.raises(SaafError, match="belongs to scene"):
        Run.create(run.path, make_scene(tmp_path / "other"))


def test_a_run_json_from_before_scene_spec_still_opens(tmp_path):
    root = make_scene(tmp_path / "s", n=4)
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "run.json").write_text(json.dumps({"scene": str(root), "stages": {}}))
    run = Run.open(tmp_path / "run")
    assert run.spec == SceneSpec(root) and run.scene_root == root
    assert run.scene().split() == ([1, 2, 3], [0])


def test_scene_digest_covers_the_nerf_synthetic_split_folders(tmp_path):
    root = make_nerf_synthetic(tmp_path / "lego")
    scene = load_scene(root)
    files = {p.relative_to(root.resolve()).as_posix() for p in scene.files()}
    assert {"train/r_0.png", "val/r_0.png", "test/r_1.png", "transforms_train.json"} <= files
    before = scene_digest(scene)
    (root / "notes.txt").write_text("not part of the scene")
    assert scene_digest(load_scene(root)) == before
    write_png(root / "train" / "r_2.png", np.zeros((6, 8, 4), np.uint8))  # another size on disk
    assert scene_digest(load_scene(root)) != before
    # The split files' split is every stage's split, whatever test_every says.
    assert SceneSpec(root, test_every=2).load().split() == ([0, 1, 2, 3], [5, 6])


@pytest.mark.parametrize(
    "kw, where",
    [
        ({"test_every": -1}, "--test-every"),
        ({"downscale": 0}, "--downscale"),
        ({"format": "ply"}, "--format"),
        ({"background": (0.0, 2.0, 0.0)}, "--background"),
    ],
)
def test_scene_spec_rejects_bad_choices(tmp_path, kw, where):
    with pytest.raises(SaafError) as e:
        SceneSpec(tmp_path, **kw)
    assert e.value.where == where


def test_splat_cli_records_the_scene_options(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from saaf.app.cli import app
    from saaf.pipeline import StageResult

    got = {}

    def fake_splat(run, cfg, force):
        got.update(run=run, cfg=cfg)
        return StageResult("splat", run.stage_dir("splat"), True, 0.0, {})

    monkeypatch.setattr("saaf.splat.stage.run_splat", fake_splat)
    root = make_scene(tmp_path / "s", n=4)
    args = ["splat", str(root), "-o", str(tmp_path / "run"), "--test-every", "2", "--downscale", "1"]
    res = CliRunner().invoke(app, [*args, "--steps", "3"])
    assert res.exit_code == 0, res.output
    assert got["run"].spec == SceneSpec(root.resolve(), test_every=2, downscale=1) and got["cfg"].steps == 3


def test_changing_only_calibration_settings_recalibrates_without_retraining(tmp_path):
    from saaf.autoencoder import AutoencoderConfig, Space, run_autoencoder
    from saaf.calibration import CalibrationConfig, run_calibration
    from test_space import Synth, make_run

    run = make_run(tmp_path, Synth(seed=2, views=6, n_spec=3, n_shared=2))
    trained = run_autoencoder(run, AutoencoderConfig(epochs=20, seed=0))
    first = run_calibration(run)
    assert not trained.skipped and first.summary["scorer"] == "norm"
    digest = run.digest_of(["autoencoder"])  # what the field's digest reads
    weights = (run.stage_dir("autoencoder") / "model.pt").read_bytes()
    manual = CalibrationConfig(scorer="gap", threshold=0.25, tau=0.4)
    assert run_autoencoder(run, AutoencoderConfig(epochs=20, seed=0)).skipped
    again = run_calibration(run, manual)
    assert not again.skipped
    assert run.digest_of(["autoencoder"]) == digest
    assert (run.stage_dir("autoencoder") / "model.pt").read_bytes() == weights
    cal = json.loads((run.stage_dir("calibration") / "calibration.json").read_text())
    assert (cal["scorer"], cal["scorers"]["gap"]["threshold"]["threshold"], cal["tau"]["threshold"]) == (
        "gap",
        0.25,
        0.4,
    )
    assert "threshold" not in cal and "mu" not in cal  # the threshold is stored once, with its scorer
    assert not (run.stage_dir("autoencoder") / "calibration.json").exists()  # written once, by calibration
    space = Space.load(run.stage_dir("autoencoder"))
    assert (space.scorer.name, space.threshold, space.tau) == ("gap", 0.25, 0.4)
    assert run_calibration(run, manual).skipped
    assert not run_autoencoder(run, AutoencoderConfig(epochs=21, seed=0)).skipped
    assert not run_calibration(run, manual).skipped  # a retrained space is recalibrated


def test_a_norm_scorer_is_refused_for_unit_length_codes(monkeypatch):
    """Validation asks the scorer class whether it reads norms, not its name: a new norm scorer with the
    langsplat variant is refused before any stage runs."""
    from saaf.autoencoder import scorers
    from saaf.calibration import CalibrationConfig
    from saaf.errors import SaafError

    class Radius(scorers.NormScorer):
        name = "radius"

    monkeypatch.setitem(scorers.SCORERS, "radius", Radius)
    assert CalibrationConfig(scorer="radius").resolved("saaf").scorer == "radius"
    with pytest.raises(SaafError, match="--scorer.*unit length"):
        CalibrationConfig(scorer="radius").resolved("langsplat")
    assert CalibrationConfig().resolved("langsplat").scorer == "gap"


def test_every_stage_has_one_name_and_a_generated_command():
    """Package, folder, command and pipeline-config field of a stage are one name, and its command has
    one option per field of its config (the command is generated from the Stage, not written)."""
    import dataclasses
    import importlib

    from typer.testing import CliRunner

    from saaf.app.cli import app
    from saaf.app.presets import PipelineConfig
    from saaf.app.stages import NAMES, STAGES
    from saaf.cli_kit import config_options

    assert [f.name for f in dataclasses.fields(PipelineConfig)] == [*NAMES, "device"]
    for stage in STAGES:
        assert importlib.import_module(f"saaf.{stage.name}.stage").STAGE is stage
        assert (stage.folder, stage.command) == (stage.name, f"saaf {stage.name}")
        res = CliRunner().invoke(app, [stage.name, "--help"], terminal_width=250)
        assert res.exit_code == 0, res.output
        shown = set(re.findall(r"--([a-z0-9][\w.-]*)", res.output))
        assert config_options(stage.config()) <= shown, stage.name
