"""``saaf splat SCENE --out RUN``: fit Gaussians to a scene's train views."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
import tyro

from saaf.app.config_cli import Flat, SceneArgs, add_command, stage_summary
from saaf.splat.fit import SplatConfig


def splat(
    scene: Flat[SceneArgs],
    out: Annotated[Path, tyro.conf.arg(aliases=("-o",))],
    force: bool = False,
    config: Flat[SplatConfig] = SplatConfig(),
) -> None:
    """Fit RGB Gaussians (L1 + D-SSIM, densification) and write RUN/splat/{gaussians.ply, checkpoint.pt,
    metrics.json}; reports the held-out PSNR.

    Args:
        scene: The scene (docs/SCENE_FORMAT.md: transforms.json, NeRF-synthetic or COLMAP) and how the
            run reads it; recorded in RUN/run.json for every later stage.
        out: Run folder to create or resume.
        force: Refit even when the config and scene are unchanged.
        config: The splat stage's settings.
    """
    from saaf.errors import SaafError
    from saaf.pipeline import Run
    from saaf.splat.fit import run_splat

    if not scene.path.is_dir():
        raise SaafError(scene.path, "scene folder not found")
    res = run_splat(Run.create(out, scene.spec()), config, force=force)
    s = res.summary
    test = "n/a" if s.get("test_psnr") is None else f"{s['test_psnr']:.2f} dB"
    typer.echo(
        f"splat: {s.get('n_gaussians')} Gaussians, train PSNR {s.get('train_psnr')} dB, "
        f"held-out PSNR {test} ({stage_summary(res)}) -> {res.dir}"
    )


def register(app: typer.Typer) -> None:
    add_command(app, "splat", splat)
