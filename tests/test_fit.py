"""saaf fit: presets, all stages in order, skip-when-unchanged, CLI summary and errors."""

from __future__ import annotations

from dataclasses import replace

import pytest
from typer.testing import CliRunner

from saaf.app.cli import app, main
from saaf.app.fit import fit
from saaf.app.presets import preset_config
from saaf.app.stages import NAMES
from saaf.errors import SaafError
from saaf.pipeline import Run


def test_presets_pick_backends_and_fast_budget():
    off = preset_config("offline")
    assert (off.tracks.backend, off.labels.backend, off.features.encoder) == (
        "offline",
        "offline",
        "simulated",
    )
    real = preset_config("real")
    assert (real.tracks.backend, real.labels.backend, real.features.encoder) == ("sam2", "vlm", "clip")
    fast = preset_config("offline", fast_mode=True)
    assert fast.splat.steps < off.splat.steps
    assert fast.splat.strategy.max_gaussians <= off.splat.strategy.max_gaussians
    assert fast.field.steps < off.field.steps
    # The full preset's field trains at the images' size on interleaved grids, --fast at the splat's size.
    assert (off.field.scale, off.field.interleave) == (1.0, None)  # None: 2 grids a side at downscale 2
    assert fast.field.scale is None
    assert fast.features == off.features and list(fast.by_stage()) == list(NAMES)
    with pytest.raises(SaafError, match="unknown preset"):
        preset_config("online")


def test_fit_cli_overrides_any_stage_setting_on_top_of_the_preset(monkeypatch):
    from saaf.app import fit as fit_module

    got = {}
    monkeypatch.setattr(
        fit_module, "fit_and_print", lambda scene, out, config, *preset: got.update(cfg=config)
    )
    args = ["fit", "S", "--out", "R", "--preset", "real", "--fast", "--splat.steps", "77"]
    args += ["--tracks.min-frames", "4", "--tracks.sam2.points-per-side", "8", "--calibration.scorer", "gap"]
    args += ["--splat.strategy.refine-every", "50"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    cfg = got["cfg"]
    assert (cfg.splat.steps, cfg.tracks.min_frames, cfg.tracks.sam2.points_per_side) == (77, 4, 8)
    assert cfg.calibration.scorer == "gap" and cfg.tracks.backend == "sam2"  # the real preset's backend
    assert cfg.field.steps == preset_config("real", fast_mode=True).field.steps  # --fast kept
    fast_real = preset_config("real", fast_mode=True).splat.strategy
    assert cfg.splat.strategy == replace(fast_real, refine_every=50)  # the nested strategy, --fast's start


def test_fit_help_lists_every_stage_setting_with_its_help():
    res = CliRunner().invoke(app, ["fit", "--help"], terminal_width=200)
    assert res.exit_code == 0
    text = " ".join(res.output.split())
    flags = [
        "--splat.steps",
        "--splat.strategy.refine-start-iter",
        "--tracks.min-frames",
        "--tracks.sam2.device",
    ]
    flags += ["--labels.max-labels", "--features.encoder", "--autoencoder.code-dim", "--field.lr"]
    for flag in flags:
        assert flag in text
    assert "optimisation steps, one train view each" in text  # the help comes from the config's docstring


def test_every_fit_option_has_a_help_text():
    res = CliRunner().invoke(app, ["fit", "--help"])
    lines = [ln.strip("│ ").strip() for ln in res.output.splitlines()]
    options = [ln for ln in lines if ln.startswith("--")]
    bare = [
        a for a, b in zip(lines, lines[1:], strict=False) if a.startswith("--") and b.startswith("(default")
    ]
    assert len(options) > 120 and bare == []


@pytest.mark.parametrize(
    "args, where, problem",
    [
        (["--splat.stepz", "5"], "--splat.stepz", "did you mean --splat.steps"),
        (["--splat.steps", "many"], "--splat.steps", "invalid literal"),
        (["--preset", "online"], "--preset", "invalid choice"),
        (["--tracks.min-frames", "-1"], "--tracks.min-frames", "must be"),  # as the command line spelled it
    ],
)
def test_fit_cli_parse_errors_are_one_saaf_error(args, where, problem):
    res = CliRunner().invoke(app, ["fit", "S", "--out", "R", *args])
    assert isinstance(res.exception, SaafError), res.output
    assert res.exception.where == where and problem in res.exception.problem


def test_cli_missing_arguments_are_named(capsys, monkeypatch):
    monkeypatch.setattr("sys.argv", ["saaf", "fit"])
    with pytest.raises(SystemExit) as e:
        main()
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: saaf fit: missing SCENE, --out (see saaf fit --help)"]


def test_fit_wrote_every_stage(small_run):
    meta = Run.open(small_run).meta
    assert set(NAMES) <= set(meta["stages"])
    assert meta["stages"]["features"]["config"]["encoder"] == "simulated"
    for stage in NAMES:
        assert (small_run / stage).is_dir()


def test_fit_again_skips_every_stage(small_run, monkeypatch):
    """A rerun with nothing changed does no stage's work: no build runs, no feature map is rendered and no
    image decoded (counted, not timed: a shared CPU's wall clock says nothing)."""
    import saaf.field.train
    import saaf.scene.load

    counts = {"build": 0, "load_scene": 0, "render_features": 0, "load_image": 0}

    def counted(name, fn):
        def wrapper(*args, **kwargs):
            counts[name] += 1
            return fn(*args, **kwargs)

        return wrapper

    run_stage = Run.run_stage

    def run_stage_counted(self, name, config, upstream, build, force=False):
        return run_stage(self, name, config, upstream, counted("build", build), force)

    monkeypatch.setattr(Run, "run_stage", run_stage_counted)
    monkeypatch.setattr(saaf.scene.load, "load_scene", counted("load_scene", saaf.scene.load.load_scene))
    monkeypatch.setattr(
        saaf.field.train, "render_features", counted("render_features", saaf.field.train.render_features)
    )
    from saaf.scene.scene import Frame

    monkeypatch.setattr(Frame, "load_image", counted("load_image", Frame.load_image))
    scene = Run.open(small_run).scene_root
    results = fit(scene, small_run, preset="offline", fast=True)
    assert [r.name for r in results] == list(NAMES)
    assert all(r.skipped for r in results)
    # The scene folder is parsed once: the plan of what will run (app/fit.py's _Plan) reads the run's own
    # cached scene, and no stage parses it again.
    assert counts == {"build": 0, "load_scene": 1, "render_features": 0, "load_image": 0}


def test_a_stage_command_starts_from_the_runs_recorded_preset(small_run, tmp_path):
    """'saaf field RUN --force' on a --fast run retrains the fast field (fit recorded the preset), and
    an option given on the command line still applies on top of it. The field reads the space's codes,
    not its calibration: it trains with RUN/calibration/ gone."""
    import shutil

    run_dir = tmp_path / "run"
    shutil.copytree(small_run, run_dir)
    run = Run.open(run_dir)
    assert (run.preset["name"], run.preset["fast"]) == ("offline", True)
    fast_steps = preset_config("offline", fast_mode=True).field.steps
    assert fast_steps != preset_config("offline").field.steps
    shutil.rmtree(run_dir / "calibration")
    res = CliRunner().invoke(app, ["field", str(run_dir), "--force"])
    assert res.exit_code == 0, res.output
    assert run.meta["stages"]["field"]["config"]["steps"] == fast_steps
    res = CliRunner().invoke(app, ["field", str(run_dir), "--steps", str(fast_steps + 5)])
    assert res.exit_code == 0, res.output
    assert run.meta["stages"]["field"]["config"]["steps"] == fast_steps + 5


def test_a_stage_command_starts_from_the_settings_fit_was_given(small_run, tmp_path):
    """A setting given to 'saaf fit' on top of its preset (here --calibration.threshold) is recorded in
    run.json, and a later plain stage command starts from it: it finds its stage unchanged instead of
    redoing it with the preset's value; a 'fit --only' keeps what the other stages were given. The recorded
    settings overlay the preset field by field, nested configs included."""
    import shutil

    from saaf.app.presets import overlay, recorded_config

    run_dir = tmp_path / "run"
    shutil.copytree(small_run, run_dir)
    fast = preset_config("offline", fast_mode=True)
    cfg = replace(fast, calibration=replace(fast.calibration, threshold=0.4))
    fit(Run.open(run_dir).scene_root, run_dir, preset="offline", fast=True, config=cfg, only=["calibration"])
    run = Run.open(run_dir)
    assert run.preset["config"]["calibration"]["threshold"] == 0.4
    assert set(run.preset["config"]) == set(NAMES)  # the other stages' record is kept
    assert recorded_config(run_dir, "calibration").threshold == 0.4
    res = CliRunner().invoke(app, ["calibration", str(run_dir)])
    assert res.exit_code == 0 and "unchanged" in res.output, res.output
    back = overlay(fast.splat, {"steps": 7, "strategy": {"max_gaussians": 123}, "gone": 1})
    assert (back.steps, back.strategy.max_gaussians) == (7, 123)
    assert back.strategy.refine_start_iter == fast.splat.strategy.refine_start_iter


def test_a_stage_command_keeps_a_stage_that_later_stages_read(small_run, tmp_path):
    """'saaf splat SCENE --out RUN --steps 0' on a fitted run refuses (exit 2, one line) and changes
    nothing; with --force it replaces the splat. A stage nothing reads (the calibration) changes freely."""
    import shutil

    run_dir = tmp_path / "run"
    shutil.copytree(small_run, run_dir)
    scene = str(Run.open(run_dir).scene_root)
    before = (run_dir / "run.json").read_bytes(), (run_dir / "splat" / "checkpoint.pt").read_bytes()
    res = CliRunner().invoke(app, ["splat", scene, "--out", str(run_dir), "--steps", "0"])
    assert isinstance(res.exception, SaafError), res.output
    # the readers are named (other tests of the session may have added stages to the shared run)
    assert "--force" in res.exception.problem and "field" in res.exception.problem.split(" read it")[0]
    assert ((run_dir / "run.json").read_bytes(), (run_dir / "splat" / "checkpoint.pt").read_bytes()) == before
    res = CliRunner().invoke(app, ["autoencoder", str(run_dir), "--epochs", "3"])
    assert isinstance(res.exception, SaafError) and "calibration" in res.exception.problem
    res = CliRunner().invoke(app, ["calibration", str(run_dir), "--threshold", "0.4"])
    assert res.exit_code == 0 and "threshold 0.4000" in res.output, res.output
    res = CliRunner().invoke(app, ["splat", scene, "--out", str(run_dir), "--steps", "0", "--force"])
    assert res.exit_code == 0, res.output
    assert Run.open(run_dir).meta["stages"]["splat"]["config"]["steps"] == 0


def test_errors_under_fit_name_the_option_as_fit_spells_it():
    """A stage's hint names its own option (--vlm.base-url); under saaf fit it is --labels.vlm.base-url."""
    from saaf.app.fit import _fit_spelling

    cfg = preset_config("real")
    with pytest.raises(SaafError) as e, _fit_spelling(cfg.by_stage()):
        raise SaafError("--vlm.base-url", "answered 404; try --vlm.base-url http://h/v1 (see --help)")
    assert e.value.where == "--labels.vlm.base-url"
    assert e.value.problem == "answered 404; try --labels.vlm.base-url http://h/v1 (see --help)"
    with pytest.raises(SaafError) as e, _fit_spelling(cfg.by_stage()):
        raise SaafError("--device", "not a torch device")  # every stage has one: no single prefix
    assert e.value.where == "--device"


def test_fit_only_checks_stage_names(small_run):
    with pytest.raises(SaafError, match="unknown stage"):
        fit(Run.open(small_run).scene_root, small_run, only=["splat", "nope"])


def test_fit_cli_prints_summary_and_errors_in_one_line(small_run, tmp_path):
    runner = CliRunner()
    scene = Run.open(small_run).scene_root
    res = runner.invoke(app, ["fit", str(scene), "--out", str(small_run), "--fast"])
    assert res.exit_code == 0, res.output
    assert "skipped" in res.output and "SIMULATED" in res.output
    for stage in NAMES:
        assert stage in res.output
    res = runner.invoke(app, ["fit", str(tmp_path / "missing"), "--out", str(tmp_path / "r")])
    assert isinstance(res.exception, SaafError) and "scene folder not found" in str(res.exception)


def test_demo_writes_into_saafs_cache_not_the_current_folder(tmp_path, monkeypatch):
    from saaf.app.fit import demo_folder

    monkeypatch.setenv("SAAF_CACHE", str(tmp_path / "cache"))
    monkeypatch.chdir(tmp_path)
    assert demo_folder() == tmp_path / "cache" / "demo"
    assert demo_folder(fast=False) == tmp_path / "cache" / "demo-full"  # the two never share stages
    res = CliRunner().invoke(app, ["demo", "--help"])
    assert res.exit_code == 0 and "SAAF_CACHE" in res.output and "CPU" in res.output  # --full's cost


def test_demo_dialogue_asks_then_answers_the_green_apple(small_run, tmp_path):
    from saaf.app.fit import run_dialogue, scripted_dialogue

    run = Run.open(small_run)
    scene = run.scene()
    assert scripted_dialogue(scene)[0] == ["apple", "the green one"]
    view = scene.split(8)[1][0]
    lines = run_dialogue(run, view, tmp_path)
    said = [line for line in lines if line.startswith("saaf:")]
    assert "which one" in said[0] and "green apple" in said[0] and "red apple" in said[0]
    assert said[1] == "saaf: Here is a green apple."
    assert (tmp_path / "dialogue_0_1.png").is_file()
