"""The ``splat`` stage: ``RUN/splat/`` (gaussians.ply, checkpoint.pt, metrics.json), fitted by
``saaf.splat.fit``; its command reads a scene folder, not a run (it creates the run)."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path
from typing import Annotated, Any

import typer
import tyro

from saaf.cli_kit import Flat
from saaf.errors import SaafError
from saaf.io import write_json
from saaf.pipeline import Run, Stage, StageResult, stage_summary
from saaf.scene.check import require_readable
from saaf.scene.cli import SceneArgs
from saaf.splat.fit import SplatConfig, check_config, fit_scene


def run_splat(run: Run, cfg: SplatConfig | None = None, force: bool = False) -> StageResult:
    """Fit the run's scene, or import ``cfg.from_`` (a PLY trained elsewhere, checked against the scene's
    cameras), and write ``RUN/splat/{gaussians.ply, checkpoint.pt, metrics.json}``."""
    cfg = cfg or SplatConfig()
    check_config(cfg)
    if cfg.from_ is not None:
        return _run_import(run, cfg, force)

    def build(out: Path, work: Path) -> dict[str, Any]:
        scene = run.scene()
        gaussians, metrics = fit_scene(scene, cfg, work_dir=work)
        gaussians.save(out)
        write_json(out / "metrics.json", metrics)
        return {k: metrics[k] for k in ("test_psnr", "train_psnr", "n_gaussians", "steps", "seconds")}

    config = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in ("from_", "from_frame")}
    return run.run_stage("splat", config, list(STAGE.upstream), build, force=force)


def _run_import(run: Run, cfg: SplatConfig, force: bool) -> StageResult:
    """The splat stage of a foreign PLY: its digest holds the file's content hash and the frame (no
    training setting applies), so moving the file reruns nothing and another file reruns everything."""
    from saaf.io import file_hash
    from saaf.splat.foreign import import_splat

    path = Path(cfg.from_)
    config = {"from_sha1": file_hash(path), "from_frame": cfg.from_frame}

    def build(out: Path, work: Path) -> dict[str, Any]:
        gaussians, metrics = import_splat(run.scene(), path, cfg.from_frame, cfg.backend)
        metrics["from_sha1"] = config["from_sha1"]
        gaussians.save(out)
        write_json(out / "metrics.json", metrics)
        keys = ("test_psnr", "train_psnr", "n_gaussians", "steps", "seconds", "source", "frame", "coverage")
        return {k: metrics[k] for k in keys}

    return run.run_stage("splat", config, list(STAGE.upstream), build, force=force)


def splat(
    scene: Flat[SceneArgs],
    out: Annotated[Path, tyro.conf.arg(aliases=("-o",))],
    force: bool = False,
    config: Flat[SplatConfig] = SplatConfig(),
) -> None:
    """Fit RGB Gaussians (L1 + D-SSIM, densification), or import a splat trained elsewhere (--from
    FILE.ply, checked against the cameras), and write RUN/splat/{gaussians.ply, checkpoint.pt,
    metrics.json}; reports the held-out PSNR.

    Args:
        scene: The scene (docs/SCENE_FORMAT.md: transforms.json, NeRF-synthetic or COLMAP) and how the
            run reads it; recorded in RUN/run.json for every later stage.
        out: Run folder to create or resume.
        force: Refit even when the config and scene are unchanged, and replace a splat that later stages
            read (without it such a splat is kept).
        config: The splat stage's settings.
    """
    if not scene.path.is_dir():
        raise SaafError(scene.path, "scene folder not found")
    spec = scene.spec()
    if not force and (Path(out) / "run.json").is_file():
        # Other scene options (split, resolution) would refit the splat: refused before run.json changes.
        old = Run.open(out)
        if old.manifest("splat") and old.readers("splat") and old.spec != spec.resolved():
            raise SaafError(
                old.stage_dir("splat"),
                f"was fitted with other scene options and {', '.join(old.readers('splat'))} read it; "
                "pass --force to replace it",
            )
    fresh, existed = not (Path(out) / "run.json").is_file(), Path(out).exists()
    if fresh:
        require_readable(spec)  # a refused scene leaves no run folder behind
    run = Run.create(out, spec)
    if not force:  # every finished stage reads the splat, directly or not: none is left stale
        run.keep_fitted = frozenset(s.split("_")[0] for s in run.meta["stages"])
    try:
        res = run_splat(run, config, force=force)
    except SaafError:
        if fresh:  # nor does a refused splat (a --from PLY that does not fit the cameras)
            _remove_new_run(run.path, existed)
        raise
    typer.echo(report(res))


def _remove_new_run(path: Path, existed: bool) -> None:
    """Undo ``Run.create`` of a run folder that had no run.json: the folder was empty or absent."""
    if not existed:
        shutil.rmtree(path, ignore_errors=True)
        return
    for child in path.iterdir():
        shutil.rmtree(child) if child.is_dir() else child.unlink()


def report(res: StageResult) -> str:
    s = res.summary
    test = "n/a" if s.get("test_psnr") is None else f"{s['test_psnr']:.2f} dB"
    if s.get("source"):
        frame = "" if s.get("frame", "scene") == "scene" else f" (frame {s['frame']})"
        return (
            f"splat: {s.get('n_gaussians')} Gaussians from {s['source']}{frame}, "
            f"{100 * s.get('coverage', 0):.0f}% in view, train PSNR {s.get('train_psnr')} dB, "
            f"held-out PSNR {test} ({stage_summary(res)}) -> {res.dir}"
        )
    return (
        f"splat: {s.get('n_gaussians')} Gaussians, train PSNR {s.get('train_psnr')} dB, "
        f"held-out PSNR {test} ({stage_summary(res)}) -> {res.dir}"
    )


STAGE = Stage(
    name="splat",
    config=SplatConfig,
    runner=run_splat,
    upstream=("scene",),
    summary="Fit RGB Gaussians to the scene's train views (L1 + D-SSIM, densification).",
    report=report,
    main=splat,
)
