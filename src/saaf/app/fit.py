"""``saaf fit``: every pipeline stage in order, each skipped when its inputs and config are unchanged."""

from __future__ import annotations

import dataclasses
import shutil
import time
from collections.abc import Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from saaf.app.presets import PipelineConfig, preset_config, run_stage
from saaf.app.stages import NAMES
from saaf.cli_kit import config_options, prefixed
from saaf.errors import SaafError
from saaf.pipeline import Run, StageResult, stage_digest
from saaf.scene.check import require_readable
from saaf.scene.load import SceneSpec
from saaf.scene.scene import Scene


def fit(
    scene: SceneSpec | str | Path,
    out: str | Path,
    preset: str | None = None,
    fast: bool = False,
    only: Sequence[str] | None = None,
    config: PipelineConfig | None = None,
) -> list[StageResult]:
    """Run the pipeline's stages on ``scene`` (a folder, or a SceneSpec: how the run reads it) into the
    run folder ``out``.

    ``config`` is the whole config tree (default: the preset ``preset``, "offline" unless named, shrunk by
    ``fast``); run.json records ``preset`` and ``fast``, which the stage commands start from, unless a
    ``config`` is given without naming the preset it was made from. ``only`` restricts the stages run
    (their upstream stages must already be in ``out``). Returns one StageResult per stage run, in order.
    An error naming a stage's option names it as ``saaf fit`` spells it (``--labels.vlm.base-url``).
    """
    if only is not None:
        unknown = [s for s in only if s not in NAMES]
        if unknown:
            raise SaafError("--only", f"unknown stage(s) {', '.join(unknown)}; stages are {', '.join(NAMES)}")
    root = scene.path if isinstance(scene, SceneSpec) else Path(scene)
    if not root.is_dir():
        raise SaafError(root, "scene folder not found")
    cfg = config if config is not None else preset_config(preset or "offline", fast)
    wanted = [s for s in NAMES if only is None or s in only]
    configs = {s: c for s, c in cfg.by_stage().items() if s in wanted}
    will_run = list(configs)
    run = None
    if (Path(out) / "run.json").is_file():
        # The plan and the stages share this Run, so the scene is parsed once per fit.
        run = Run.create(out, scene)
        will_run = stages_to_run(run, configs)
    # Missing weights, keys or devices are reported before the first stage spends minutes; only for the
    # stages that will run (a finished stage skipped as unchanged needs neither its model nor its endpoint).
    # A new run folder is created only after they pass.
    from saaf.app.prerequisites import check_prerequisites

    with _fit_spelling(configs):
        check_prerequisites({s: configs[s] for s in will_run})
        if run is None:  # a refused scene leaves no run folder behind
            require_readable(scene if isinstance(scene, SceneSpec) else SceneSpec(root))
        _check_memory(run.scene() if run is not None else None, scene, root, configs, will_run)
        new_folder = run is None and not Path(out).exists()
        run = run or Run.create(out, scene)
        if config is None or preset is not None:
            given = {s: dataclasses.asdict(c) for s, c in configs.items()}
            run.record_preset(preset or "offline", fast, given)
        results = []
        try:
            for name in wanted:
                with _fit_spelling({name: configs[name]}):
                    results.append(run_stage(name, run, configs[name]))
        except SaafError:
            # A first stage refused (a foreign splat that fits no camera, say): a folder this fit made and
            # no stage finished in is not left behind as a run.
            if new_folder and not run.meta["stages"]:
                shutil.rmtree(run.path, ignore_errors=True)
            raise
    return results


def _check_memory(
    loaded: Scene | None,
    scene: SceneSpec | str | Path,
    root: Path,
    configs: dict[str, Any],
    will_run: list[str],
) -> None:
    """Refuse, before any stage runs, a fit whose views, pixels and Gaussians need more memory than the
    machine has (``saaf.scene.limits``)."""
    from saaf.scene.limits import check_fit_memory, estimate_fit_memory

    if "splat" not in will_run and "tracks" not in will_run:
        return
    spec = scene if isinstance(scene, SceneSpec) else SceneSpec(root)
    sc = loaded if loaded is not None else spec.load()
    strategy = getattr(configs.get("splat"), "strategy", None)
    cap = int(getattr(strategy, "max_gaussians", 0) or 0)
    est = estimate_fit_memory(sc, sc.downscale, cap, splat="splat" in will_run, tracks="tracks" in will_run)
    check_fit_memory(est)


@contextmanager
def _fit_spelling(configs: dict[str, Any]):
    """Errors naming an option of a stage's config (``--vlm.base-url``) name it as ``saaf fit`` does
    (``--labels.vlm.base-url``); with several stages, only options that one stage alone has."""
    try:
        yield
    except SaafError as e:
        options = {name: config_options(cfg) for name, cfg in configs.items()}
        for name, own in options.items():
            others = set().union(*(o for n, o in options.items() if n != name))
            e = prefixed(e, name, own - others)
        raise e from None


class _Plan(Run):
    """A run folder seen by the stages' own ``run_<stage>`` functions without running anything: each
    stage's digest is computed as ``Run.run_stage`` computes it (from its config and its upstream stages'
    digests, predicted for the stages planned before it) and compared with the finished stage's."""

    def __init__(self, run: Run) -> None:
        super().__init__(run.path)
        self.run = run
        self.digests: dict[str, str] = {}  # stage folder -> the digest it will have
        self.configs: dict[str, dict] = {}  # stage folder -> the config it will run with

    def scene(self) -> Scene:
        """The planned run's own cached scene: planning parses no scene the run has not parsed."""
        return self.run.scene()

    def manifest(self, name: str) -> dict[str, Any] | None:
        if name in self.digests:
            return {"digest": self.digests[name], "config": self.configs[name]}
        return super().manifest(name)

    def require(self, name: str) -> Path:
        return self.stage_dir(name) if name in self.digests else super().require(name)

    def digest_of(self, upstream: list[str]) -> dict[str, str]:
        finished = super().digest_of([n for n in upstream if n not in self.digests])
        return {n: self.digests[n] if n in self.digests else finished[n] for n in upstream}

    def run_stage(self, name: str, config: dict, upstream: list, build: Any, force=False) -> StageResult:
        digest = stage_digest(config, self.digest_of(upstream))
        # Judged on the run folder as it is (this plan's own manifest() answers for planned stages).
        skipped = not force and Run(self.path).is_current(name, digest)
        self.digests[name] = digest
        self.configs[name] = config
        return StageResult(name, self.stage_dir(name), skipped, 0.0, {})


def stages_to_run(run: Run, configs: dict[str, Any]) -> list[str]:
    """The stages of ``configs`` (stage name -> config, in pipeline order) that ``fit`` into ``run`` will
    run rather than skip as unchanged; computes digests and hashes artifacts, loads no model."""
    plan = _Plan(run)
    return [stage for stage, cfg in configs.items() if not run_stage(stage, plan, cfg).skipped]


def summary_table(results: Sequence[StageResult], wall_seconds: float | None = None):
    """A rich table of stage times and whether each stage was skipped."""
    from rich.table import Table

    table = Table(title="saaf fit")
    table.add_column("stage")
    table.add_column("status")
    table.add_column("seconds", justify="right")
    table.add_column("summary")
    for r in results:
        brief = ", ".join(f"{k}={_short(v)}" for k, v in list(r.summary.items())[:4])
        table.add_row(r.name, "skipped (unchanged)" if r.skipped else "ran", f"{r.seconds:.1f}", brief)
    if wall_seconds is not None:
        table.add_row("total", "", f"{wall_seconds:.1f}", "")
    return table


def _short(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.3g}"
    s = str(v)
    return s if len(s) <= 24 else s[:21] + "..."


def fit_and_print(
    scene: SceneSpec, out: str | Path, config: PipelineConfig, preset: str = "offline", fast: bool = False
) -> list[StageResult]:
    """``fit`` with the summary table printed at the end (what ``saaf fit`` shows)."""
    from rich.console import Console

    t0 = time.perf_counter()
    results = fit(scene, out, preset, fast, config=config)
    Console().print(summary_table(results, time.perf_counter() - t0))
    return results


SIMULATED_NOTE = (
    "NOTE: the offline preset SIMULATES the image encoder from the scene's ground truth (object masks and "
    "descriptions mixed into real text embeddings). It exercises everything around the models; it is not "
    "recognition."
)


def scripted_dialogue(scene) -> list[list[str]]:
    """The demo's conversations: "apple" then "the green one" (when the scene has two apples), and the first
    specific query of the scene."""
    texts = {q.text for q in scene.queries}
    script = []
    if "apple" in texts:
        script.append(["apple", "the green one"])
    specific = [q.text for q in scene.queries if not q.ambiguous and len(q.ids) == 1]
    if specific:
        script.append([specific[0]])
    return script


def run_dialogue(run: Run, view: int, out_dir: Path) -> list[str]:
    """Play the scripted dialogue on ``view``, saving each answer's mask overlay; returns the transcript."""
    from saaf.io import write_png
    from saaf.query import Dialogue, LanguageField

    lf = LanguageField.load(run)
    lines = []
    for k, conversation in enumerate(scripted_dialogue(lf.scene)):
        dialogue = Dialogue(lf, view=view)
        for j, utterance in enumerate(conversation):
            turn = dialogue.say(utterance)
            lines.append(f"user: {utterance}")
            lines.append(f"saaf: {turn.text}")
            res = turn.result
            if turn.kind == "answer" and res is not None and res.mask is not None:
                png = out_dir / f"dialogue_{k}_{j}.png"
                write_png(png, lf.overlay(view, res.mask))
                where = "" if res.centroid is None else f" centroid (m) {np.round(res.centroid, 3).tolist()};"
                lines.append(f"      [{int(res.mask.sum())} px in view {view};{where} mask: {png}]")
        lines.append("")
    return lines


def demo_folder(fast: bool = True) -> Path:
    """Where ``saaf demo`` writes unless told: saaf's cache (``$SAAF_CACHE/demo``, ``demo-full`` for the
    full settings), never the current folder, which is often a checkout that the demo's 15 MB would
    litter; a rerun into the same folder skips the stages already fitted."""
    from saaf.io import cache_root

    return cache_root() / ("demo" if fast else "demo-full")


def demo(out: str | Path | None = None, fast: bool = True) -> dict[str, Any]:
    """Synthesise the built-in scene, fit it (offline preset), run the scripted dialogue and the evaluation.

    Returns the paths written and the transcript. ``out`` defaults to ``demo_folder(fast)``. ``fast`` (the
    default) takes about two minutes on one thread; ``fast=False`` uses the full-quality stage settings.
    """
    from rich.console import Console

    from saaf.eval.cli import print_summary
    from saaf.eval.evaluate import EvalConfig, run_eval
    from saaf.io import read_json, write_text
    from saaf.scene.synth import builtin_scene

    con = Console()
    out = Path(out) if out is not None else demo_folder(fast)
    out.mkdir(parents=True, exist_ok=True)
    con.print(f"writing into {out}")
    con.print(f"[yellow]{SIMULATED_NOTE}[/]")
    t0 = time.perf_counter()
    scene_root = builtin_scene(cache_dir=out / "scene_cache")
    con.print(f"scene: {scene_root} ({time.perf_counter() - t0:.0f} s)")
    results = fit(scene_root, out / "run", preset="offline", fast=fast)
    con.print(summary_table(results, time.perf_counter() - t0))
    run = Run.open(out / "run")
    cfg = EvalConfig()
    view = run.scene().split()[1][0]
    transcript = run_dialogue(run, view, out)
    write_text(out / "transcript.txt", "\n".join(transcript) + "\n")
    res = run_eval(run, cfg)
    con.print(f"\n[bold]dialogue (held-out view {view})[/]")
    con.print("\n".join(transcript), markup=False, highlight=False)
    print_summary(read_json(res.dir / "metrics.json"))
    report = res.dir / "report.html"
    con.print(f"[yellow]{SIMULATED_NOTE}[/]")
    con.print(
        f"total {time.perf_counter() - t0:.0f} s · transcript {out / 'transcript.txt'} · report {report}"
    )
    return {"report": report, "transcript": transcript, "run": run.path, "seconds": time.perf_counter() - t0}
