"""``ServeConfig``: the settings of ``saaf serve`` (saaf.app.server), written once.

Kept apart from the server so that reading the command line does not import FastAPI.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from saaf.cli_kit import Flat
from saaf.errors import SaafError
from saaf.query.config import QueryConfig


@dataclass(frozen=True)
class ServeConfig:
    """The settings of ``saaf serve``: its options are generated from these fields, and the app
    factories and ``serve``/``serve_runs`` take them (a config, or single fields as keywords)."""

    port: int = 8000
    """TCP port to listen on."""
    host: str = "127.0.0.1"
    """Interface to bind (0.0.0.0 for all; beyond loopback a token is required)."""
    query: Flat[QueryConfig] = field(default_factory=QueryConfig)
    """How the runs are queried (field, autoencoder, decision, retrieval)."""
    session_ttl: float = 600.0
    """Seconds an unused dialogue session is kept."""
    token: str | None = None
    """Bearer token every request but /health must carry (default $SAAF_TOKEN; required beyond
    loopback)."""
    max_loaded: int = 2
    """With a folder of runs: fields kept in memory at once (least recently used evicted)."""
    max_sessions: int = 1000
    """Dialogue sessions open at once, in all (503 beyond)."""
    per_client: int = 32
    """Dialogue sessions open at once per client address (429 beyond)."""
    max_body: int = 64 * 1024
    """Largest request body in bytes (413 beyond)."""


def check_config(config: ServeConfig) -> None:
    """Refuse a setting out of range, naming its option (before anything is bound or loaded)."""
    from saaf.pipeline import check_range

    check_range("--session-ttl", config.session_ttl, above=0)
    check_range("--max-sessions", config.max_sessions, 1, integer=True)
    check_range("--per-client", config.per_client, 1, integer=True)
    check_range("--max-body", config.max_body, 1, integer=True)
    check_range("--max-loaded", config.max_loaded, 1, integer=True)
    if config.token is not None and not config.token.strip():
        raise SaafError("--token", "must not be empty")
