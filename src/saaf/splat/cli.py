"""``saaf splat SCENE --out RUN``: fit Gaussians to a scene's train views."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    @app.command("splat")
    def splat(
        scene: Path = typer.Argument(..., metavar="SCENE", help="Scene folder (transforms.json or COLMAP)."),
        out: Path = typer.Option(..., "--out", "-o", help="Run folder to create or resume."),
        steps: int = typer.Option(2000, "--steps", help="Optimisation steps (one train view each)."),
        downscale: int = typer.Option(
            2, "--downscale", help="Divide image size by this (2: 160x120 for 320x240)."
        ),
        max_gaussians: int = typer.Option(20_000, "--max-gaussians", help="Cap on the number of Gaussians."),
        init_points: int = typer.Option(15_000, "--init-points", help="Gaussians to start from."),
        sh_degree: int = typer.Option(
            0, "--sh-degree", help="Spherical-harmonics degree of the colours (0..3)."
        ),
        test_every: int = typer.Option(8, "--test-every", help="Hold out every N-th view for the test PSNR."),
        backend: str = typer.Option(
            "auto", "--backend", help="Rasterizer: auto, cpu (C++), torch or gsplat."
        ),
        device: str = typer.Option("cpu", "--device", help="Torch device: cpu or cuda."),
        seed: int = typer.Option(0, "--seed", help="Random seed."),
        force: bool = typer.Option(
            False, "--force", help="Refit even when the config and scene are unchanged."
        ),
    ) -> None:
        """Fit RGB Gaussians (L1 + D-SSIM, densification) and write RUN/splat/{gaussians.ply, checkpoint.pt,
        metrics.json}; reports the held-out PSNR."""
        from saaf.errors import SaafError
        from saaf.pipeline import Run
        from saaf.splat.fit import SplatConfig, run_splat

        if not scene.is_dir():
            raise SaafError(scene, "scene folder not found")
        cfg = SplatConfig(
            steps=steps, downscale_factor=downscale, max_gaussians=max_gaussians, init_points=init_points,
            sh_degree=sh_degree, test_every=test_every, backend=backend, device=device, seed=seed,
        )  # fmt: skip
        run = Run.create(out, scene)
        res = run_splat(run, cfg, force=force)
        s = res.summary
        state = "unchanged, skipped" if res.skipped else f"{res.seconds:.1f} s"
        test = "n/a" if s.get("test_psnr") is None else f"{s['test_psnr']:.2f} dB"
        typer.echo(
            f"splat: {s.get('n_gaussians')} Gaussians, train PSNR {s.get('train_psnr')} dB, "
            f"held-out PSNR {test} ({state}) -> {res.dir}"
        )
