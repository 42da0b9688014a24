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
            None,
            help="Output scene folder (created; an older synthetic scene there is replaced; a folder "
            "holding other files is refused unless --force).",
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
        count: int | None = typer.Option(
            None, "--count", help="Number of objects to draw (default 7, up to 18; 25 with --extended)."
        ),
        lookalikes: int | None = typer.Option(
            None,
            "--lookalikes",
            help="Draw look-alike groups of exactly K objects of one category (e.g. 3 mugs); "
            "default: groups of 2-3.",
        ),
        extended: bool = typer.Option(
            False,
            "--extended",
            help="Also draw the extended catalogue (a third apple, can and bottle, a blue ball, "
            "lime, plum, golf ball).",
        ),
        layout: str = typer.Option(
            "spread",
            "--layout",
            help="'spread' (default) or 'clutter': objects packed touching, partly hidden behind "
            "each other from low views; 'room': --count (default 30) objects on a table, a counter "
            "with a sink, a two-board shelf and the floor, look-alike groups of 3-5 (use --views 96).",
        ),
        small: int = typer.Option(
            0, "--small", help="Shrink this many of the objects (picked by the seed) to --small-size."
        ),
        small_size: float | None = typer.Option(
            None,
            "--small-size",
            help="Metres: a shrunk object's largest bounding-box face is this squared "
            "(default 0.024: ~150-400 px in its best 320x240 view).",
        ),
        style: str = typer.Option(
            "default",
            "--style",
            help="'default' surfaces and light, or 'varied': table, floor and wall textures and a "
            "tinted light drawn from the seed (objects and placement unchanged).",
        ),
        force: bool = typer.Option(
            False,
            "--force",
            help="Write into a folder holding files synth did not write; those files are kept.",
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
                extra = " [extended]" if spec.extended else " [room]" if spec.room else ""
                typer.echo(f"{spec.name:14s} {spec.label:18s} category={spec.category:8s} ({sup}){extra}")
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
            count=count,
            lookalikes=lookalikes,
            extended=extended,
            layout=layout,
            small=small,
            **({} if small_size is None else {"small_size": small_size}),
            style=style,
            force=force,
        )
        from saaf.io import read_json

        meta = read_json(path / "scene.json")
        n_obj = sum(1 for i in meta["instances"] if i.get("kind") == "object")
        n_q = len(read_json(path / "queries.json"))
        if layout == "room":
            from saaf.scene.synth.room import describe

            typer.echo(f"room: {describe(path)}")
        typer.echo(
            f"wrote {path}: {views} views, {n_obj} objects, {n_q} queries, "
            f"assets: {meta['synth']['assets']}, "
            f"{meta['synth']['seconds']:.1f} s"
        )
