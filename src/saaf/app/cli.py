"""The ``saaf`` command line: one command per pipeline stage, generated from its ``Stage``
(``saaf.cli_kit.stage_command``), and the commands of the modules that define ``register(app)``."""

from __future__ import annotations

import importlib
import importlib.util
import sys

import typer

try:  # typer vendors its own click; its usage errors are these classes
    from typer._click.exceptions import ClickException, NoArgsIsHelpError
except ImportError:  # an older typer on the real click
    from click.exceptions import ClickException, NoArgsIsHelpError

from saaf import threads as thread_policy
from saaf.errors import SaafError

app = typer.Typer(
    name="saaf",
    help="Ambiguity-aware 3D object retrieval on Gaussian Splatting (SaaF).\n\n"
    "Pipeline: synth/scene -> splat -> tracks -> labels -> features -> autoencoder -> calibration -> field "
    "-> query/chat/serve/eval. 'saaf demo' runs it all on a built-in synthetic scene.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

# Modules that define ``register(app)``, before and after the stage commands, so that --help reads like the
# pipeline.
BEFORE_STAGES = ["saaf.scene.cli", "saaf.scene.synth.cli"]
COMMAND_MODULES = [
    "saaf.autoencoder.cli",
    "saaf.field.export",
    "saaf.query.cli",
    "saaf.app.serve_cli",
    "saaf.eval.cli",
    "saaf.app.viewer",
    "saaf.app.commands",
    "saaf.app.fleet",
]


@app.callback()
def _root(
    threads: int | None = typer.Option(
        None,
        "--threads",
        help="Threads for torch and the C++ rasterizer (0 = every usable CPU); default $SAAF_THREADS, "
        "else 1, the measured safe choice on a shared machine (saaf.threads).",
    ),
) -> None:
    """Keeps ``saaf`` a command group even while only one command is registered."""
    if threads is not None:
        thread_policy.apply(threads)


def _exists(module: str) -> bool:
    parent = module.rsplit(".", 1)[0]
    return importlib.util.find_spec(parent) is not None and importlib.util.find_spec(module) is not None


def _register_stages() -> None:
    from saaf.app.presets import stage_defaults
    from saaf.app.stages import NAMES, RENAMED, STAGES
    from saaf.cli_kit import add_command, stage_command

    for stage in STAGES:
        # Unless --force, a stage command replaces no stage that a later stage of the run read.
        command = stage_command(stage, keep=NAMES)
        defaults = stage_defaults(stage.name, "--out" if stage.main is not None else None)
        add_command(app, stage.name, command, defaults=defaults)
        for old, new in RENAMED.items():
            if new == stage.name:
                add_command(app, old, command, defaults=defaults, renamed=new)


for _name in BEFORE_STAGES:
    importlib.import_module(_name).register(app)
_register_stages()
for _name in COMMAND_MODULES:
    if _exists(_name):  # a stage not built yet has no commands to list
        importlib.import_module(_name).register(app)


def main() -> None:
    """Entry point: user errors print one line and exit 2, never a traceback."""
    try:
        # Before any parallel work: torch's inter-op pool can be sized only then (--threads resizes the rest).
        thread_policy.apply()
        code = app(standalone_mode=False)  # click's usage errors come here instead of a boxed message
    except NoArgsIsHelpError as e:  # plain 'saaf': the help, as before
        if e.ctx is not None:
            print(e.ctx.get_help(), file=sys.stderr)
        sys.exit(2)
    except ClickException as e:  # a bad option value or an unknown command: one line like the rest
        print(f"error: {' '.join(e.format_message().split())}", file=sys.stderr)
        sys.exit(2)
    except SaafError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except (KeyboardInterrupt, typer.Abort):
        print("interrupted", file=sys.stderr)
        sys.exit(130)
    sys.exit(code if isinstance(code, int) else 0)


if __name__ == "__main__":
    main()
