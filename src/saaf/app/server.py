"""``saaf serve``: a JSON HTTP API for robots on top of a language field (FastAPI).

POST /query {text, view?} -> result with a session id; POST /clarify {session_id, reply} narrows a pending
ambiguous query; GET /views/{i}.png?session_id=... renders view i with the session's mask; GET /health.
Every request is validated (422), bodies over ``max_body`` bytes are refused (413), unknown sessions are 404,
and an unexpected exception is logged and answered as a JSON error instead of a bare traceback.
"""

from __future__ import annotations

import io
import logging
import secrets
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from fastapi import FastAPI, HTTPException, Query, Request
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, Field

from saaf.errors import SaafError
from saaf.query.dialogue import Dialogue, Turn
from saaf.query.field import LanguageField

log = logging.getLogger("saaf.server")

MAX_TEXT = 1000


class QueryRequest(BaseModel):
    """A query: the text and, optionally, the view to compute the mask in."""

    text: str = Field(..., min_length=1, max_length=MAX_TEXT, description="The object query.")
    view: int | None = Field(None, ge=0, description="Scene view index for the mask (none: no mask).")


class ClarifyRequest(BaseModel):
    """The user's reply to a clarification question of session ``session_id``."""

    session_id: str = Field(..., min_length=1, max_length=64, description="From the /query answer.")
    reply: str = Field(..., min_length=1, max_length=MAX_TEXT, description="e.g. 'the green one' or '2'.")


@dataclass
class _Session:
    dialogue: Dialogue
    last: Turn | None
    used: float


class Sessions:
    """Dialogue sessions by id, safe for concurrent requests, dropped after ``ttl`` seconds unused."""

    def __init__(self, ttl: float, max_sessions: int) -> None:
        self.ttl = ttl
        self.max_sessions = max_sessions
        self._items: dict[str, _Session] = {}
        self._lock = threading.Lock()

    def _expire(self, now: float) -> None:
        for sid in [s for s, v in self._items.items() if now - v.used > self.ttl]:
            del self._items[sid]
        while len(self._items) >= self.max_sessions:
            del self._items[min(self._items, key=lambda s: self._items[s].used)]

    def new(self, dialogue: Dialogue) -> tuple[str, _Session]:
        with self._lock:
            now = time.monotonic()
            self._expire(now)
            sid = secrets.token_hex(8)
            sess = _Session(dialogue, None, now)
            self._items[sid] = sess
            return sid, sess

    def get(self, sid: str) -> _Session:
        with self._lock:
            now = time.monotonic()
            self._expire(now)
            sess = self._items.get(sid)
            if sess is None:
                raise HTTPException(404, f"unknown or expired session {sid!r}")
            sess.used = now
            return sess

    def __len__(self) -> int:
        return len(self._items)


def _turn_json(sid: str, turn: Turn) -> dict[str, Any]:
    res = turn.result
    body: dict[str, Any] = {
        "session_id": sid,
        "kind": turn.kind,
        "message": turn.text,
        "question": turn.text if turn.kind == "question" else None,
        "candidates": [{"number": k, "track_id": c.track_id, "label": c.label, "score": round(c.score, 4)}
                       for k, c in enumerate(turn.candidates, 1)],
    }  # fmt: skip
    if res is not None:
        d = res.to_dict(mask="rle")
        body.update(
            {k: d[k] for k in ("text", "view", "ambiguous", "norm", "score", "track_id", "box", "centroid")}
        )
        body["num_gaussians"] = d["num_gaussians"]
        body["timings_ms"] = d["timings_ms"]
        body["mask"] = d.get("mask")
        body["mask_png"] = None if res.view is None else f"/views/{res.view}.png?session_id={sid}"
    return body


def create_app(
    field: LanguageField, session_ttl: float = 600.0, max_sessions: int = 1000, max_body: int = 64 * 1024
) -> FastAPI:
    """The FastAPI app serving ``field``. Field computations are serialised by one lock (torch renders and
    the feature-map cache are not shared safely between threads); sessions have their own lock."""
    app = FastAPI(
        title="saaf",
        description="Ambiguity-aware 3D object retrieval on a Gaussian-splatting language field.",
        version="1",
    )
    sessions = Sessions(session_ttl, max_sessions)
    field_lock = threading.Lock()
    num_views = len(field.scene.frames)

    def check_view(view: int | None) -> None:
        if view is not None and not 0 <= view < num_views:
            raise HTTPException(422, f"view {view} out of range; the scene has views 0..{num_views - 1}")

    @app.middleware("http")
    async def limit_body(request: Request, call_next):
        length = request.headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > max_body):
            return JSONResponse({"detail": f"request body over {max_body} bytes"}, status_code=413)
        return await call_next(request)

    @app.exception_handler(SaafError)
    async def saaf_error(request: Request, exc: SaafError) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=422)

    @app.exception_handler(Exception)
    async def unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unexpected error on %s %s", request.method, request.url.path)
        return JSONResponse({"detail": f"internal error: {type(exc).__name__}"}, status_code=500)

    @app.get("/health")
    def health() -> dict[str, Any]:
        """Liveness and what is being served."""
        return {
            "status": "ok",
            "views": num_views,
            "tracks": len(field.track_ids),
            "gaussians": int(len(field.features)),
            "sessions": len(sessions),
            "simulated_encoder": bool(getattr(field.encoder, "simulated", False)),
        }

    @app.post("/query")
    def query(req: QueryRequest) -> dict[str, Any]:
        """Answer a query; an ambiguous one returns a clarification question and the candidates."""
        check_view(req.view)
        if not req.text.strip():
            raise HTTPException(422, "empty query text")
        dialogue = Dialogue(field, view=req.view)
        with field_lock:
            turn = dialogue.say(req.text)
        sid, sess = sessions.new(dialogue)
        sess.last = turn
        return _turn_json(sid, turn)

    @app.post("/clarify")
    def clarify(req: ClarifyRequest) -> dict[str, Any]:
        """Reply to the pending question of a session (a number, a label, or a description)."""
        sess = sessions.get(req.session_id)
        if not req.reply.strip():
            raise HTTPException(422, "empty reply")
        with field_lock:
            turn = sess.dialogue.say(req.reply)
        sess.last = turn
        return _turn_json(req.session_id, turn)

    @app.get("/views/{view}.png", response_class=Response)
    def view_png(
        view: int,
        session_id: str | None = Query(None, max_length=64, description="Overlay this session's mask."),
    ) -> Response:
        """The rendered view, with the session's current mask overlaid when a session is given."""
        check_view(view)
        mask = None
        if session_id is not None:
            sess = sessions.get(session_id)
            res = sess.last.result if sess.last is not None else None
            if res is not None:
                with field_lock:
                    mask = res.mask if res.view == view else field.query_code(res.code, view).mask
        with field_lock:
            img = field.overlay(view, mask)
        return Response(_png(img), media_type="image/png")

    return app


def _png(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


def serve(
    field: LanguageField, host: str = "127.0.0.1", port: int = 8000, session_ttl: float = 600.0
) -> None:
    """Run the API with uvicorn until interrupted."""
    import uvicorn

    uvicorn.run(create_app(field, session_ttl=session_ttl), host=host, port=port, log_level="info")
