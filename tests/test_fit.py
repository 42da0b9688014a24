"""saaf fit: presets, all stages in order, skip-when-unchanged, CLI summary and errors."""

from __future__ import annotations

import time

import pytest
from typer.testing import CliRunner

from saaf.app.cli import app
from saaf.app.fit import fit
from saaf.app.presets import build_config, preset_configs, preset_overrides
from saaf.errors import SaafError
from saaf.pipeline import STAGES, Run


def test_presets_pick_backends_and_fast_budget():
    off = preset_configs("offline")
    assert (off["tracks"].backend, off["labels"].backend, off["features"].encoder) == (
        "offline",
        "offline",
        "simulated",
    )
    real = preset_overrides("real")
    assert (real["tracks"]["backend"], real["labels"]["backend"], real["features"]["encoder"]) == (
        "sam2",
        "vlm",
        "clip",
    )
    fast = preset_configs("offline", fast=True)
    assert fast["splat"].steps < off["splat"].steps
    assert fast["splat"].max_gaussians <= off["splat"].max_gaussians
    assert fast["field"].steps < off["field"].steps
    with pytest.raises(SaafError, match="unknown preset"):
        preset_configs("online")
    with pytest.raises(SaafError, match="no field"):
        build_config("field", not_a_field=1)


def test_fit_wrote_every_stage(small_run):
    meta = Run.open(small_run).meta
    assert set(STAGES) <= set(meta["stages"])
    assert meta["stages"]["features"]["config"]["encoder"] == "simulated"
    for stage in STAGES:
        assert (small_run / stage).is_dir()


def test_fit_again_skips_every_stage(small_run):
    scene = Run.open(small_run).scene_root
    t0 = time.perf_counter()
    results = fit(scene, small_run, preset="offline", fast=True)
    assert [r.name for r in results] == STAGES
    assert all(r.skipped for r in results)
    assert time.perf_counter() - t0 < 30


def test_fit_only_checks_stage_names(small_run):
    with pytest.raises(SaafError, match="unknown stage"):
        fit(Run.open(small_run).scene_root, small_run, only=["splat", "nope"])


def test_fit_cli_prints_summary_and_errors_in_one_line(small_run, tmp_path):
    runner = CliRunner()
    scene = Run.open(small_run).scene_root
    res = runner.invoke(app, ["fit", str(scene), "--out", str(small_run), "--fast"])
    assert res.exit_code == 0, res.output
    assert "skipped" in res.output and "SIMULATED" in res.output
    for stage in STAGES:
        assert stage in res.output
    res = runner.invoke(app, ["fit", str(tmp_path / "missing"), "--out", str(tmp_path / "r")])
    assert isinstance(res.exception, SaafError) and "scene folder not found" in str(res.exception)


def test_demo_dialogue_asks_then_answers_the_green_apple(small_run, tmp_path):
    from saaf.app.fit import run_dialogue, scripted_dialogue

    run = Run.open(small_run)
    scene = run.load_scene()
    assert scripted_dialogue(scene)[0] == ["apple", "the green one"]
    view = scene.split(8)[1][0]
    lines = run_dialogue(run, view, tmp_path)
    said = [line for line in lines if line.startswith("saaf:")]
    assert "which one" in said[0] and "green apple" in said[0] and "red apple" in said[0]
    assert said[1] == "saaf: Here is a green apple."
    assert (tmp_path / "dialogue_0_1.png").is_file()
