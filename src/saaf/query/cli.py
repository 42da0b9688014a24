"""``saaf query`` and ``saaf chat`` on a trained language field (``saaf serve`` is the app layer's:
saaf.app.serve_cli)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import typer

from saaf.errors import SaafError


def _load(run: Path, field: str, autoencoder: str, decision: str = "fused"):
    from saaf.query.ambiguity import DECISIONS
    from saaf.query.field import LanguageField

    if decision not in DECISIONS:
        raise SaafError("--decision", f"{decision!r}: choose one of {', '.join(DECISIONS)}")
    lf = LanguageField.load(run, field=field, autoencoder=autoencoder)
    lf.decision = decision
    return lf


DECISION_HELP = (
    "Ambiguity decision: 'fused' (the space's scorer and the label bank's witness together) or "
    "'scorer' (the space's scorer alone, the paper's test)."
)


def _simulated_note(lf) -> None:
    if getattr(lf.encoder, "simulated", False):
        typer.echo(
            "note: offline preset — the image encoder is simulated from ground truth, not recognition.",
            err=True,
        )


def _describe(res) -> str:
    lines = [
        f"query: {res.text!r}  norm={res.norm:.3f}  ambiguity={res.score:.3f}  ambiguous={res.ambiguous}"
    ]
    for k, c in enumerate(res.candidates, 1):
        lines.append(f"  {k}. track {c.track_id}: {c.label}  (cos {c.score:.3f})")
    if res.box is not None:
        lo, hi = res.box
        lines.append(f"  box min {np.round(lo, 4).tolist()} max {np.round(hi, 4).tolist()}")
        lines.append(f"  centroid {np.round(res.centroid, 4).tolist()}  gaussians {len(res.gaussians)}")
    if res.mask is not None:
        lines.append(f"  mask: {int(res.mask.sum())} pixels in view {res.view}")
    lines.append("  ms: " + ", ".join(f"{k} {v:.1f}" for k, v in res.timings.items()))
    return "\n".join(lines)


def register(app: typer.Typer) -> None:
    @app.command("query")
    def query_cmd(
        run: Path = typer.Argument(..., help="Run folder with a trained field."),
        text: str = typer.Argument(..., help="The object query, e.g. 'the green apple'."),
        view: int = typer.Option(None, help="Scene view index to compute the mask in."),
        as_json: bool = typer.Option(False, "--json", help="Print the result as JSON (mask as RLE)."),
        out: Path = typer.Option(None, help="Write the mask overlaid on the rendered view to this PNG."),
        field: str = typer.Option("field", help="Run sub-folder of the language field."),
        autoencoder: str = typer.Option("autoencoder", help="Run sub-folder of the feature space."),
        decision: str = typer.Option("fused", help=DECISION_HELP),
    ) -> None:
        """Answer one query: ambiguity, candidates, and for a specific query its mask and 3D box."""
        from saaf.features.text_cache import check_texts
        from saaf.io import write_png

        check_texts([text])  # before anything is loaded or printed
        if out is not None and view is None:
            raise SaafError("--out", "needs --view to know which view to draw the mask in")
        if out is not None and out.is_dir():
            raise SaafError(out, "is a folder; --out names the PNG file to write")
        lf = _load(run, field, autoencoder, decision)
        res = lf.query(text, view=view)
        if out is not None:
            write_png(out, lf.overlay(view, res.mask))
        if as_json:
            typer.echo(json.dumps(res.to_dict(mask="rle")))
        else:
            typer.echo(_describe(res))
            if out is not None:
                typer.echo(f"  wrote {out}")
        _simulated_note(lf)  # after the answer: a later error line must not follow a note

    @app.command("chat")
    def chat_cmd(
        run: Path = typer.Argument(..., help="Run folder with a trained field."),
        view: int = typer.Option(0, help="Scene view index to draw masks in."),
        out: Path = typer.Option(None, help="Folder for mask PNGs (one per answer)."),
        field: str = typer.Option("field", help="Run sub-folder of the language field."),
        autoencoder: str = typer.Option("autoencoder", help="Run sub-folder of the feature space."),
        history: Path = typer.Option(
            Path("~/.saaf_chat_history"), help="Readline history file (up-arrow recalls earlier queries)."
        ),
        decision: str = typer.Option("fused", help=DECISION_HELP),
    ) -> None:
        """Interactive queries with clarification: ask for an object; an ambiguous one gets a question."""
        import readline

        from saaf.features.text_cache import check_texts
        from saaf.io import write_png
        from saaf.query.dialogue import Dialogue

        hist = history.expanduser()
        if hist.exists() and not hist.is_file():
            raise SaafError(history, "is not a file; --history names the readline history file")
        if out is not None and Path(out).exists() and not Path(out).is_dir():
            raise SaafError(out, "is a file; --out names the folder for mask PNGs")
        lf = _load(run, field, autoencoder, decision)
        if not 0 <= view < len(lf.scene.frames):  # else only the first answer would find out
            raise SaafError(
                "--view", f"view {view} out of range; the scene has views 0..{len(lf.scene.frames) - 1}"
            )
        if hist.exists():
            try:
                readline.read_history_file(hist)
            except OSError as e:
                raise SaafError(history, f"unreadable history file ({e.strerror or e})") from None
        # Lines are added by hand so that piped (non-terminal) sessions are kept in the history too.
        readline.set_auto_history(False)
        dialogue = Dialogue(lf, view=view)
        sim = (
            "; the image encoder is simulated from ground truth"
            if getattr(lf.encoder, "simulated", False)
            else ""
        )
        typer.echo(f"saaf chat on {run} (view {view}{sim}); empty line or Ctrl-D quits.")
        n = 0
        bad_input = False
        try:
            while True:
                try:
                    line = input("you> ").strip()
                except EOFError:
                    break
                except UnicodeDecodeError:
                    raise SaafError("stdin", "the input is not UTF-8 text") from None
                check_texts([line])
                if not line:
                    break
                readline.add_history(line)
                turn = dialogue.say(line)
                typer.echo(f"saaf> {turn.text}")
                if turn.kind == "answer" and turn.result is not None:
                    typer.echo(_describe(turn.result))
                    if out is not None:
                        n += 1
                        path = Path(out) / f"answer_{n:03d}.png"
                        write_png(path, lf.overlay(view, turn.result.mask))
                        typer.echo(f"  wrote {path}")
        except SaafError:
            bad_input = True  # a bad input line leaves the history file as it was
            raise
        finally:
            if not bad_input:
                hist.parent.mkdir(parents=True, exist_ok=True)
                readline.write_history_file(hist)
