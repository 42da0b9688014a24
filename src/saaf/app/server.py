"""``saaf serve``: a JSON HTTP API for robots on top of a language field (FastAPI).

POST /query {text, view?} answers a query; an ambiguous one opens a dialogue session and returns its id and
a clarification question. POST /clarify {session_id, reply} narrows the pending query of a session.
GET /views/{i}.png?track_id=... renders view i with that track's mask. GET /health is open to anyone.

Hardening (each limit is stated in the OpenAPI schema, so that clients and fuzzers can rely on it):
- bodies are counted as they are read, chunked ones too, and refused past ``max_body`` bytes (413);
- every validation error is a 422 with ``{"detail": [{"loc", "msg", "type"}]}`` that never echoes the
  input (undecodable text, lone surrogates and 1e400 used to break the error response itself: HTTP 500);
- a session exists only while an ambiguous query awaits its reply (it closes with the answer), at most
  ``per_client`` per client address (429 beyond) and ``max_sessions`` in all; when all are open, a client
  holding fewer than the busiest client takes the place of that client's least recently used session
  (a fair share: 40 addresses can no longer lock every newcomer out for a TTL), and only when every
  client holds as many as the asker is the asker refused (503);
- with a ``token`` every request but /health needs ``Authorization: Bearer <token>`` (401); ``serve``
  refuses to bind beyond loopback without one.
"""

import dataclasses
import gc
import io
import ipaddress
import logging
import math
import os
import pathlib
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

from saaf.app.serve_config import ServeConfig, check_config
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


class HealthOut(BaseModel):
    status: Literal["ok"]
    views: int
    tracks: int
    gaussians: int
    sessions: int
    simulated_encoder: bool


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
    client: str
    scene: str | None = None  # the run a many-runs server opened it on (its /clarify must name it)


class Sessions:
    """Dialogue sessions by id, safe for concurrent requests, dropped ``ttl`` seconds after last use.

    When a client holds ``per_client`` live sessions, its next one is refused (429). When
    ``max_sessions`` are live in all, the global limit degrades by per-client share: the asker takes
    the least recently used session of the client holding the most, if that client holds at least two
    more than the asker (so every client keeps its share of ``max_sessions``, and a client's own
    traffic never ends its own dialogues); otherwise the asker is refused (503).
    """

    def __init__(self, ttl: float, max_sessions: int, per_client: int) -> None:
        self.ttl = ttl
        self.max_sessions = max_sessions
        self.per_client = per_client
        self._items: dict[str, _Session] = {}
        self._lock = threading.Lock()

    def _expire(self, now: float) -> None:
        for sid in [s for s, v in self._items.items() if now - v.used > self.ttl]:
            del self._items[sid]

    def new(self, dialogue: Dialogue, client: str, turn: Turn, scene: str | None = None) -> str:
        with self._lock:
            now = time.monotonic()
            self._expire(now)
            if sum(v.client == client for v in self._items.values()) >= self.per_client:
                raise HTTPException(
                    429,
                    f"this client has {self.per_client} open dialogue sessions; reply to one or wait "
                    f"up to {self.ttl:g} s for one to expire",
                    headers={"Retry-After": str(math.ceil(self.ttl))},
                )
            if len(self._items) >= self.max_sessions:
                victim = self._over_share(client)
                if victim is None:
                    raise HTTPException(
                        503,
                        f"{self.max_sessions} dialogue sessions are open; try again later",
                        headers={"Retry-After": str(math.ceil(self.ttl))},
                    )
                del self._items[victim]
            sid = secrets.token_hex(16)
            self._items[sid] = _Session(dialogue, turn, now, client, scene)
            return sid

    def _over_share(self, client: str) -> str | None:
        """The least recently used session of the client holding the most sessions (of those, the one
        whose session is oldest), when it holds at least two more than ``client``; called locked."""
        counts: dict[str, int] = {}
        for v in self._items.values():
            counts[v.client] = counts.get(v.client, 0) + 1
        mine = counts.get(client, 0)
        oldest = {c: min(v.used for v in self._items.values() if v.client == c) for c in counts}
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
        429: "This client has too many open dialogue sessions.",
        503: "Too many dialogue sessions are open.",
    }
    out: dict[int | str, dict[str, Any]] = {}
    for code in (status, *extra):
        model = ValidationBody if code == 422 else ErrorBody
        out[code] = {"model": model, "description": what[code]}
    return out


def _harden(app: FastAPI, max_body: int, token: str | None) -> tuple[list[Any], tuple[int, ...]]:
    """The hardening both apps share: the body limit, error bodies that never echo the input, and the
    bearer token. Returns the dependencies of a guarded route and the extra status it may answer."""
    app.add_middleware(BodyLimit, max_body=max_body)
    bearer = HTTPBearer(auto_error=False, description="Required when the server was given a token.")

    def require_token(creds: HTTPAuthorizationCredentials | None = Depends(bearer)) -> None:
        ok = creds is not None and secrets.compare_digest(
            creds.credentials.encode("utf-8", "surrogateescape"), token.encode("utf-8")
        )
        if not ok:
            raise HTTPException(401, "missing or wrong bearer token", headers={"WWW-Authenticate": "Bearer"})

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
        item = {"loc": ["body"], "msg": _safe(str(exc), 500), "type": "value_error"}
        return JSONResponse({"detail": [item]}, status_code=422)

    @app.exception_handler(Exception)
    async def unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unexpected error on %s %s", request.method, request.url.path)
        return JSONResponse({"detail": f"internal error: {type(exc).__name__}"}, status_code=500)

    return ([Depends(require_token)] if token else []), ((401,) if token else ())


def _client_of(request: Request) -> str:
    return request.client.host if request.client is not None else "unknown"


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
    ``check()`` that it exists without loading it (404), its ``id`` (None in the one-run app) and the
    ``prefix`` its routes are mounted under."""

    id: str | None
    prefix: str
    load: Callable[[], _Loaded]
    check: Callable[[], Any] = lambda: None


def _new_app(description: str, config: ServeConfig) -> tuple[FastAPI, Sessions, list[Any], tuple[int, ...]]:
    """A hardened app (see :func:`_harden`) and its sessions, after checking the settings; also the
    dependencies of a guarded route and the extra status it may answer."""
    check_config(config)
    app = FastAPI(title="saaf", description=description, version="1")
    guarded, auth = _harden(app, config.max_body, config.token)
    return app, Sessions(config.session_ttl, config.max_sessions, config.per_client), guarded, auth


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
        sid = sessions.new(dialogue, _client_of(request), turn, scene.id) if turn.kind == "question" else None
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


def create_app(field: LanguageField, /, config: ServeConfig | None = None, **settings: Any) -> FastAPI:
    """The FastAPI app serving ``field``. Field computations are serialised by one lock (torch renders and
    the feature-map cache are not shared safely between threads); sessions have their own lock.
    ``config`` (default ``ServeConfig()``) gives the limits and the token; ``settings`` replace single
    fields of it (``create_app(field, token="t")``)."""
    description = "Ambiguity-aware 3D object retrieval on a Gaussian-splatting language field."
    app, sessions, guarded, auth = _new_app(description, _config(config, settings))
    num_views = len(field.scene.frames)
    if num_views < 1:
        raise SaafError("field", "the scene has no views")
    item = _Loaded(field, threading.Lock(), num_views, {int(t) for t in field.track_ids})
    scene = _At(None, "", lambda: item)

    @app.get("/health", response_model=HealthOut)
    def health() -> dict[str, Any]:
        """Liveness and what is being served (no token needed)."""
        return {
            "status": "ok",
            "views": num_views,
            "tracks": len(item.track_ids),
            "gaussians": int(len(field.features)),
            "sessions": len(sessions),
            "simulated_encoder": bool(getattr(field.encoder, "simulated", False)),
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
    status: Literal["ok"]
    scenes: int
    loaded: list[str]
    max_loaded: int
    loads: int = Field(..., description="Fields read from disk since the start (evictions cost reloads).")
    sessions: int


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


def public_error(e: SaafError, run: pathlib.Path) -> str:
    """``e``'s line as a client may see it: the file named relative to its run folder (or by its name
    alone), never the server's absolute paths."""
    where = pathlib.Path(e.where)
    if where.is_absolute():
        try:
            where = where.relative_to(run)
        except ValueError:
            where = pathlib.Path(where.name)
    problem = e.problem.replace(str(run), ".")
    return f"{where.as_posix()}: {problem}"


def create_runs_app(runs: RunCache, /, config: ServeConfig | None = None, **settings: Any) -> FastAPI:
    """The FastAPI app serving every run of ``runs``: GET /scenes, and per scene POST
    /scenes/{id}/query, POST /scenes/{id}/clarify and GET /scenes/{id}/views/{i}.png, the one-run app's
    routes (:func:`_scene_routes`). Sessions belong to their scene; the limits and the token are those of
    the one-run app (:func:`create_app`)."""
    description = "Ambiguity-aware 3D object retrieval on many Gaussian-splatting language fields."
    app, sessions, guarded, auth = _new_app(description, _config(config, settings))
    runs.on_evict = sessions.close_scene  # an evicted scene's dialogues end with it: memory stays bounded
    scene_errors = {
        404: {"model": ErrorBody, "description": "Unknown scene, or view, session or track of it."},
        503: {"model": ErrorBody, "description": "The scene's run cannot be loaded, or too many dialogue "
              "sessions are open."},
    }  # fmt: skip

    def at(scene_id: str = Path(..., description="A scene id from GET /scenes.")) -> _At:
        return _At(
            scene_id, f"/scenes/{scene_id}", lambda: runs.get(scene_id), lambda: runs.path_of(scene_id)
        )

    @app.get("/health", response_model=FleetHealthOut)
    def health() -> dict[str, Any]:
        """Liveness and what is being served (no token needed)."""
        return {
            "status": "ok",
            "scenes": len(runs.runs()),
            "loaded": runs.loaded(),
            "max_loaded": runs.max_loaded,
            "loads": runs.loads,
            "sessions": len(sessions),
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


def resolve_token(host: str, token: str | None) -> str | None:
    """The bearer token: ``token`` or $SAAF_TOKEN; binding beyond loopback without one is refused."""
    token = token if token is not None else os.environ.get("SAAF_TOKEN") or None
    if token is None and not is_loopback(host):
        raise SaafError("--host", f"{host} is reachable from other machines: give --token or set SAAF_TOKEN")
    return token


def serve(
    field: LanguageField,
    /,
    config: ServeConfig | None = None,
    sock: socket.socket | None = None,
    **settings: Any,
) -> None:
    """Run the API with uvicorn until interrupted. ``sock``: an already bound socket (from
    :func:`bind_socket`, so that the CLI reports a busy port before it prints anything else)."""
    import uvicorn

    config = _config(config, settings)
    config = dataclasses.replace(config, token=resolve_token(config.host, config.token))
    app = create_app(field, config)
    sock = sock or bind_socket(config.host, config.port)
    # Lazy loads (the text encoder: 10 s; the rasterizer extension) happen here, not inside a request.
    warm = getattr(field.encoder, "encode_texts", None)
    if warm is not None:
        warm(["object"])
    field.overlay(0, None)
    server = uvicorn.Server(uvicorn.Config(app, log_level="info"))
    server.run(sockets=[sock])


def serve_runs(
    runs: RunCache, /, config: ServeConfig | None = None, sock: socket.socket | None = None, **settings: Any
) -> None:
    """Run the many-runs API (:func:`create_runs_app`) with uvicorn until interrupted; fields load on
    their first request."""
    import uvicorn

    config = _config(config, settings)
    config = dataclasses.replace(config, token=resolve_token(config.host, config.token))
    app = create_runs_app(runs, config)
    sock = sock or bind_socket(config.host, config.port)
    # The C++ rasterizer is built (once per kernel version) here, not by the first requests: two requests
    # on two scenes at once each started the ~30 s build, and nothing was answered meanwhile.
    try:
        from saaf.splat.cpu import load_extension

        load_extension()
    except SaafError as e:  # renders fall back as the splat's backend decides; say why here
        log.warning("%s", e)
    server = uvicorn.Server(uvicorn.Config(app, log_level="info"))
    server.run(sockets=[sock])
