"""Commands whose options tyro generates from a function's signature and the config dataclasses in it.

A stage command is a plain function, e.g. ``def track(run, /, force=False, config: Flat[TrackConfig] =
TrackConfig())``: every field of the config (and of the backend configs nested in it) becomes one option
with the field's name, its default and its docstring as help, so a setting is written once, in its config.
``add_command`` mounts such a function on the typer app that holds the other commands; typer only routes
``saaf NAME`` to it, tyro parses the rest. tyro's own parse errors become one ``SaafError`` (one ``error:``
line, exit 2) like every other user error.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import inspect
import io
import os
import re
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer
import tyro

from saaf.errors import SaafError
from saaf.scene.load import SceneSpec

T = TypeVar("T")

# A config dataclass whose fields are options of the command itself (``--steps``, not ``--config.steps``);
# configs nested inside it keep their prefix (``--sam2.device``).
Flat = Annotated[T, tyro.conf.arg(name="")]
# The run folder as the first positional argument.
RunArg = Annotated[Path, tyro.conf.arg(metavar="RUN")]


@dataclasses.dataclass(frozen=True)
class SceneArgs(SceneSpec):
    """The scene options of ``saaf splat`` and ``saaf fit``: SceneSpec with the folder as the first
    positional argument (SCENE) and the other fields as --format, --background, --test-every,
    --downscale; their help is SceneSpec's."""

    path: Annotated[Path, tyro.conf.arg(metavar="SCENE"), tyro.conf.Positional]

    def spec(self) -> SceneSpec:
        return SceneSpec(**{f.name: getattr(self, f.name) for f in dataclasses.fields(SceneSpec)})


_BOX = str.maketrans("", "", "│╭╮╰╯─━┃╴╶┄┈")


def add_command(
    app: typer.Typer,
    name: str,
    fn: Callable[..., Any],
    defaults: Callable[[Sequence[str]], Mapping[str, Any]] | None = None,
) -> None:
    """Mount ``fn`` as ``saaf NAME``; ``defaults(args)`` may replace parameter defaults before parsing
    (``saaf fit`` takes its stage defaults from the preset named on the command line)."""
    summary = inspect.getdoc(fn).split("\n\n")[0] if fn.__doc__ else ""

    @app.command(
        name,
        help=summary,
        add_help_option=False,
        context_settings={"allow_extra_args": True, "ignore_unknown_options": True, "help_option_names": []},
    )
    def _command(ctx: typer.Context) -> None:
        args = list(ctx.args)
        call(fn, args, prog=f"saaf {name}", defaults=defaults(args) if defaults else None)


def call(
    fn: Callable[..., T],
    args: Sequence[str],
    prog: str,
    defaults: Mapping[str, Any] | None = None,
) -> T:
    """Parse ``args`` against ``fn``'s signature and call it; ``--help`` prints the generated help."""
    a, kw = parse(fn, args, prog, defaults)
    return fn(*a, **kw)


def parse(
    fn: Callable[..., Any],
    args: Sequence[str],
    prog: str,
    defaults: Mapping[str, Any] | None = None,
) -> tuple[tuple[Any, ...], dict[str, Any]]:
    """The positional and keyword arguments that ``args`` give ``fn`` (without calling it).

    Parsing is separated from the call so that a parse error can be captured and reworded without
    capturing what the command itself prints.
    """
    got: dict[str, Any] = {}

    @functools.wraps(fn)
    def capture(*a: Any, **kw: Any) -> None:
        got["call"] = (a, kw)

    if defaults:
        sig = inspect.signature(fn)
        unknown = set(defaults) - set(sig.parameters)
        if unknown:
            raise ValueError(f"{fn.__name__} has no parameter(s) {sorted(unknown)}")
        params = [p.replace(default=defaults.get(p.name, p.default)) for p in sig.parameters.values()]
        capture.__signature__ = sig.replace(parameters=params)  # type: ignore[attr-defined]

    args = list(args)
    if "-h" in args or "--help" in args:
        try:
            tyro.cli(capture, args=args, prog=prog)
        except SystemExit as e:
            if e.code:
                raise
        raise typer.Exit(0)
    buf = io.StringIO()
    with _wide_console(), contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
        try:
            tyro.cli(capture, args=args, prog=prog)
        except SystemExit as e:
            failed = e.code
        else:
            failed = None
    if failed:
        raise parse_error(buf.getvalue(), prog) from None
    return got["call"]


@contextlib.contextmanager
def _wide_console():
    """A wide console while tyro renders an error, so that its message is not wrapped mid-sentence."""
    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = "1000"
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = old


def parse_error(text: str, prog: str) -> SaafError:
    """tyro's error box (title, separator lines, message) as one ``SaafError`` naming the option."""
    lines = [ln.translate(_BOX).strip() for ln in text.splitlines()]
    lines = [ln for ln in lines if ln and not set(ln) <= {"-"}]
    title, body = (lines[0], lines[1:]) if lines else ("parse error", [])
    end = next((k for k, ln in enumerate(body) if ln.startswith("For full helptext")), len(body))
    body = body[:end]
    if title == "Required options":
        # Lines such as "-o PATH, --out PATH" or "RUN": the long name of each missing argument.
        names = [ln.split(", ")[-1].split()[0] for ln in body]
        missing = [n for n in names if n.startswith("-") or n.isupper()]
        return SaafError(prog, f"missing {', '.join(missing) or 'required arguments'} (see {prog} --help)")
    first = body[0] if body else title
    if first.startswith("Unrecognized options:"):
        tokens = first.split(":", 1)[1].replace(",", " ").split()
        where = tokens[0] if tokens else prog
        problem = "unknown option" if where.startswith("-") else "unexpected argument"
        if "Perhaps you meant:" in body:
            near = [ln.split()[0] for ln in body[body.index("Perhaps you meant:") + 1 :] if ln[:2] == "--"]
            if near:
                problem += f"; did you mean {' or '.join(dict.fromkeys(near))}?"
        return SaafError(where, f"{problem} (see {prog} --help)")
    m = re.search(r"(--[\w.-]+)", first)
    where = m.group(1) if m else prog
    problem = re.sub(r"^Error parsing [^:]+:\s*", "", first)
    return SaafError(where, problem)


def stage_summary(res: Any) -> str:
    """``"unchanged, skipped"`` or ``"12.3 s"`` for a StageResult (what every stage command prints)."""
    return "unchanged, skipped" if res.skipped else f"{res.seconds:.1f} s"


def report_stage(res: Any, head: str, figures: str, simulated: str) -> None:
    """Print a stage command's one line ``HEAD (SIMULATED ...): FIGURES -> FOLDER (TIME)``; the SIMULATED
    note (``simulated`` says what was simulated) only when the stage's summary says it simulated."""
    tag = f" (SIMULATED {simulated})" if res.summary.get("simulated") else ""
    typer.echo(f"{head}{tag}: {figures} -> {res.dir} ({stage_summary(res)})")
