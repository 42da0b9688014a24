"""``saaf scene info`` and ``saaf scene check`` (tyro commands of the command kit), and ``SceneArgs``:
the scene options of the commands that read a scene folder (``saaf splat``, ``saaf fit``)."""

from __future__ import annotations

import dataclasses
from collections import Counter
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
import tyro
from rich.console import Console
from rich.table import Table

from saaf.cli_kit import Flat, add_command
from saaf.errors import SaafError
from saaf.scene.load import SceneSpec

# The scene folder as the first positional argument.
SceneArg = Annotated[Path, tyro.conf.arg(metavar="SCENE"), tyro.conf.Positional]


@dataclasses.dataclass(frozen=True)
class SceneArgs(SceneSpec):
    """The scene options of ``saaf splat`` and ``saaf fit``: SceneSpec with the folder as the first
    positional argument (SCENE) and the other fields as --format, --background, --test-every,
    --downscale; their help is SceneSpec's."""

    path: SceneArg

    def spec(self) -> SceneSpec:
        return SceneSpec(**{f.name: getattr(self, f.name) for f in dataclasses.fields(SceneSpec)})


@dataclasses.dataclass(frozen=True)
class CheckConfig:
    """Settings of ``saaf scene check``.

    Attributes:
        min_consistency: Exit 1 when fewer object pixels than this reproject onto their id.
        neighbours: Nearest views (by camera centre) each view is tested on.
        tolerance: Depth-test tolerance in metres.
        rel_tolerance: Depth-test tolerance relative to depth.
        pairs: Print the consistency of every view pair.
    """

    min_consistency: float = 0.9
    neighbours: int = 2
    tolerance: float = 0.02
    rel_tolerance: float = 0.01
    pairs: bool = False

    def __post_init__(self) -> None:
        # A negative count once skipped the reprojection test and exited 0: every bad value is refused.
        if not 0 <= self.min_consistency <= 1:
            raise SaafError("--min-consistency", f"must be between 0 and 1, got {self.min_consistency}")
        if self.neighbours < 1:
            raise SaafError("--neighbours", f"must be a whole number >= 1, got {self.neighbours}")
        for option, value in (("--tolerance", self.tolerance), ("--rel-tolerance", self.rel_tolerance)):
            if not np.isfinite(value) or value < 0:
                raise SaafError(option, f"must be a finite number >= 0, got {value}")


scene_app = typer.Typer(
    help="Inspect and validate scene folders (transforms.json, NeRF-synthetic, COLMAP).", no_args_is_help=True
)


def register(app: typer.Typer) -> None:
    add_command(scene_app, "info", info, prog="saaf scene info")
    add_command(scene_app, "check", check, prog="saaf scene check")
    app.add_typer(scene_app, name="scene")


def _fmt_intrinsics(cams) -> str:
    keys = Counter((round(c.fx, 4), round(c.fy, 4), round(c.cx, 4), round(c.cy, 4)) for c in cams)
    if len(keys) == 1:
        fx, fy, cx, cy = next(iter(keys))
        return f"fx {fx:g}  fy {fy:g}  cx {cx:g}  cy {cy:g}"
    return f"{len(keys)} distinct (per frame)"


def info(scene_path: SceneArg, /, test_every: int = 8) -> None:
    """Print a summary: format, frames, image size, intrinsics, depth/instances, split, objects, queries.

    Args:
        scene_path: Scene folder (or a transforms .json file).
        test_every: Hold out every N-th view for the split counts.
    """
    from saaf.scene.load import load_scene

    if test_every < 0:  # as SceneSpec: 0 holds out nothing, a negative count is a mistake
        raise SaafError("--test-every", f"must be a whole number >= 0, got {test_every}")

    scene = load_scene(scene_path)
    cams = [f.camera for f in scene.frames]
    sizes = Counter((c.width, c.height) for c in cams)
    train, test = scene.split(test_every)
    n = len(scene.frames)
    n_depth = sum(f.depth_path is not None for f in scene.frames)
    n_inst = sum(f.instance_path is not None for f in scene.frames)
    distorted = sum(bool(np.any(c.dist != 0)) for c in cams)
    split_src = "split files" if "split" in scene.extra else f"every {test_every}th view held out"

    t = Table(title=f"scene {scene.root}", show_header=False)
    t.add_column("key", style="bold")
    t.add_column("value")
    t.add_row("format", scene.source_format)
    t.add_row("frames", str(n))
    t.add_row(
        "size", ", ".join(f"{w}x{h} ({k})" if len(sizes) > 1 else f"{w}x{h}" for (w, h), k in sizes.items())
    )
    t.add_row("intrinsics", _fmt_intrinsics(cams))
    t.add_row("distortion", f"{distorted} of {n} views" if distorted else "none")
    t.add_row("depth", f"{n_depth} of {n} views (unit {scene.depth_unit_scale:g} m)" if n_depth else "none")
    t.add_row("instance maps", f"{n_inst} of {n} views" if n_inst else "none")
    t.add_row("split", f"train {len(train)}, test {len(test)} ({split_src})")
    pts = 0 if scene.points_xyz is None else len(scene.points_xyz)
    t.add_row("sparse points", str(pts) if pts else "none")
    n_amb = sum(q.ambiguous for q in scene.queries)
    t.add_row("queries", f"{len(scene.queries)} ({n_amb} ambiguous)" if scene.queries else "none")
    console = Console()
    console.print(t)
    if scene.instances:
        it = Table(
            title=f"{len(scene.objects)} objects, {len(scene.instances) - len(scene.objects)} background"
        )
        for col in ("id", "label", "category", "supercategories", "kind"):
            it.add_column(col)
        for i in scene.instances:
            it.add_row(str(i.id), i.label, i.category, ", ".join(i.supercategories), i.kind)
        console.print(it)


def check(scene_path: SceneArg, /, config: Flat[CheckConfig] = CheckConfig()) -> None:
    """Validate a scene: files, sizes, poses, and reprojection consistency of depth and instance maps.

    Checks that every file exists, sizes match the intrinsics and poses are rotations; where depth and
    instance maps exist, object pixels reprojected into neighbouring views must land on the same id.

    Exit 0 when valid, 2 on a structural problem, 1 when the consistency is below --min-consistency.

    Args:
        scene_path: Scene folder (or a transforms .json file).
        config: What is checked and how strictly.
    """
    from saaf.scene.check import check_scene
    from saaf.scene.load import load_scene

    min_consistency, pairs = config.min_consistency, config.pairs
    scene = load_scene(scene_path)
    report = check_scene(
        scene,
        neighbours=config.neighbours,
        abs_tol=config.tolerance,
        rel_tol=config.rel_tolerance,
        progress=True,
    )
    err = report.error()
    if err is not None:
        raise err
    typer.echo(f"structure: ok ({report.frames} frames, {scene.source_format})")
    from saaf.scene.limits import memory_note

    typer.echo(f"note: {memory_note(scene)}")
    for n in report.notes:
        typer.echo(f"note: {n}")
    for w in report.warnings:
        typer.echo(f"warning: {w}")
    c = report.consistency
    if c is None:
        typer.echo("reprojection: not checked (needs depth and instance maps in at least two views)")
        return
    if pairs:
        t = Table("view a", "view b", "pixels", "same id", "in front of b's depth")
        for p in report.pairs:
            frac = f"{100 * p.fraction:.2f} %" if p.checked else "-"
            t.add_row(str(p.a), str(p.b), str(p.checked), frac, str(p.violations))
        Console().print(t)
    worst = min((p for p in report.pairs if p.checked), key=lambda p: p.fraction, default=None)
    worst_txt = f", worst pair {worst.a}->{worst.b} {100 * worst.fraction:.2f} %" if worst else ""
    typer.echo(
        f"reprojection: {100 * c:.2f} % of {report.checked_pixels} object pixels keep their instance id "
        f"({len(report.pairs)} view pairs, {report.violations} in front of the other view's depth{worst_txt})"
    )
    if c < min_consistency:
        typer.echo(
            f"error: {scene.root}: reprojection consistency {100 * c:.2f} % is below "
            f"--min-consistency {100 * min_consistency:.2f} %",
            err=True,
        )
        raise typer.Exit(1)
