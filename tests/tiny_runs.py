"""Tiny scenes, the tiny fit config and an in-process CLI runner that the fit-many, serve-many, export and
splat-PLY tests share (3 objects, two of them apples, 8 views of 64x48; every stage in seconds)."""

from __future__ import annotations

import dataclasses
from pathlib import Path


def tiny_config():
    from saaf.app.presets import preset_config

    cfg = preset_config("offline", fast_mode=True)
    return dataclasses.replace(
        cfg,
        splat=dataclasses.replace(
            cfg.splat,
            steps=40,
            init_points=600,
            strategy=dataclasses.replace(cfg.splat.strategy, max_gaussians=1200),
        ),
        tracks=dataclasses.replace(cfg.tracks, min_frames=2),
        autoencoder=dataclasses.replace(cfg.autoencoder, epochs=10),
        # 40, not 20: calibration's tau comes from text and image codes (0.97 on tiny_scene seed 1 once its
        # duck's two tracks are one instance), and a 20-step field's renders stay below it (max cos 0.93).
        field=dataclasses.replace(cfg.field, steps=40),
    )


def tiny_scene(folder: Path, seed: int) -> Path:
    from saaf.scene.synth.generate import synthesize

    return synthesize(
        folder, seed=seed, objects=["red_apple", "green_apple", "duck"], views=8, size=(64, 48),
        supersample=1, points=800, progress=False,
    )  # fmt: skip


def run_cli(args: list[str], capsys) -> tuple[int, str, str]:
    """``saaf ARGS`` in this process, as the console script runs it: (exit code, stdout, stderr)."""
    import sys

    from saaf.app.cli import main

    capsys.readouterr()
    old, sys.argv = sys.argv, ["saaf", *args]
    try:
        main()
        code = 0
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else 1
    finally:
        sys.argv = old
    out, err = capsys.readouterr()
    return code, out, err
