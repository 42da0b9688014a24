"""``ServeConfig``: the settings of ``saaf serve`` (saaf.app.server), written once, and ``read_tokens``,
which reads its ``--tokens`` file.

Kept apart from the server so that reading the command line does not import FastAPI.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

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
    """Bearer token every request but /health must carry (default $SAAF_TOKEN; beyond loopback it or
    --tokens is required). One token shared by all: its clients are told apart by address."""
    tokens: Path | None = None
    """File of bearer tokens, one a line: 'name:token', or a bare token (named 'line N'); blank lines and
    # comments skipped. Each token is a client of its own for --per-client, whatever its addresses."""
    max_loaded: int = 2
    """With a folder of runs: fields kept in memory at once (least recently used evicted)."""
    max_sessions: int = 1000
    """Dialogue sessions open at once, in all (503 beyond)."""
    per_client: int = 32
    """Dialogue sessions open at once per client: the name of its token from --tokens, else its address
    (429 beyond)."""
    per_address: int = 256
    """Dialogue sessions open at once per source address, whatever tokens they carry (429 beyond)."""
    max_body: int = 64 * 1024
    """Largest request body in bytes (413 beyond)."""


def check_config(config: ServeConfig) -> None:
    """Refuse a setting out of range, naming its option (before anything is bound or loaded)."""
    from saaf.pipeline import check_range

    check_range("--session-ttl", config.session_ttl, above=0)
    check_range("--max-sessions", config.max_sessions, 1, integer=True)
    check_range("--per-client", config.per_client, 1, integer=True)
    check_range("--per-address", config.per_address, 1, integer=True)
    check_range("--max-body", config.max_body, 1, integer=True)
    check_range("--max-loaded", config.max_loaded, 1, integer=True)
    if config.token is not None and not config.token.strip():
        raise SaafError("--token", "must not be empty")
    if config.tokens is not None:
        named = read_tokens(config.tokens)
        if config.token is not None and config.token in named.values():
            # it would be both a named client and the shared one (told apart by address): refuse
            name = next(n for n, t in named.items() if t == config.token)
            raise SaafError(
                "--token", f"is also the token {name!r} of --tokens {config.tokens}; give another"
            )


# A token's name: what logs and limits call its client (the token itself is never written anywhere).
TOKEN_NAME = re.compile(r"[A-Za-z0-9_.@-]{1,64}")


def read_tokens(path: str | Path) -> dict[str, str]:
    """The tokens of a ``--tokens`` file, by name: each line ``name:token`` (split at the first colon, so a
    token holding a colon needs a name) or a bare token, named ``line N`` by its line number; blank lines
    and lines starting with ``#`` are skipped. Errors name the file and the line, never a token."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8-sig")  # a byte-order mark (Windows editors) is dropped
    except FileNotFoundError:
        raise SaafError(path, "--tokens: file not found") from None
    except IsADirectoryError:
        raise SaafError(path, "--tokens: is a folder; give a file of tokens, one a line") from None
    except UnicodeDecodeError:
        raise SaafError(path, "--tokens: not UTF-8 text") from None
    except OSError as e:
        raise SaafError(path, f"--tokens: cannot be read ({e.strerror or e})") from None
    named: dict[str, str] = {}
    name_line: dict[str, int] = {}
    token_line: dict[str, int] = {}
    for n, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        name, sep, token = line.partition(":")
        if not sep:
            name, token = f"line {n}", line
        elif not TOKEN_NAME.fullmatch(name):
            raise SaafError(path, f"--tokens: line {n}: a name is 1-64 letters, digits or . _ - @")
        if not token or any(c.isspace() for c in token):
            raise SaafError(path, f"--tokens: line {n}: the token is empty or holds a space")
        if name in named:
            raise SaafError(
                path, f"--tokens: line {n}: the name {name!r} is used on line {name_line[name]} too"
            )
        if token in token_line:
            raise SaafError(path, f"--tokens: line {n}: the same token as line {token_line[token]}")
        named[name] = token
        name_line[name] = token_line[token] = n
    if not named:
        raise SaafError(path, "--tokens: holds no token")
    return named
