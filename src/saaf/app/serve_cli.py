"""``saaf serve``: the JSON HTTP API on a trained language field (saaf.app.server).

Registered by the app layer, not by saaf.query.cli, so that the query layer never imports the server
above it (the server is the app layer's).
"""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    """Add the ``serve`` command to ``app``."""

    @app.command("serve")
    def serve_cmd(
        run: Path = typer.Argument(
            ..., help="Run folder with a trained field, or a folder of runs (saaf fit-many --out) to serve."
        ),
        port: int = typer.Option(8000, help="TCP port to listen on."),
        host: str = typer.Option("127.0.0.1", help="Interface to bind (0.0.0.0 for all)."),
        field: str = typer.Option("field", help="Run sub-folder of the language field."),
        autoencoder: str = typer.Option("autoencoder", help="Run sub-folder of the feature space."),
        session_ttl: float = typer.Option(600.0, help="Seconds an unused dialogue session is kept."),
        token: str = typer.Option(
            None,
            help="Bearer token every request must carry (default $SAAF_TOKEN; required beyond loopback).",
        ),
        max_loaded: int = typer.Option(
            2, help="With a folder of runs: fields kept in memory at once (least recently used evicted)."
        ),
    ) -> None:
        """Serve the JSON HTTP API (POST /query, POST /clarify, GET /views/{i}.png, /docs, /openapi.json).

        Given a folder of runs: GET /scenes, POST /scenes/{id}/query, POST /scenes/{id}/clarify and
        GET /scenes/{id}/views/{i}.png for every run under it, each loaded on its first request."""
        from saaf.app.server import RunCache, bind_socket, resolve_token, serve, serve_runs
        from saaf.pipeline import check_range
        from saaf.query.cli import _load, _simulated_note

        # Every option is checked, and the port bound, before anything is loaded or printed.
        check_range("--session-ttl", session_ttl, above=0)
        token = resolve_token(host, token)
        if run.is_dir() and not (run / "run.json").exists():  # a folder of runs
            runs = RunCache(run, max_loaded=max_loaded, field=field, autoencoder=autoencoder)
            sock = bind_socket(host, port)
            typer.echo(f"serving {len(runs.runs())} runs under {run} (at most {max_loaded} loaded)", err=True)
            serve_runs(runs, host=host, port=port, session_ttl=session_ttl, token=token, sock=sock)
            return
        sock = bind_socket(host, port)
        lf = _load(run, field, autoencoder)
        _simulated_note(lf)
        serve(lf, host=host, port=port, session_ttl=session_ttl, token=token, sock=sock)
