"""The ``saaf`` command line. Each stage package contributes its commands through ``register(app)``."""

from __future__ import annotations

import importlib
import importlib.util
import os
import sys

import typer

from saaf.errors import SaafError

app = typer.Typer(
    name="saaf",
    help="Ambiguity-aware 3D object retrieval on Gaussian Splatting (SaaF).\n\n"
    "Pipeline: synth/scene -> splat -> track -> label -> features -> autoencoder -> field "
    "-> query/chat/serve/eval. 'saaf demo' runs it all on a built-in synthetic scene.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

# Modules that define ``register(app)``; listed in pipeline order so that --help reads like the pipeline.
COMMAND_MODULES = [
    "saaf.scene.cli",
    "saaf.scene.synth.cli",
    "saaf.splat.cli",
    "saaf.track.cli",
    "saaf.label.cli",
    "saaf.encode.cli",
    "saaf.space.cli",
    "saaf.field.cli",
    "saaf.query.cli",
    "saaf.eval.cli",
    "saaf.app.commands",
]


@app.callback()
def _root() -> None:
    """Keeps ``saaf`` a command group even while only one command is registered."""


def _exists(module: str) -> bool:
    parent = module.rsplit(".", 1)[0]
    return importlib.util.find_spec(parent) is not None and importlib.util.find_spec(module) is not None


for _name in COMMAND_MODULES:
    if _exists(_name):  # a stage not built yet has no commands to list
        importlib.import_module(_name).register(app)


def main() -> None:
    """Entry point: user errors print one line and exit 2, never a traceback."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    try:
        app()
    except SaafError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)


if __name__ == "__main__":
    main()
