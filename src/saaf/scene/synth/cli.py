"""``saaf synth``: write a synthetic table-top scene with ground truth."""

from __future__ import annotations

from pathlib import Path

import typer

from saaf.errors import SaafError


def _parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise SaafError("--size", f"expected WIDTHxHEIGHT such as 320x240, got {text!r}") from None
    return w, h


def register(app: typer.Typer) -> None:
    """Add the ``synth`` command to ``app``."""

    @app.command("synth")
    def synth(
        out: Path | None = typer.Argument(
            None, help="Output scene folder (created; an older scene there is replaced)."
        ),
        seed: int = typer.Option(
            0, "--seed", help="Seed for object choice, placement, lighting and cameras."
        ),
        objects: str = typer.Option(
            "",
            "--objects",
            help="Comma-separated catalogue names (e.g. red_apple,green_apple,red_mug); "
            "empty draws 7 objects with two look-alike groups; --list-objects lists them.",
        ),
        views: int = typer.Option(24, "--views", help="Number of views, on three rings around the table."),
        size: str = typer.Option("320x240", "--size", help="Image size WIDTHxHEIGHT in pixels."),
        supersample: int = typer.Option(2, "--supersample", help="RGB supersampling factor (anti-aliasing)."),
        background: str = typer.Option(
            "instances",
            "--background",
            help="How table, floor and walls are written: 'instances' (own ids, kind background) or "
            "'zero' (id 0 with no scene.json entry, as scenes from other tools are).",
        ),
        list_objects: bool = typer.Option(
            False, "--list-objects", help="Print the object catalogue and exit."
        ),
    ) -> None:
        """Write a synthetic table-top scene: RGB, depth, instance maps, cameras, scene.json, queries.json."""
        from saaf.scene.synth import CATALOGUE, synthesize

        if list_objects:
            for spec in CATALOGUE.values():
                sup = ", ".join(spec.supercategories)
                typer.echo(f"{spec.name:14s} {spec.label:18s} category={spec.category:8s} ({sup})")
            return
        if out is None:
            raise SaafError("OUT", "missing output scene folder (e.g. 'saaf synth /tmp/scene')")
        names = [n.strip() for n in objects.split(",") if n.strip()] or None
        path = synthesize(
            out,
            seed=seed,
            objects=names,
            views=views,
            size=_parse_size(size),
            supersample=supersample,
            background=background,
        )
        from saaf.io import read_json

        meta = read_json(path / "scene.json")
        n_obj = sum(1 for i in meta["instances"] if i.get("kind") == "object")
        n_q = len(read_json(path / "queries.json"))
        typer.echo(
            f"wrote {path}: {views} views, {n_obj} objects, {n_q} queries, "
            f"assets: {meta['synth']['assets']}, "
            f"{meta['synth']['seconds']:.1f} s"
        )
