"""The command kit: commands whose options tyro generates from a function's signature and the config
dataclasses in it (the ground floor, beside errors and io: every layer may build its commands with it).

A command is a plain function, e.g. ``def tracks(run, /, force=False, config: Flat[TracksConfig] =
TracksConfig())``: every field of the config (and of the backend configs nested in it) becomes one option
with the field's name, its default and its docstring as help, so a setting is written once, in its config.
A pipeline stage's command is generated from its ``saaf.pipeline.Stage`` by :func:`stage_command`.
``add_command`` mounts such a function on the typer app that holds the other commands; typer only routes
``saaf NAME`` to it, tyro parses the rest. tyro's own parse errors become one ``SaafError`` (one ``error:``
line, exit 2) like every other user error, and an error naming a config's option names it as the command
line spelled it (``--tracks.min-frames`` under ``saaf fit``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import inspect
import io
import os
import re
from collections.abc import Callable, Collection, Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer
import tyro

from saaf.errors import SaafError

T = TypeVar("T")

# A config dataclass whose fields are options of the command itself (``--steps``, not ``--config.steps``);
# configs nested inside it keep their prefix (``--sam2.device``).
Flat = Annotated[T, tyro.conf.arg(name="")]
# The run folder as the first positional argument.
RunArg = Annotated[Path, tyro.conf.arg(metavar="RUN")]


_BOX = str.maketrans("", "", "│╭╮╰╯─━┃╴╶┄┈")


def add_command(
    app: typer.Typer,
    name: str,
    fn: Callable[..., Any],
    defaults: Callable[[Sequence[str]], Mapping[str, Any]] | None = None,
    renamed: str | None = None,
    prog: str | None = None,
) -> None:
    """Mount ``fn`` as ``saaf NAME``; ``defaults(args)`` may replace parameter defaults before parsing
    (``saaf fit`` takes its stage defaults from the preset named on the command line, a stage command
    from the run's recorded preset). ``renamed``: NAME is the old, hidden name of command ``renamed``,
    which it runs after one note on stderr. ``prog`` is the command line's name in help and errors
    (default ``saaf NAME``; ``saaf scene check`` for a command of a sub-app)."""
    summary = inspect.getdoc(fn).split("\n\n")[0] if fn.__doc__ else ""

    @app.command(
        name,
        help=summary,
        hidden=renamed is not None,
        add_help_option=False,
        context_settings={"allow_extra_args": True, "ignore_unknown_options": True, "help_option_names": []},
    )
    def _command(ctx: typer.Context) -> None:
        args = list(ctx.args)
        if renamed is not None:
            typer.echo(
                f"note: 'saaf {name}' is renamed 'saaf {renamed}'; the old name goes in the next release",
                err=True,
            )
        call(fn, args, prog=prog or f"saaf {renamed or name}", defaults=defaults(args) if defaults else None)


def stage_command(stage: Any, keep: Collection[str] = ()) -> Callable[..., None]:
    """The command of pipeline stage ``stage`` (a ``saaf.pipeline.Stage``): ``saaf NAME RUN [--force]``
    and one option per field of its config, running ``stage.run`` and printing ``stage.report``; unless
    ``--force``, a finished stage that one of the stages ``keep`` read is not replaced. A stage whose
    command reads more than a run folder brings its own (``stage.main``)."""
    if stage.main is not None:
        return stage.main
    config = stage.config

    def command(run: Path, /, force: bool = False, config: Any = config()) -> None:
        typer.echo(stage.report(stage.run(run, config, force=force, keep=keep)))

    reads = ", ".join(s for s in stage.upstream if s != "scene") or "the scene"
    command.__name__ = command.__qualname__ = stage.name
    command.__doc__ = (
        f"{stage.summary}\n\nWrites RUN/{stage.folder}/.\n\nArgs:\n    run: Run folder with {reads}.\n"
        f"    force: Run even when inputs and config are unchanged (and replace a stage others read).\n"
        f"    config: The {stage.name} stage's settings.\n"
    )
    command.__annotations__ = {"run": RunArg, "force": bool, "config": Flat[config], "return": None}
    return command


def call(
    fn: Callable[..., T],
    args: Sequence[str],
    prog: str,
    defaults: Mapping[str, Any] | None = None,
) -> T:
    """Parse ``args`` against ``fn``'s signature and call it; ``--help`` prints the generated help."""
    a, kw = parse(fn, args, prog, defaults)
    try:
        return fn(*a, **kw)
    except SaafError as e:
        raise as_typed(e, args) from None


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
        except SaafError as e:  # a config's own check (__post_init__) names its field, not the prefix
            raise as_typed(e, args) from None
        else:
            failed = None
    if failed:
        raise parse_error(buf.getvalue(), prog) from None
    return got["call"]


_OPTION = re.compile(r"(?<![\w.-])--([a-z0-9][\w.-]*)")


def as_typed(error: SaafError, args: Sequence[str]) -> SaafError:
    """``error`` with each option it names (``--vlm.base-url``) spelled as ``args`` gave it when they gave
    it under a prefix (``--labels.vlm.base-url`` under ``saaf fit``): a config names its own fields, the
    command line nests them."""
    typed = [a.split("=", 1)[0][2:] for a in args if a.startswith("--")]

    def spell(m: re.Match) -> str:
        name = m.group(1)
        if name in typed:
            return m.group(0)
        under = [t for t in typed if t.endswith("." + name)]
        return f"--{under[0]}" if len(under) == 1 else m.group(0)

    where, problem = _OPTION.sub(spell, error.where), _OPTION.sub(spell, error.problem)
    if (where, problem) == (error.where, error.problem):
        return error
    return SaafError(where, problem)


def prefixed(error: SaafError, prefix: str, options: Collection[str]) -> SaafError:
    """``error`` with each of a config's ``options`` it names (``--vlm.base-url``) put under ``prefix``
    (``--labels.vlm.base-url``): the spelling of a stage's option under ``saaf fit``."""

    def spell(m: re.Match) -> str:
        return f"--{prefix}.{m.group(1)}" if m.group(1) in options else m.group(0)

    where, problem = _OPTION.sub(spell, error.where), _OPTION.sub(spell, error.problem)
    if (where, problem) == (error.where, error.problem):
        return error
    return SaafError(where, problem)


def config_options(cfg: Any, prefix: str = "") -> set[str]:
    """The option spellings (without ``--``) of every field of a config dataclass and of the configs
    nested in it: ``{"min-frames", "sam2.device", ...}``; a field named after a Python keyword (``from_``)
    is spelled without its trailing underscore (``--from``)."""
    out: set[str] = set()
    for f in dataclasses.fields(cfg):
        name = prefix + f.name.rstrip("_").replace("_", "-")
        value = getattr(cfg, f.name, None)
        if dataclasses.is_dataclass(value):
            out |= config_options(value, name + ".")
        else:
            out.add(name)
    return out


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
