"""``saaf fit-many`` on a local Ray of 2 CPUs: three tiny scenes of one CPU each, never more than two at
once, a third that fails in its task isolated (its error reported, the others done), then the CLI rerun
that skips every finished stage and exits 2; a broken scene or a bad --address refused before anything
is written."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from saaf.app.fleet import _check_reachable, fit_many, run_ids, task_slots, wants_gpu
from saaf.errors import SaafError
from tiny_runs import run_cli, tiny_config, tiny_scene

ray = pytest.importorskip("ray", reason="ray is not installed (pip install 'saaf[ray]')")
# Ray's start and three scene fits: 300 s was not enough beside a CPU hog on both cores (2026-12-22).
pytestmark = pytest.mark.timeout(900)

# The tiny fit of every scene, as options of saaf fit-many (the Python config below is the same tree).
TINY = ["--fast", "--test-every", "4", "--downscale", "1", "--splat.steps", "40",
        "--splat.init-points", "600", "--splat.strategy.max-gaussians", "1200", "--tracks.min-frames", "2",
        "--autoencoder.epochs", "10", "--field.steps", "40"]  # fmt: skip


@pytest.fixture(scope="module")
def local_ray():
    """One cheap local Ray for the module (fit_many uses an initialised Ray as it is)."""
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="WARNING")
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def scenes(tmp_path_factory) -> list[Path]:
    """Two sound scenes and one ("broken") whose files are sound but which lacks the scene.json the
    offline labeller reads: it passes validation and fails inside its task, at the labels stage."""
    root = tmp_path_factory.mktemp("fleet")
    broken = tiny_scene(root / "broken", 2)
    (broken / "scene.json").unlink()
    return [tiny_scene(root / "kitchen", 5), tiny_scene(root / "office", 1), broken]


def most_at_once(outcomes) -> int:
    """The most scene tasks that ran at the same moment, from the start and end each task recorded."""
    events = sorted([(o.started, 1) for o in outcomes] + [(o.finished, -1) for o in outcomes])
    running = peak = 0
    for _, step in events:  # an end sorts before a start at the same instant
        running += step
        peak = max(peak, running)
    return peak


@pytest.fixture(scope="module")
def fitted(local_ray, scenes, tmp_path_factory):
    from saaf.scene.load import SceneSpec

    runs = tmp_path_factory.mktemp("runs") / "runs"
    lines: list[str] = []
    specs = [SceneSpec(s, test_every=4, downscale=1) for s in scenes]
    outcomes = fit_many(specs, runs, tiny_config(), cpus_per_scene=1, progress=lines.append)
    return runs, outcomes, lines


def test_scenes_in_parallel_within_the_cpus_and_a_failing_one_isolated(fitted):
    from saaf.app.stages import NAMES
    from saaf.pipeline import Run

    runs, outcomes, lines = fitted
    by = {o.scene_id: o for o in outcomes}
    assert [o.scene_id for o in outcomes] == ["kitchen", "office", "broken"]
    for name in ("kitchen", "office"):
        o = by[name]
        assert o.status == "done", o.error
        assert [s for s, skipped, _ in o.stages] == list(NAMES) and not any(sk for _, sk, _ in o.stages)
        assert Run.open(runs / name).manifest("field") is not None
        # one progress line per finished stage of the scene
        ran = [ln for ln in lines if ln.startswith(f"[{name}] ") and "ran" in ln]
        assert ran[-1].endswith(f"({len(NAMES)}/{len(NAMES)})")
        assert f"[{name}] done in" in "\n".join(lines)
    # parallel: two worker processes whose tasks overlapped in time
    k, o = by["kitchen"], by["office"]
    assert k.pid != o.pid
    assert max(k.started, o.started) < min(k.finished, o.finished)
    # three one-CPU scenes on two CPUs: two at a time, the third once one is done
    assert most_at_once(outcomes) == 2
    bad = by["broken"]
    assert bad.status == "failed" and [s for s, _, _ in bad.stages] == ["splat", "tracks"]
    assert "needs ground truth" in bad.error, bad.error
    assert any(ln.startswith("[broken] FAILED: error: ") for ln in lines)
    assert "error: " in bad.log.read_text()  # the scene's log keeps its error line
    assert not (runs / "broken" / "field").exists()


def test_cli_rerun_skips_finished_stages_and_exits_2_on_a_failure(fitted, scenes, capsys):
    from saaf.app.stages import NAMES

    runs, _, _ = fitted
    n = len(NAMES)
    before = json.loads((runs / "kitchen" / "run.json").read_text())["stages"]["field"]["digest"]
    code, out, err = run_cli(["fit-many", *map(str, scenes), "--out", str(runs), *TINY], capsys)
    assert code == 2
    assert err.strip().splitlines()[-1] == "error: fit-many: 1 of 3 scene(s) failed: broken"
    for name in ("kitchen", "office"):
        assert out.count(f"[{name}] ") >= n and f"[{name}] field unchanged, skipped ({n}/{n})" in out, out
    assert "[broken] FAILED: error: " in out and "saaf fit-many" in out  # the progress and the table
    assert json.loads((runs / "kitchen" / "run.json").read_text())["stages"]["field"]["digest"] == before


def test_bad_requests_are_one_error(local_ray, scenes, tmp_path):
    cfg = tiny_config()
    with pytest.raises(SaafError, match="run name 'kitchen'"):
        run_ids([scenes[0], tmp_path / "kitchen"])
    with pytest.raises(SaafError, match="--cpus-per-scene.*the Ray cluster has 2"):
        fit_many(scenes[:1], tmp_path / "runs", cfg, cpus_per_scene=3, progress=None)
    with pytest.raises(SaafError, match="--gpus-per-scene"):
        fit_many(scenes[:1], tmp_path / "runs", cfg, gpus_per_scene=1, progress=None)
    with pytest.raises(SaafError, match="--address: nothing answers at ray://127.0.0.1:1"):
        _check_reachable("ray://127.0.0.1:1")  # Ray itself would retry for minutes
    assert not wants_gpu(cfg)

    @dataclasses.dataclass
    class Inner:  # a stage's config validates its device; the walk over the tree is what is tested
        device: str = "cuda:1"

    @dataclasses.dataclass
    class Outer:
        inner: Inner = dataclasses.field(default_factory=Inner)
        device: str = "cpu"

    assert wants_gpu(Outer()) and not wants_gpu(Outer(Inner("cpu")))


def test_a_corrupt_scene_is_refused_before_any_task_and_leaves_nothing(local_ray, scenes, tmp_path, capsys):
    import shutil

    bad = tmp_path / "scenes" / "cellar"
    shutil.copytree(scenes[0], bad)
    (bad / "scene.json").write_text('{"instances": [')
    out = tmp_path / "runs"
    code, stdout, err = run_cli(["fit-many", str(scenes[0]), str(bad), "--out", str(out), *TINY], capsys)
    assert code == 2 and "[kitchen]" not in stdout  # no scene started
    line = err.strip().splitlines()[-1]
    assert line.startswith("error: ") and "cellar/scene.json" in line, err
    assert not out.exists()


def test_a_bad_address_leaves_no_out_folder(scenes, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(ray, "is_initialized", lambda: False)  # as in a CLI process: no Ray of a host
    out = tmp_path / "runs"
    args = ["fit-many", str(scenes[0]), "--out", str(out), "--address", "127.0.0.1:1", *TINY]
    code, _, err = run_cli(args, capsys)
    assert code == 2 and "--address: nothing answers at 127.0.0.1:1" in err.strip().splitlines()[-1]
    assert not out.exists()


def test_task_slots_follow_the_declared_resources():
    assert task_slots({"CPU": 2.0}, 1, 0.0) == 2
    assert task_slots({"CPU": 5.0}, 2, 0.0) == 2
    assert task_slots({"CPU": 16.0, "GPU": 2.0}, 1, 1.0) == 2
    assert task_slots({"CPU": 16.0, "GPU": 1.0}, 2, 0.25) == 4


def test_every_fit_many_option_has_a_help_text():
    from typer.testing import CliRunner

    from saaf.app.cli import app

    res = CliRunner().invoke(app, ["fit-many", "--help"])
    lines = [ln.strip("│ ").strip() for ln in res.output.splitlines()]
    options = [ln for ln in lines if ln.startswith("--")]
    bare = [
        a for a, b in zip(lines, lines[1:], strict=False) if a.startswith("--") and b.startswith("(default")
    ]
    assert len(options) > 120 and bare == []
    for flag in ("--address", "--num-cpus", "--cpus-per-scene", "--gpus-per-scene", "--test-every"):
        assert any(ln.startswith(flag) for ln in options), flag
