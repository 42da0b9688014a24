"""``SynthConfig`` and the catalogue table: the synth CLI generated from the config, Python keywords and
the config writing the same scene, and catalogue rows checked when they are read."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from saaf.errors import SaafError
from saaf.scene.synth import CATALOGUE, synthesize
from saaf.scene.synth.catalogue import CATALOGUE_FILE, BuildContext, object_spec
from saaf.scene.synth.config import SynthConfig
from test_synth import _synth_cli

TINY = {"seed": 4, "views": 2, "size": (48, 36), "supersample": 1, "points": 30}


def _content(root: Path) -> dict[str, bytes]:
    """Every file of a scene; scene.json without its timing."""
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file():
            data = p.read_bytes()
            if p.name == "scene.json":
                meta = json.loads(data)
                meta["synth"].pop("seconds")
                data = json.dumps(meta, sort_keys=True).encode()
            out[p.relative_to(root).as_posix()] = data
    return out


def test_help_lists_every_setting():
    app, runner = _synth_cli()
    res = runner.invoke(app, ["synth", "--help"])
    assert res.exit_code == 0, res.output
    for f in dataclasses.fields(SynthConfig):
        assert f"--{f.name.replace('_', '-')}" in res.output, f.name
    assert "--list-objects" in res.output and "--force" in res.output


def test_config_keywords_and_cli_write_the_same_scene(tmp_path: Path):
    names = ("red_apple", "duck")
    a = synthesize(tmp_path / "a", SynthConfig(objects=names, **TINY), progress=False)
    b = synthesize(tmp_path / "b", objects=list(names), progress=False, **TINY)
    app, runner = _synth_cli()
    args = ["synth", str(tmp_path / "c"), "--seed", "4", "--views", "2", "--size", "48x36"]
    args += ["--supersample", "1", "--points", "30", "--objects", "red_apple", "duck"]  # space-separated
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    ca, cb, cc = _content(a), _content(b), _content(tmp_path / "c")
    assert len(ca) > 6 and ca == cb == cc
    assert json.loads(ca["scene.json"])["synth"]["objects"] == list(names)
    with pytest.raises(TypeError):
        synthesize(tmp_path / "d", colour="red", progress=False)


def _row(**shape) -> dict:
    return {
        **{k: v for k, v in json.loads(CATALOGUE_FILE.read_text())[0].items() if k != "shape"},
        "shape": shape,
    }


@pytest.mark.parametrize(
    ("shape", "problem"),
    [
        ({"kind": "teapot"}, "unknown shape kind 'teapot'"),
        ({"kind": "apple", "color": [1, 0, 0]}, "radius"),  # a missing parameter
        ({"kind": "apple", "color": [1, 0, 0], "radius": 0.04, "size": 2}, "size"),  # an unknown one
        ({"kind": "sphere", "radius": 0.03, "skin": "velvet"}, "unknown skin 'velvet'"),
        (
            {
                "kind": "robosuite",
                "mesh": "can",
                "texture": "soda.png",
                "scale": 1,
                "recolor": "invert",
                "fallback": {"kind": "box", "size": [1, 1, 1], "color": [1, 1, 1], "label": [0, 0, 0]},
            },
            "unknown recolor 'invert'",
        ),  # fmt: skip
        (
            {
                "kind": "robosuite",
                "mesh": "can",
                "texture": "soda.png",
                "scale": 1,
                "fallback": {"kind": "x"},
            },
            "unknown shape kind 'x'",
        ),
    ],
)
def test_catalogue_rows_are_checked_when_read(shape: dict, problem: str):
    with pytest.raises(SaafError) as e:
        object_spec(_row(**shape))
    assert (
        e.value.where == str(CATALOGUE_FILE) and problem in e.value.problem and "red_apple" in e.value.problem
    )


def test_every_row_builds_its_stand_in():
    """Without robosuite assets every row builds (the robosuite rows fall back to their stand-in)."""
    ctx = BuildContext(robosuite=None)
    rows = json.loads(CATALOGUE_FILE.read_text())
    assert [r["name"] for r in rows] == list(CATALOGUE)
    for spec in CATALOGUE.values():
        sh = spec.make(ctx, np.random.default_rng(0))
        assert len(sh.mesh.faces) > 10 and sh.mesh.extent.min() > 0.005, spec.name
        assert sh.texture is None or sh.texture.dtype == np.uint8
    expected = {r["shape"]["mesh"] for r in rows if r["shape"]["kind"] == "robosuite"}
    assert set(ctx.fallbacks) == expected and len(expected) >= 4
