"""``saaf serve``: a JSON HTTP API for robots on top of a language field (FastAPI).

POST /query {text, view?} answers a query; an ambiguous one opens a dialogue session and returns its id and
a clarification question. POST /clarify {session_id, reply} narrows the pending query of a session.
GET /views/{i}.png?track_id=... renders view i with that track's mask. GET /health is open to anyone.

Readiness: ``serve`` opens the port at once and loads the field (and builds the rasterizer) in a
background thread (:class:`Readiness`). Until it can answer queries, GET /health answers HTTP 503
``{"status": "loading"}`` (a load balancer's or Kubernetes' readiness probe keeps traffic away; a liveness
probe should wait for it with a startup probe) and every scene route answers 503 with ``Retry-After``;
then /health answers 200 ``{"status": "ok"}``. A field that cannot be loaded is ``"failed"`` (503, the
reason without server paths) and stops ``saaf serve`` with its error line (exit 2).

Hardening (each limit is stated in the OpenAPI schema, so that clients and fuzzers can rely on it):
- bodies are counted as they are read, chunked ones too, and refused past ``max_body`` bytes (413);
- every validation error is a 422 with ``{"detail": [{"loc", "msg", "type"}]}`` that never echoes the
  input (undecodable text, lone surrogates and 1e400 used to break the error response itself: HTTP 500);
- a session exists only while an ambiguous query awaits its reply (it closes with the answer). Its
  client is the name of the token it came with when that token is from ``tokens`` (a file, one token a
  line; :func:`saaf.app.serve_config.read_tokens`), else its address (no token, or the one shared
  ``token``). At most ``per_client`` sessions per client and ``per_address`` per source address,
  whatever their tokens (429 beyond, with ``Retry-After``): robots behind one NAT with a token each get
  ``per_client`` each (up to ``per_address`` for the NAT's address), and one token used from 40
  addresses gets ``per_client`` in all. ``max_sessions`` bounds them in all; when all are open, a client
  holding at least two fewer than the busiest client takes the place of that client's least recently
  used session (a fair share of ``max_sessions`` per client), and only when no client holds two more
  than the asker is the asker refused (503, ``Retry-After``); a client's own traffic never ends its own
  dialogues;
- with a ``token`` or ``tokens`` every request but /health needs ``Authorization: Bearer <token>``
  (401). The presented token is compared with every known one in constant time (its SHA-256 against
  each, no early exit); tokens are never logged or echoed (errors about the file name its lines).
  ``serve`` refuses to bind beyond loopback without one;
- no response names a server path: errors from loading name files relative to their run folder, any
  other absolute path by its file name, and an unexpected error by its type only.
"""

import dataclasses
import gc
import hashlib
import io
import ipaddress
import logging
import math
import os
import pathlib
import re
import secrets
import socket
import threading
import time
import weakref
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Depends, FastAPI, HTTPException, Path, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, field_validator

from saaf.app.serve_config import ServeConfig, check_config, read_tokens
from saaf.errors import SaafError
from saaf.pipeline import Run
from saaf.query.config import QueryConfig
from saaf.query.dialogue import Dialogue, Turn
from saaf.query.field import LanguageField

log = logging.getLogger("saaf.server")

MAX_TEXT = 1000
SESSION_ID_PATTERN = r"^[0-9a-f]{32}$"  # secrets.token_hex(16)
# A text must hold a character that Python's str.strip() keeps (the dialogue strips with it). The class
# lists those whitespace characters instead of writing \S, whose set differs between Python's re (which
# counts \x1c-\x1f and \x85) and the ECMA-262 regexes of JSON Schema clients (which count \ufeff): the
# fuzzer sent "\x85" as valid and got a 422. Listed, it means the same in both engines.
TEXT_PATTERN = r"[^\t-\r\x1c-\x20\x85\xa0\u1680\u2000-\u200a\u2028\u2029\u202f\u205f\u3000]"


def _config(config: ServeConfig | None, settings: dict[str, Any]) -> ServeConfig:
    return dataclasses.replace(config or ServeConfig(), **settings)


# ---- schema of requests and responses --------------------------------------------------------------
class ErrorBody(BaseModel):
    """Every error but a validation error: one line saying what is wrong."""

    detail: str


class ValidationItem(BaseModel):
    loc: list[str | int]
    msg: str
    type: str


class ValidationBody(BaseModel):
    """A 422: what failed validation, where (the input itself is never echoed)."""

    detail: list[ValidationItem]


class CandidateOut(BaseModel):
    number: int = Field(..., description="1-based; a /clarify reply may name it ('2').")
    track_id: int
    label: str
    score: float


class MaskRLE(BaseModel):
    size: list[int] = Field(..., description="[height, width]")
    order: Literal["row-major"]
    counts: list[int] = Field(..., description="Alternating run lengths, starting with a run of False.")


class InstanceOut(BaseModel):
    track_id: int
    label: str
    num_gaussians: int
    box: list[list[float]] | None = None
    centroid: list[float] | None = None
    mask: MaskRLE | None = None


class TurnOut(BaseModel):
    """The system's turn. Result fields are null when the turn carries no query result. ``answer_kind``,
    ``parse``, ``head``, ``relation``, ``anchor``, ``instances`` and ``count`` are the query model's
    (saaf.query.compose; docs/QUERIES.md): null on a reply's turn."""

    session_id: str | None = Field(..., description="Set while a dialogue is open (ambiguous queries).")
    kind: Literal["answer", "question", "none"]
    message: str
    question: str | None
    candidates: list[CandidateOut]
    text: str | None = None
    view: int | None = None
    ambiguous: bool | None = None
    norm: float | None = None
    score: float | None = None
    track_id: int | None = None
    box: list[list[float]] | None = Field(None, description="[[xmin, ymin, zmin], [xmax, ymax, zmax]]")
    centroid: list[float] | None = None
    num_gaussians: int | None = None
    timings_ms: dict[str, float] | None = None
    mask: MaskRLE | None = None
    mask_png: str | None = Field(None, description="Path of the view with this answer's mask.")
    answer_kind: Literal["answer", "set", "count", "question", "none", "absent"] | None = None
    absent: bool | None = Field(None, description="True: nothing the query names is in the scene.")
    head: str | None = None
    relation: str | None = None
    anchor: str | None = None
    parse: dict[str, Any] | None = Field(None, description="The parse (saaf.query.parse.PARSE_SCHEMA).")
    about: str | None = Field(None, description="A question's subject: 'head' or the anchor phrase.")
    count: int | None = None
    instances: list[InstanceOut] | None = None


STATUS_DESCRIPTION = (
    "'ok' (HTTP 200) once queries can be answered; 'loading' (HTTP 503, with Retry-After) while the field "
    "loads in the background; 'failed' (HTTP 503) when it could not be loaded, with the reason in detail."
)


class HealthOut(BaseModel):
    status: Literal["ok", "loading", "failed"] = Field(..., description=STATUS_DESCRIPTION)
    views: int
    tracks: int | None = Field(..., description="Null until the field is loaded.")
    gaussians: int | None = Field(..., description="Null until the field is loaded.")
    sessions: int
    simulated_encoder: bool | None = Field(..., description="Null until the field is loaded.")
    detail: str | None = Field(None, description="Why the field could not be loaded ('failed').")


def _valid_text(v: str) -> str:
    """Text must be encodable (JSON allows lone surrogates such as "\\ud800", which nothing downstream
    can encode) and hold a non-space character."""
    try:
        v.encode("utf-8")
    except UnicodeEncodeError:
        raise ValueError("text is not valid Unicode (it holds a lone surrogate)") from None
    if not v.strip():
        raise ValueError("text must contain a non-space character")
    return v


def _view_value(v: Any) -> Any:
    """JSON Schema's integer: 3 and 3.0, never false or "3" (false used to be read as view 0)."""
    if isinstance(v, bool) or isinstance(v, str):
        raise ValueError("view must be an integer")
    if isinstance(v, float) and v.is_integer():
        return int(v)
    return v


def _text_field(description: str) -> Any:
    return Field(..., min_length=1, max_length=MAX_TEXT, pattern=TEXT_PATTERN, description=description)


def _request_models(num_views: int | None) -> tuple[type[BaseModel], type[BaseModel]]:
    """Request bodies with the scene's view range in their schema (``None``: scenes of several sizes; the
    range is checked per scene)."""
    view_range = Field(ge=0) if num_views is None else Field(ge=0, le=num_views - 1)
    views = "0..views-1 of the scene (GET /scenes)" if num_views is None else f"0..{num_views - 1}"

    class QueryRequest(BaseModel):
        """A query: the text and, optionally, the view to compute the mask in."""

        model_config = ConfigDict(regex_engine="python-re")
        text: str = _text_field("The object query, e.g. 'the green apple'.")
        view: Annotated[int, view_range, BeforeValidator(_view_value)] | None = Field(
            None, description=f"View index {views} for the mask."
        )
        _check_text = field_validator("text")(_valid_text)

    class ClarifyRequest(BaseModel):
        """The user's reply to the clarification question of session ``session_id``."""

        model_config = ConfigDict(regex_engine="python-re")
        session_id: str = Field(..., pattern=SESSION_ID_PATTERN, description="From the /query answer.")
        reply: str = _text_field("e.g. 'the green one' or '2'.")
        _check_reply = field_validator("reply")(_valid_text)

    return QueryRequest, ClarifyRequest


# ---- sessions ---------------------------------------------------------------------------------------
@dataclass
class _Session:
    dialogue: Dialogue
    last: Turn | None
    used: float
    client: str  # whom the limits count it for: a token's name ("token NAME") or an address
    scene: str | None = None  # the run a many-runs server opened it on (its /clarify must name it)
    address: str = ""  # the source address it came from


class Sessions:
    """Dialogue sessions by id, safe for concurrent requests, dropped ``ttl`` seconds after last use.

    A session counts for its ``client`` (a token's name, or an address where tokens do not tell clients
    apart) and for its source ``address``. When the client holds ``per_client`` live sessions, or the
    address ``per_address`` (None: no limit beyond the client's), its next one is refused (429). When
    ``max_sessions`` are live in all, the global limit degrades by per-client share: the asker takes
    the least recently used session of the client holding the most, if that client holds at least two
    more than the asker (so every client keeps its share of ``max_sessions``, and a client's own
    traffic never ends its own dialogues); otherwise the asker is refused (503).
    """

    def __init__(
        self, ttl: float, max_sessions: int, per_client: int, per_address: int | None = None
    ) -> None:
        self.ttl = ttl
        self.max_sessions = max_sessions
        self.per_client = per_client
        self.per_address = per_address
        self._items: dict[str, _Session] = {}
        self._lock = threading.Lock()

    def _expire(self, now: float) -> None:
        for sid in [s for s, v in self._items.items() if now - v.used > self.ttl]:
            del self._items[sid]

    def new(
        self,
        dialogue: Dialogue,
        client: str,
        turn: Turn,
        scene: str | None = None,
        address: str | None = None,
        alive: Callable[[], bool] | None = None,
    ) -> str:
        """A new session's id. ``address``: its source address (default ``client``). ``alive``: whether
        the field the dialogue holds is still loaded, asked under the lock that evictions end sessions
        under (:meth:`close_scene`): a query answered while its scene was evicted opens no session that
        would keep the evicted field in memory (503, ask again)."""
        address = client if address is None else address
        retry = {"Retry-After": str(math.ceil(self.ttl))}
        with self._lock:
            now = time.monotonic()
            self._expire(now)
            if alive is not None and not alive():
                raise HTTPException(
                    503, "the scene was unloaded while this query was answered; ask again",
                    headers={"Retry-After": "1"},
                )  # fmt: skip
            if sum(v.client == client for v in self._items.values()) >= self.per_client:
                raise HTTPException(
                    429,
                    f"this client has {self.per_client} open dialogue sessions; reply to one or wait "
                    f"up to {self.ttl:g} s for one to expire",
                    headers=retry,
                )
            if self.per_address is not None and (
                sum(v.address == address for v in self._items.values()) >= self.per_address
            ):
                raise HTTPException(
                    429,
                    f"this address has {self.per_address} open dialogue sessions (of all its clients); "
                    f"reply to one or wait up to {self.ttl:g} s for one to expire",
                    headers=retry,
                )
            if len(self._items) >= self.max_sessions:
                victim = self._over_share(client)
                if victim is None:
                    raise HTTPException(
                        503,
                        f"{self.max_sessions} dialogue sessions are open; try again later",
                        headers=retry,
                    )
                del self._items[victim]
            sid = secrets.token_hex(16)
            self._items[sid] = _Session(dialogue, turn, now, client, scene, address)
            return sid

    def _over_share(self, client: str) -> str | None:
        """The least recently used session of the client holding the most sessions (of those, the one
        whose session is oldest), when it holds at least two more than ``client``; called locked."""
        counts: dict[str, int] = {}
        oldest: dict[str, float] = {}
        for v in self._items.values():  # one pass: a full server with many clients stays O(sessions)
            counts[v.client] = counts.get(v.client, 0) + 1
            oldest[v.client] = min(oldest.get(v.client, math.inf), v.used)
        mine = counts.get(client, 0)
        busiest = max(counts, key=lambda c: (counts[c], -oldest[c]))
        if counts[busiest] < mine + 2:
            return None
        own = [(v.used, sid) for sid, v in self._items.items() if v.client == busiest]
        return min(own)[1]

    def get(self, sid: str, scene: str | None = None) -> _Session:
        with self._lock:
            now = time.monotonic()
            self._expire(now)
            sess = self._items.get(sid)
            if sess is None or sess.scene != scene:
                raise HTTPException(404, "unknown or expired session")
            sess.used = now
            return sess

    def close(self, sid: str) -> None:
        with self._lock:
            self._items.pop(sid, None)

    def close_scene(self, scene: str) -> int:
        """End every session of ``scene`` (its field was evicted: a pending dialogue would keep it in
        memory past ``--max-loaded``); returns how many. Their /clarify then answers 404."""
        with self._lock:
            ended = [sid for sid, v in self._items.items() if v.scene == scene]
            for sid in ended:
                del self._items[sid]
            return len(ended)

    def __len__(self) -> int:
        with self._lock:
            self._expire(time.monotonic())
            return len(self._items)


# ---- body limit -------------------------------------------------------------------------------------
class BodyLimit:
    """ASGI middleware that reads the request body itself, counting bytes as they arrive, and answers
    413 as soon as the count passes ``max_body`` (a Content-Length check alone misses chunked bodies)."""

    def __init__(self, app: Any, max_body: int) -> None:
        self.app = app
        self.max_body = max_body

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        length = headers.get(b"content-length")
        if length is not None and (not length.isdigit() or int(length) > self.max_body):
            await self._refuse(send)
            return
        chunks, total = [], 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            body = message.get("body", b"")
            total += len(body)
            if total > self.max_body:
                await self._refuse(send)
                return
            chunks.append(body)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        replayed = False

        async def replay() -> dict:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    async def _refuse(self, send: Any) -> None:
        response = JSONResponse(
            {"detail": f"request body over {self.max_body} bytes"},
            status_code=413,
            headers={"Connection": "close"},  # the rest of the body is never read
        )
        await response({"type": "http"}, _no_receive, send)


async def _no_receive() -> dict:
    return {"type": "http.disconnect"}


def _safe(s: Any, limit: int = 200) -> str | int:
    """A value fit for an error body: ints as they are, anything else as printable, encodable text."""
    if isinstance(s, int) and not isinstance(s, bool):
        return s
    return str(s).encode("utf-8", "backslashreplace").decode("utf-8")[:limit]


def _errors(status: int, *extra: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` entries for the error statuses a route can answer."""
    what = {
        400: "The body is not UTF-8 JSON.",
        401: "Missing or wrong bearer token.",
        404: "Unknown or expired session, or unknown track.",
        413: "Request body too large.",
        422: "Validation error (the input is not echoed).",
        429: "This client (its token's name under --tokens, else its address) or this address has too many "
        "open dialogue sessions (Retry-After).",
        503: "The server is loading (Retry-After; GET /health says 'ok' when it can answer), or too many "
        "dialogue sessions are open.",
    }
    out: dict[int | str, dict[str, Any]] = {}
    for code in (status, *extra):
        model = ValidationBody if code == 422 else ErrorBody
        out[code] = {"model": model, "description": what[code]}
    return out


class Tokens:
    """The bearer tokens a server accepts: the one shared ``token`` (its clients are told apart by
    address) and the ``named`` ones of a --tokens file (each a client of its own, by name). Only their
    SHA-256 digests are kept; :meth:`client` compares a presented token with every one in constant time."""

    def __init__(self, token: str | None = None, named: dict[str, str] | None = None) -> None:
        self._digests: list[tuple[bytes, str | None]] = [
            (self._digest(t), name) for name, t in (named or {}).items()
        ]
        if token is not None:
            self._digests.append((self._digest(token), None))

    @staticmethod
    def _digest(token: str) -> bytes:
        return hashlib.sha256(token.encode("utf-8", "surrogateescape")).digest()

    def __bool__(self) -> bool:
        return bool(self._digests)

    def client(self, presented: str) -> tuple[bool, str | None]:
        """(whether ``presented`` is a known token, the client it names: ``"token NAME"``, or None for
        the shared token). Every digest is compared (no early exit), so the time taken says nothing of
        which token, or how much of one, matched."""
        digest = self._digest(presented)
        ok, client = False, None
        for known, name in self._digests:
            if secrets.compare_digest(digest, known):
                ok, client = True, (None if name is None else f"token {name}")
        return ok, client


def _harden(app: FastAPI, config: ServeConfig) -> tuple[list[Any], tuple[int, ...]]:
    """The hardening both apps share: the body limit, error bodies that never echo the input or name a
    server path, and the bearer tokens (``token`` and the ``tokens`` file). Returns the dependencies of
    a guarded route and the extra status it may answer."""
    app.add_middleware(BodyLimit, max_body=config.max_body)
    tokens = Tokens(config.token, read_tokens(config.tokens) if config.tokens is not None else None)
    bearer = HTTPBearer(auto_error=False, description="Required when the server was given a token.")

    def require_token(request: Request, creds: HTTPAuthorizationCredentials | None = Depends(bearer)) -> None:
        ok, client = tokens.client(creds.credentials) if creds is not None else (False, None)
        if not ok:
            raise HTTPException(401, "missing or wrong bearer token", headers={"WWW-Authenticate": "Bearer"})
        request.state.saaf_client = client  # the session limits' client (None: by address)

    @app.exception_handler(RequestValidationError)
    async def invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        items = [
            {
                "loc": [_safe(x) for x in e.get("loc", ())],
                "msg": _safe(e.get("msg", "")),
                "type": _safe(e.get("type", "")),
            }
            for e in exc.errors()
        ]
        return JSONResponse({"detail": items}, status_code=422)

    @app.exception_handler(SaafError)
    async def saaf_error(request: Request, exc: SaafError) -> JSONResponse:
        item = {"loc": ["body"], "msg": _safe(no_paths(str(exc)), 500), "type": "value_error"}
        return JSONResponse({"detail": [item]}, status_code=422)

    @app.exception_handler(Exception)
    async def unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unexpected error on %s %s", request.method, request.url.path)
        return JSONResponse({"detail": f"internal error: {type(exc).__name__}"}, status_code=500)

    return ([Depends(require_token)] if tokens else []), ((401,) if tokens else ())


def _address_of(request: Request) -> str:
    return request.client.host if request.client is not None else "unknown"


def _client_of(request: Request) -> str:
    """Whom the session limits count a request for: its token's name, else its address."""
    return getattr(request.state, "saaf_client", None) or _address_of(request)


def _turn_json(sid: str | None, turn: Turn, prefix: str) -> dict[str, Any]:
    """The TurnOut body of ``turn``; ``prefix`` is put before the mask's /views URL (a scene's routes)."""
    res = turn.result
    body: dict[str, Any] = {
        "session_id": sid,
        "kind": turn.kind,
        "message": turn.text,
        "question": turn.text if turn.kind == "question" else None,
        "candidates": [
            {"number": k, "track_id": c.track_id, "label": c.label, "score": round(c.score, 4)}
            for k, c in enumerate(turn.candidates, 1)
        ],
    }
    if res is not None:
        d = res.to_dict(mask="rle")
        keys = ("text", "view", "ambiguous", "norm", "score", "track_id", "box", "centroid")
        body.update({k: d[k] for k in keys})
        body["num_gaussians"] = d["num_gaussians"]
        body["timings_ms"] = d["timings_ms"]
        body["mask"] = d.get("mask")
        if res.view is not None and turn.kind == "answer" and res.track_id is not None:
            body["mask_png"] = f"{prefix}/views/{res.view}.png?track_id={res.track_id}"
    if turn.answer is not None:
        a = turn.answer.to_dict(mask="rle")
        keys = ("head", "relation", "anchor", "parse", "about", "count", "instances", "absent")
        body.update({k: a[k] for k in keys}, answer_kind=a["kind"])
    return body


@dataclass
class _Loaded:
    field: LanguageField
    lock: threading.Lock  # computations on one field are serialised (see create_app)
    num_views: int
    track_ids: set[int]


@dataclass
class _At:
    """The scene a request of the scene routes is about: ``load()`` its field (loading it on first use),
    ``check()`` that it exists without loading it (404), its ``id`` (None in the one-run app), the
    ``prefix`` its routes are mounted under, and ``alive(item)``: whether that loaded field is still
    the scene's (not evicted)."""

    id: str | None
    prefix: str
    load: Callable[[], _Loaded]
    check: Callable[[], Any] = lambda: None
    alive: Callable[[_Loaded], bool] = lambda item: True


class Readiness:
    """Whether a server can answer queries yet. ``Readiness(work).start()`` runs ``work`` (load the
    field, warm the text encoder, build the rasterizer) in a background thread, so that the port answers
    HTTP at once: until ``work`` returns, :meth:`get` refuses with 503 and ``Retry-After`` and /health
    answers 503 ``{"status": "loading"}``; then :meth:`get` is its value and /health "ok" (200). A
    failure is kept: "failed", and :meth:`get` a 503 naming it without server paths; ``on_fail(error)``
    is called (``serve`` stops the server and raises it). ``Readiness.of(value)`` is ready from the start.
    """

    RETRY_AFTER = 5  # seconds a refused client is told to wait

    def __init__(self, work: Callable[[], Any], what: str = "the field", run: pathlib.Path | None = None):
        self._work = work
        self.what = what
        self.run = run  # a failure's paths are named relative to it
        self.value: Any = None
        self.error: BaseException | None = None
        self.on_fail: Callable[[BaseException], Any] | None = None
        self.seconds: float | None = None  # how long ``work`` took
        self._done = threading.Event()
        self._thread: threading.Thread | None = None

    @classmethod
    def of(cls, value: Any) -> "Readiness":
        ready = cls(lambda: value)
        ready.value, ready.seconds = value, 0.0
        ready._done.set()
        return ready

    def start(self) -> "Readiness":
        if self._thread is None and not self._done.is_set():
            self._thread = threading.Thread(target=self._run, name="saaf-load", daemon=True)
            self._thread.start()
        return self

    def _run(self) -> None:
        started = time.monotonic()
        try:
            self.value = self._work()
        except BaseException as e:  # anything (SystemExit too) ends the load: never "loading" forever
            self.error = e
        self.seconds = time.monotonic() - started
        try:
            if self.error is None:
                log.info("ready: %s loaded in %.1f s", self.what, self.seconds)
            else:
                log.error("%s cannot be loaded: %s", self.what, self.error)
                if self.on_fail is not None:  # before the wait ends: a waiter sees the server stopping
                    self.on_fail(self.error)
        finally:
            self._done.set()

    @property
    def status(self) -> Literal["ok", "loading", "failed"]:
        if not self._done.is_set():
            return "loading"
        return "failed" if self.error is not None else "ok"

    def wait(self, timeout: float | None = None) -> bool:
        """Whether ``work`` has ended (loaded or failed) within ``timeout`` seconds."""
        return self._done.wait(timeout)

    def problem(self) -> str | None:
        """The failure as a client may see it (no server path), or None (also while still "loading")."""
        e = self.error
        if e is None or not self._done.is_set():
            return None
        if isinstance(e, SaafError):
            return public_error(e, self.run) if self.run is not None else no_paths(str(e))
        return f"internal error: {type(e).__name__}"

    def get(self) -> Any:
        """``work``'s value, or the 503 of a server that cannot answer yet (or at all)."""
        if not self._done.is_set():
            raise HTTPException(
                503,
                f"the server is loading {self.what}; retry in a few seconds (GET /health says 'ok' when "
                "it can answer)",
                headers={"Retry-After": str(self.RETRY_AFTER)},
            )
        if self.error is not None:
            raise HTTPException(503, f"the server could not load {self.what}: {self.problem()}")
        return self.value


def _health_status(ready: Readiness, response: Response) -> str:
    """/health's status; its HTTP status set to 503 (and Retry-After while loading) unless "ok"."""
    status = ready.status
    if status != "ok":
        response.status_code = 503
        if status == "loading":
            response.headers["Retry-After"] = str(Readiness.RETRY_AFTER)
    return status


_HEALTH_503 = "Not ready: 'loading' (with Retry-After) or 'failed' (see status)."


def _new_app(description: str, config: ServeConfig) -> tuple[FastAPI, Sessions, list[Any], tuple[int, ...]]:
    """A hardened app (see :func:`_harden`) and its sessions, after checking the settings; also the
    dependencies of a guarded route and the extra status it may answer."""
    check_config(config)
    app = FastAPI(title="saaf", description=description, version="1")
    guarded, auth = _harden(app, config)
    sessions = Sessions(config.session_ttl, config.max_sessions, config.per_client, config.per_address)
    return app, sessions, guarded, auth


def _no_view(scene_id: str | None, view: int, num_views: int) -> HTTPException:
    """The 404 of a view index past this scene's views (the schema cannot bound it: scenes differ)."""
    scene = "this scene" if scene_id is None else f"scene {scene_id!r}"
    return HTTPException(404, f"{scene} has views 0..{num_views - 1}, not {view}")


def _scene_routes(
    at: Callable[..., _At],
    sessions: Sessions,
    num_views: int | None,
    guarded: list[Any],
    auth: tuple[int, ...],
    scene_errors: dict[int | str, dict[str, Any]],
) -> APIRouter:
    """POST /query, POST /clarify and GET /views/{view}.png, declared once for both apps: the one-run app
    mounts them at its root, the many-run app under /scenes/{scene_id}. ``at`` is the dependency that
    names a request's scene; ``num_views`` bounds the view in the schema where every request has the
    same scene (None: checked per scene); ``scene_errors`` are the responses the scene adds (404, 503)."""
    QueryRequest, ClarifyRequest = _request_models(num_views)
    views = "0..views-1 of the scene" if num_views is None else f"0..{num_views - 1}"
    router = APIRouter(dependencies=guarded)

    @router.post(
        "/query",
        response_model=TurnOut,
        responses={**_errors(400, 413, 422, 429, 503, *auth), **scene_errors},
    )
    def query(req: QueryRequest, request: Request, scene: _At = Depends(at)) -> dict[str, Any]:  # type: ignore[valid-type]
        """Answer a query. An ambiguous one returns a clarification question, the candidates and the
        session id to reply to with /clarify; a specific one is answered at once, with no session."""
        item = scene.load()
        if req.view is not None and req.view >= item.num_views:
            raise _no_view(scene.id, req.view, item.num_views)
        dialogue = Dialogue(item.field, view=req.view)
        with item.lock:
            turn = dialogue.say(req.text)
        sid = None
        if turn.kind == "question":
            client, address = _client_of(request), _address_of(request)
            sid = sessions.new(dialogue, client, turn, scene.id, address, lambda: scene.alive(item))
        return _turn_json(sid, turn, scene.prefix)

    @router.post(
        "/clarify", response_model=TurnOut, responses={**_errors(400, 404, 413, 422, *auth), **scene_errors}
    )
    def clarify(req: ClarifyRequest, scene: _At = Depends(at)) -> dict[str, Any]:  # type: ignore[valid-type]
        """Reply to the pending question of a session (a number, a label, or a description). The session
        closes when the reply is answered (``session_id`` null); a reply that leads to another question
        keeps it open."""
        scene.check()
        sess = sessions.get(req.session_id, scene.id)
        item = scene.load()  # the session's field is the scene's (reused, never loaded twice)
        with item.lock:
            turn = sess.dialogue.say(req.reply)
        sess.last = turn
        if turn.kind != "question":  # answered or cancelled: the session's slot is free again
            sessions.close(req.session_id)
            return _turn_json(None, turn, scene.prefix)
        return _turn_json(req.session_id, turn, scene.prefix)

    @router.get(
        "/views/{view}.png",
        response_class=Response,
        responses={
            200: {"content": {"image/png": {}}, "description": "The rendered view."},
            **_errors(404, 422, *auth),
            **scene_errors,
        },
    )
    def view_png(
        scene: _At = Depends(at),
        view: int = Path(
            ..., ge=0, le=None if num_views is None else num_views - 1, description=f"View index {views}."
        ),
        track_id: int | None = Query(None, ge=0, description="Overlay this track's mask."),
    ) -> Response:
        """The rendered view, with a track's mask overlaid when ``track_id`` is given."""
        item = scene.load()
        if view >= item.num_views:
            raise _no_view(scene.id, view, item.num_views)
        return _view_png(item.field, item.lock, item.track_ids, view, track_id)

    return router


def create_app(
    field: LanguageField | Readiness,
    /,
    config: ServeConfig | None = None,
    num_views: int | None = None,
    **settings: Any,
) -> FastAPI:
    """The FastAPI app serving ``field``: a loaded field, or the :class:`Readiness` that is loading one
    (then ``num_views``, the scene's views, bounds the view in the schema; /health and the routes answer
    503 until it is loaded). Field computations are serialised by one lock (torch renders and the
    feature-map cache are not shared safely between threads); sessions have their own lock. ``config``
    (default ``ServeConfig()``) gives the limits and the tokens; ``settings`` replace single fields of it
    (``create_app(field, token="t")``)."""
    description = "Ambiguity-aware 3D object retrieval on a Gaussian-splatting language field."
    app, sessions, guarded, auth = _new_app(description, _config(config, settings))
    ready = field if isinstance(field, Readiness) else Readiness.of(field)
    if num_views is None:
        if ready.status != "ok":
            raise SaafError("num_views", "give the scene's views when the field is still loading")
        num_views = len(ready.value.scene.frames)
    if num_views < 1:
        raise SaafError("field", "the scene has no views")
    items: list[_Loaded] = []
    made = threading.Lock()

    def load() -> _Loaded:
        loaded = ready.get()
        with made:  # one _Loaded, so one lock, per field
            if not items:
                n = len(loaded.scene.frames)
                items.append(_Loaded(loaded, threading.Lock(), n, {int(t) for t in loaded.track_ids}))
            return items[0]

    scene = _At(None, "", load)

    @app.get(
        "/health", response_model=HealthOut, responses={503: {"model": HealthOut, "description": _HEALTH_503}}
    )
    def health(response: Response) -> dict[str, Any]:
        """Readiness and what is being served (no token needed): 200 and "ok" once queries can be
        answered, 503 and "loading" (or "failed") before."""
        status = _health_status(ready, response)
        out: dict[str, Any] = {"status": status, "views": num_views, "sessions": len(sessions)}
        if status != "ok":
            return {**out, "tracks": None, "gaussians": None, "simulated_encoder": None,
                    "detail": ready.problem()}  # fmt: skip
        item = load()
        return {
            **out,
            "tracks": len(item.track_ids),
            "gaussians": int(len(item.field.features)),
            "simulated_encoder": bool(getattr(item.field.encoder, "simulated", False)),
        }

    app.include_router(_scene_routes(lambda: scene, sessions, num_views, guarded, auth, {}))
    return app


# ---- many runs ----------------------------------------------------------------------------------------
class SceneOut(BaseModel):
    id: str = Field(..., description="The run's folder, relative to the served folder.")
    objects: int = Field(..., description="Labelled instances that are not background surfaces.")
    tracks: int
    views: int
    loaded: bool = Field(..., description="Whether its field is in memory now.")


class ScenesOut(BaseModel):
    scenes: list[SceneOut]


class FleetHealthOut(BaseModel):
    status: Literal["ok", "loading", "failed"] = Field(
        ..., description=STATUS_DESCRIPTION.replace("the field loads", "the server warms up (the rasterizer)")
    )
    scenes: int
    loaded: list[str]
    max_loaded: int
    loads: int = Field(..., description="Fields read from disk since the start (evictions cost reloads).")
    in_memory: int = Field(
        ..., description="Fields in memory: the loaded ones and any an answer in flight still holds."
    )
    sessions: int
    detail: str | None = Field(None, description="Why the server could not warm up ('failed').")


_NOT_SERVED: set[pathlib.Path] = set()


def find_runs(root: str | pathlib.Path, field: str = "field") -> dict[str, pathlib.Path]:
    """Run folders under ``root`` whose stage ``field`` has run, by id (the folder relative to ``root``,
    with '/'). A run folder is not searched further; hidden folders (.work) are skipped."""
    root = pathlib.Path(root)
    found: dict[str, pathlib.Path] = {}
    for here, dirs, files in os.walk(root):
        d = pathlib.Path(here)
        if "run.json" in files and d != root:
            dirs[:] = []
            try:
                done = Run(d).manifest(field) is not None
            except (OSError, ValueError, KeyError, SaafError):  # an unreadable run.json: not servable
                done = False
            if done:
                found[d.relative_to(root).as_posix()] = d
            elif d not in _NOT_SERVED:  # said once per folder (the folder is searched again and again)
                _NOT_SERVED.add(d)
                log.warning("%s: stage %r has not run; not served", d, field)
            continue
        dirs[:] = sorted(x for x in dirs if not x.startswith("."))
    return found


class RunCache:
    """The runs under a folder, loaded on first use and kept in a least-recently-used cache of at most
    ``max_loaded`` fields.

    An evicted field is freed at once (a garbage collection follows each eviction): ``on_evict(scene)``
    (the many-runs app's ``Sessions.close_scene``) ends the scene's pending dialogue sessions, which
    would otherwise hold it, so memory is bounded by ``max_loaded`` fields (plus one a request still in
    flight holds; such a field is reused when its scene is asked for again, found by a weak reference,
    so a scene is never in memory twice). Loads run one at a time, outside the cache's lock, so loaded
    scenes keep answering meanwhile.
    """

    def __init__(
        self,
        root: str | pathlib.Path,
        max_loaded: int = 2,
        query: QueryConfig | None = None,
        loader: Callable[[pathlib.Path], LanguageField] | None = None,
        rescan_seconds: float = 2.0,
    ) -> None:
        from saaf.pipeline import check_range

        check_range("--max-loaded", max_loaded, 1, integer=True)
        self.root = pathlib.Path(root)
        if not self.root.is_dir():
            raise SaafError(self.root, "folder not found")
        self.max_loaded = max_loaded
        query = query or QueryConfig()
        self.field_name = field = query.field
        self._loader = loader or query.setup
        self._items: OrderedDict[str, _Loaded] = OrderedDict()
        self._pinned: weakref.WeakValueDictionary[str, LanguageField] = weakref.WeakValueDictionary()
        # One lock per field object, kept as long as the field lives (a reused field keeps its lock).
        self._locks: weakref.WeakKeyDictionary[LanguageField, threading.Lock] = weakref.WeakKeyDictionary()
        self._info: dict[str, tuple[float, dict[str, int]]] = {}
        self._lock = threading.Lock()
        self._load_lock = threading.Lock()
        self._rescan_seconds = rescan_seconds
        self._scanned = -math.inf
        self._runs: dict[str, pathlib.Path] = {}
        self.loads = 0  # fields read from disk (tests and /health read it)
        self.on_evict: Callable[[str], Any] | None = None
        self.runs(rescan=True)
        if not self._runs:
            raise SaafError(
                self.root, f"holds no run folder with a '{field}' stage (run.json and RUN/{field}/)"
            )

    def runs(self, rescan: bool = False) -> dict[str, pathlib.Path]:
        """Id -> run folder; the folder is searched again at most every ``rescan_seconds`` when asked
        (new runs appear without a restart)."""
        with self._lock:
            now = time.monotonic()
            if rescan and now - self._scanned >= self._rescan_seconds:
                self._runs = find_runs(self.root, self.field_name)
                self._scanned = now
            return dict(self._runs)

    def path_of(self, scene_id: str) -> pathlib.Path:
        runs = self.runs()
        if scene_id not in runs:
            runs = self.runs(rescan=True)
        if scene_id not in runs:
            raise HTTPException(404, "unknown scene; GET /scenes lists them")
        return runs[scene_id]

    def loaded(self) -> list[str]:
        with self._lock:
            return list(self._items)

    def holds(self, scene_id: str, item: _Loaded) -> bool:
        """Whether ``item``'s field is the loaded field of ``scene_id`` (not evicted since it was got, or
        loaded again since)."""
        with self._lock:
            loaded = self._items.get(scene_id)
            # the same field counts, reloaded since (a reload reuses a field still held: a new _Loaded)
            return loaded is not None and loaded.field is item.field

    def in_memory(self) -> list[str]:
        """The scenes whose fields are in memory: the loaded ones, and any evicted one that something
        (an answer in flight) still holds. Pending sessions never hold an evicted field (it ends them)."""
        with self._lock:
            return sorted(list(self._pinned.keys()))

    def info(self, scene_id: str) -> dict[str, int]:
        """Objects, tracks and views of a run, read from its labels and scene (not its field); cached
        until its run.json changes."""
        path = self.path_of(scene_id)
        stamp = (path / "run.json").stat().st_mtime
        cached = self._info.get(scene_id)
        if cached is not None and cached[0] == stamp:
            return cached[1]
        from saaf.labels import read_labels

        run = Run(path)
        instances = read_labels(run.stage_dir("labels"))["instances"]
        info = {
            "objects": sum(i.get("kind") != "background" for i in instances),
            "tracks": len(instances),
            "views": len(run.scene().frames),
        }
        self._info[scene_id] = (stamp, info)
        return info

    def get(self, scene_id: str) -> _Loaded:
        """The loaded scene (loading it, and evicting the least recently used one, when needed)."""
        path = self.path_of(scene_id)
        with self._lock:
            item = self._items.get(scene_id)
            if item is not None:
                self._items.move_to_end(scene_id)
                return item
        with self._load_lock:
            with self._lock:
                item = self._items.get(scene_id)
                if item is not None:
                    self._items.move_to_end(scene_id)
                    return item
                field = self._pinned.get(scene_id)
            if field is None:
                try:
                    field = self._loader(path)
                except SaafError as e:
                    log.warning("scene %s cannot be loaded: %s", scene_id, e)
                    problem = public_error(e, path)
                    raise HTTPException(503, f"scene {scene_id!r} cannot be loaded now: {problem}") from None
                except Exception as e:  # a file that reads but holds the wrong thing (a KeyError deep in
                    # a loader): still the run's fault, not the server's; its paths stay in the log
                    log.exception("scene %s cannot be loaded", scene_id)
                    raise HTTPException(
                        503, f"scene {scene_id!r} cannot be loaded now: internal error: {type(e).__name__} "
                        "reading its run (the server's log says where)",
                    ) from None  # fmt: skip
                self.loads += 1
            n = len(field.scene.frames)
            evicted = []
            with self._lock:
                item = _Loaded(field, self._locks.setdefault(field, threading.Lock()), n,
                               {int(t) for t in field.track_ids})  # fmt: skip
                self._items[scene_id] = item
                self._pinned[scene_id] = field
                while len(self._items) > self.max_loaded:
                    evicted.append(self._items.popitem(last=False)[0])
            if evicted:
                ended = sum(self.on_evict(sid) or 0 for sid in evicted) if self.on_evict else 0
                log.info(
                    "scenes %s evicted (--max-loaded %d), %d pending sessions ended",
                    ", ".join(evicted), self.max_loaded, ended,
                )  # fmt: skip
                del field
                # A field holds reference cycles (its dialogues' shared Places): without a collection
                # an evicted one would stay in memory until the collector's next full pass.
                gc.collect()
            return item


# An absolute POSIX path inside a message (not a URL's "//host", not a relative "RUN/field/"; a file URL's
# "file:///srv/..." is one): the last part is kept.
_ABSOLUTE = re.compile(
    r"(?:(?<![\w./~-])|(?<=file://))/(?:[^\s/'\"`:;,()\[\]{}<>]+/)*([^\s/'\"`:;,()\[\]{}<>]+)/?"
)


def no_paths(text: str) -> str:
    """``text`` with every absolute path replaced by its last part (a file's name)."""
    return _ABSOLUTE.sub(lambda m: m.group(1), text)


def public_error(e: SaafError, run: pathlib.Path) -> str:
    """``e``'s line as a client may see it: the file named relative to its run folder (or by its name
    alone), never the server's absolute paths."""
    where = pathlib.Path(e.where)
    if where.is_absolute():
        try:
            where = where.relative_to(run)
        except ValueError:
            where = pathlib.Path(where.name)
    problem = no_paths(e.problem.replace(str(run), "."))
    return f"{where.as_posix()}: {problem}"


def create_runs_app(
    runs: RunCache, /, config: ServeConfig | None = None, ready: Readiness | None = None, **settings: Any
) -> FastAPI:
    """The FastAPI app serving every run of ``runs``: GET /scenes, and per scene POST
    /scenes/{id}/query, POST /scenes/{id}/clarify and GET /scenes/{id}/views/{i}.png, the one-run app's
    routes (:func:`_scene_routes`). Sessions belong to their scene; the limits and the tokens are those
    of the one-run app (:func:`create_app`). ``ready``: the server's warm-up (the rasterizer's build),
    until which /health and the scene routes answer 503 (default: ready at once)."""
    description = "Ambiguity-aware 3D object retrieval on many Gaussian-splatting language fields."
    app, sessions, guarded, auth = _new_app(description, _config(config, settings))
    ready = ready or Readiness.of(None)
    runs.on_evict = sessions.close_scene  # an evicted scene's dialogues end with it: memory stays bounded
    scene_errors = {
        404: {"model": ErrorBody, "description": "Unknown scene, or view, session or track of it."},
        503: {"model": ErrorBody, "description": "The server is warming up (Retry-After), the scene's run "
              "cannot be loaded, or too many dialogue sessions are open."},
    }  # fmt: skip

    def load(scene_id: str) -> _Loaded:
        ready.get()
        return runs.get(scene_id)

    def at(scene_id: str = Path(..., description="A scene id from GET /scenes.")) -> _At:
        return _At(
            scene_id,
            f"/scenes/{scene_id}",
            lambda: load(scene_id),
            lambda: runs.path_of(scene_id),
            lambda item: runs.holds(scene_id, item),
        )

    @app.get(
        "/health",
        response_model=FleetHealthOut,
        responses={503: {"model": FleetHealthOut, "description": _HEALTH_503}},
    )
    def health(response: Response) -> dict[str, Any]:
        """Readiness and what is being served (no token needed): 200 and "ok" once queries can be
        answered (each scene's field still loads on its first query), 503 and "loading" before."""
        return {
            "status": _health_status(ready, response),
            "scenes": len(runs.runs()),
            "loaded": runs.loaded(),
            "max_loaded": runs.max_loaded,
            "loads": runs.loads,
            "in_memory": len(runs.in_memory()),
            "sessions": len(sessions),
            "detail": ready.problem(),
        }

    @app.get(
        "/scenes", response_model=ScenesOut, dependencies=guarded, responses=_errors(*auth) if auth else None
    )
    def scenes() -> dict[str, Any]:
        """Every run served: its id, objects, tracks and views (read without loading its field)."""
        loaded = set(runs.loaded())
        out = []
        for sid in runs.runs(rescan=True):
            try:
                out.append({"id": sid, **runs.info(sid), "loaded": sid in loaded})
            except (OSError, ValueError, KeyError, SaafError) as e:
                log.warning("scene %s left out of /scenes: %s", sid, e)
        return {"scenes": out}

    routes = _scene_routes(at, sessions, None, guarded, auth, scene_errors)
    app.include_router(routes, prefix="/scenes/{scene_id:path}")
    return app


def _view_png(field: LanguageField, lock: Any, track_ids: Any, view: int, track_id: int | None) -> Response:
    """View ``view`` of ``field`` as a PNG, with track ``track_id``'s mask overlaid when given (404 for a
    track not in ``track_ids``); the field is used under ``lock``. Shared by the one-run and many-run apps."""
    if track_id is not None and track_id not in track_ids:
        raise HTTPException(404, f"unknown track {track_id}")
    with lock:
        mask = None if track_id is None else field.query_instance(track_id, view=view).mask
        img = field.overlay(view, mask)
    return Response(_png(img), media_type="image/png")


def _png(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


def is_loopback(host: str) -> bool:
    """True when ``host`` names only this machine (127.0.0.0/8, ::1, localhost)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def bind_socket(host: str, port: int) -> socket.socket:
    """A listening socket on ``host:port``, or a SaafError naming the option at fault (a busy port or an
    unknown host used to surface as uvicorn's own message and exit code 3)."""
    if isinstance(port, bool) or not isinstance(port, int) or not 0 < port < 65536:
        raise SaafError("--port", f"must be in 1..65535, got {port!r}")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except (socket.gaierror, UnicodeError) as e:
        raise SaafError("--host", f"cannot bind to {host!r}: {e}") from None
    family, kind, proto, _, addr = infos[0]
    sock = socket.socket(family, kind, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(addr)
        sock.listen(128)
    except OSError as e:
        sock.close()
        what = "--port" if e.errno in (98, 48, 10048, 13) else "--host"  # in use / permission denied
        raise SaafError(what, f"cannot listen on {host}:{port}: {e.strerror or e}") from None
    sock.set_inheritable(True)
    return sock


def resolve_token(host: str, token: str | None, tokens: pathlib.Path | None = None) -> str | None:
    """The shared bearer token: ``token`` or $SAAF_TOKEN; binding beyond loopback with neither it nor a
    ``tokens`` file (``saaf serve --tokens``; None where a command has none) is refused."""
    token = token if token is not None else os.environ.get("SAAF_TOKEN") or None
    if token is None and tokens is None and not is_loopback(host):
        raise SaafError("--host", f"{host} is reachable from other machines: give --token or set SAAF_TOKEN")
    return token


def _warm(field: LanguageField) -> LanguageField:
    """``field`` after its lazy loads (the text encoder: 10 s; the rasterizer extension), so that they
    happen before the server says it is ready, not inside a request."""
    warm = getattr(field.encoder, "encode_texts", None)
    if warm is not None:
        warm(["object"])
    field.overlay(0, None)
    _warm_parser()
    return field


def _warm_parser() -> None:
    """Load what the query parser reads on its first plural (WordNet's morphology: 4 s on a 2-core CPU),
    so that the first query after "ok" is answered as fast as the next."""
    from saaf.query.parse import parse

    parse("the cups")  # (not a generic word like "objects": those are dropped before WordNet)


def _run_uvicorn(app: FastAPI, sock: socket.socket, ready: Readiness) -> None:
    """Serve ``app`` on ``sock`` while ``ready`` loads in the background; a failed load stops the server
    and is raised here (a SaafError: the CLI's one error line and exit 2)."""
    import uvicorn

    server = uvicorn.Server(uvicorn.Config(app, log_level="info"))

    def stop(error: BaseException) -> None:
        server.should_exit = True

    ready.on_fail = stop
    ready.start()
    server.run(sockets=[sock])
    if ready.error is not None:
        raise ready.error


def serve(
    field: LanguageField | Callable[[], LanguageField],
    /,
    config: ServeConfig | None = None,
    sock: socket.socket | None = None,
    num_views: int | None = None,
    run: pathlib.Path | None = None,
    **settings: Any,
) -> None:
    """Run the API with uvicorn until interrupted. ``field``: the field, or what loads it (then
    ``num_views`` is its scene's views). The port answers at once; the load and the warm-up (the text
    encoder, the rasterizer) run in the background, /health answering 503 "loading" until queries can
    be answered (:class:`Readiness`); a failed load stops the server and is raised. ``sock``: an already
    bound socket (from :func:`bind_socket`, so that the CLI reports a busy port before it prints
    anything else). ``run``: the run folder, that a failure's files are named relative to."""
    config = _config(config, settings)
    config = dataclasses.replace(config, token=resolve_token(config.host, config.token, config.tokens))
    if isinstance(field, LanguageField):
        loaded = field
        field, num_views = (lambda: loaded), len(loaded.scene.frames)
    load = field
    ready = Readiness(lambda: _warm(load()), run=run)
    app = create_app(ready, config, num_views=num_views)
    sock = sock or bind_socket(config.host, config.port)
    _run_uvicorn(app, sock, ready)


def _warm_runs() -> None:
    """Build the C++ rasterizer (once per kernel version) before the many-runs server is ready, not in
    its first requests: two requests on two scenes at once each started the ~30 s build, and nothing
    was answered meanwhile."""
    try:
        from saaf.splat.cpu import load_extension

        load_extension()
    except SaafError as e:  # renders fall back as the splat's backend decides; say why here
        log.warning("%s", e)
    _warm_parser()


def serve_runs(
    runs: RunCache, /, config: ServeConfig | None = None, sock: socket.socket | None = None, **settings: Any
) -> None:
    """Run the many-runs API (:func:`create_runs_app`) with uvicorn until interrupted: the port answers
    at once, /health answering 503 "loading" while the rasterizer is built in the background; fields
    load on their first request."""
    config = _config(config, settings)
    config = dataclasses.replace(config, token=resolve_token(config.host, config.token, config.tokens))
    ready = Readiness(_warm_runs, what="the rasterizer")
    app = create_runs_app(runs, config, ready=ready)
    sock = sock or bind_socket(config.host, config.port)
    _run_uvicorn(app, sock, ready)
