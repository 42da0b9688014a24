"""The HTTP API through a real client: uvicorn in a thread on a free port, httpx against it."""

from __future__ import annotations

import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest
import uvicorn
from fastapi.testclient import TestClient

from saaf.app.server import bind_socket, create_app, resolve_token
from saaf.errors import SaafError
from test_query_fakes import fake_field


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve(app, log_level: str = "warning") -> tuple[uvicorn.Server, threading.Thread, int]:
    """Run ``app`` on a free loopback port in a daemon thread; return once it accepts connections."""
    port = _free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level=log_level))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:
        assert time.monotonic() < deadline, "server did not start"
        time.sleep(0.05)
    return server, thread, port


@pytest.fixture(scope="module")
def base_url(tmp_path_factory):
    field = fake_field(tmp_path_factory.mktemp("scene"))
    field.overlay(
        0, None
    )  # build/load the rasterizer before the clients' timeouts run (first use compiles it)
    server, thread, port = serve(create_app(field))
    yield f"http://127.0.0.1:{port}"
    server.should_exit = True
    thread.join(timeout=10)


def test_health_and_openapi(base_url):
    r = httpx.get(f"{base_url}/health")
    assert r.status_code == 200 and r.json()["status"] == "ok" and r.json()["tracks"] == 3
    spec = httpx.get(f"{base_url}/openapi.json").json()
    assert {"/query", "/clarify", "/views/{view}.png", "/health"} <= set(spec["paths"])


def test_ambiguous_query_then_clarify(base_url):
    r = httpx.post(f"{base_url}/query", json={"text": "apple"})
    assert r.status_code == 200
    body = r.json()
    assert body["ambiguous"] is True and body["kind"] == "question"
    assert body["question"] == "I see a red apple and a green apple — which one?"
    assert [c["track_id"] for c in body["candidates"]] == [1, 2] or [
        c["track_id"] for c in body["candidates"]
    ] == [2, 1]
    r2 = httpx.post(f"{base_url}/clarify", json={"session_id": body["session_id"], "reply": "the green one"})
    assert r2.status_code == 200
    b2 = r2.json()
    assert b2["kind"] == "answer" and b2["track_id"] == 2 and b2["ambiguous"] is False
    assert len(b2["centroid"]) == 3 and len(b2["box"]) == 2


def test_specific_query_answers(base_url):
    b = httpx.post(f"{base_url}/query", json={"text": "yellow duck", "view": 1}).json()
    assert b["kind"] == "answer" and b["track_id"] == 3 and b["question"] is None
    assert b["session_id"] is None  # a specific answer opens no session
    assert b["mask_png"] == "/views/1.png?track_id=3"
    r = httpx.get(f"{base_url}{b['mask_png']}")
    assert r.status_code == 200 and r.content[:4] == b"\x89PNG"


@pytest.mark.parametrize(
    "payload,status",
    [({"text": ""}, 422), ({"text": "x" * 10_000}, 422), ({"text": "duck", "view": 99}, 422),
     ({"text": "duck", "view": -1}, 422), ({"view": 0}, 422), ({"text": 5}, 422), ({"text": "   "}, 422),
     ({"text": "duck", "view": False}, 422), ({"text": "duck", "view": "1"}, 422), ({"text": "\x1c"}, 422),
     ([1, 2], 422)],
)  # fmt: skip
def test_bad_queries_are_4xx(base_url, payload, status):
    r = httpx.post(f"{base_url}/query", json=payload)
    assert r.status_code == status, r.text
    detail = r.json()["detail"]
    # Every 422 is the schema's list of {loc, msg, type} and never carries the input back.
    assert isinstance(detail, list) and detail and all(set(d) == {"loc", "msg", "type"} for d in detail)


@pytest.mark.parametrize(
    "raw",
    [b'{"text": "\\ud800"}', b'{"text": "duck", "view": 1e400}', b'{"text": "\xff\xfe"}',
     b'{"session_id": "\\udcff", "reply": "x"}'],
)  # fmt: skip
def test_undecodable_input_is_422_without_echo(base_url, raw):
    path = "/clarify" if b"session_id" in raw else "/query"
    r = httpx.post(f"{base_url}{path}", content=raw, headers={"content-type": "application/json"})
    assert "ud800" not in r.text and "udcff" not in r.text and "1e400" not in r.text and "inf" not in r.text
    if raw.startswith(b'{"text": "\xff'):  # not UTF-8: FastAPI's 400, stated in the schema
        assert r.status_code == 400 and r.json() == {"detail": "There was an error parsing the body"}
    else:
        assert r.status_code == 422, r.text
        assert isinstance(r.json()["detail"], list)


def test_chunked_body_over_limit_is_413(base_url):
    sent = []

    def chunks():
        for _ in range(400):  # 400 x 64 KiB = 25 MiB offered; the server stops after 64 KiB
            sent.append(1)
            yield b"a" * 65536

    try:
        r = httpx.post(f"{base_url}/query", content=chunks(), headers={"content-type": "application/json"})
        assert r.status_code == 413
    except httpx.HTTPError:
        pass  # the server may close the connection while the client is still sending
    assert len(sent) < 400


def test_malformed_json_and_oversized_body(base_url):
    r = httpx.post(f"{base_url}/query", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 422
    big = b'{"text": "' + b"a" * 100_000 + b'"}'
    r = httpx.post(f"{base_url}/query", content=big, headers={"content-type": "application/json"})
    assert r.status_code == 413


def test_unknown_session_is_404(base_url):
    r = httpx.post(f"{base_url}/clarify", json={"session_id": "0" * 32, "reply": "2"})
    assert r.status_code == 404 and r.json() == {"detail": "unknown or expired session"}
    r = httpx.post(f"{base_url}/clarify", json={"session_id": "nope", "reply": "2"})
    assert r.status_code == 422  # not even a session id (the schema's pattern)
    assert httpx.get(f"{base_url}/views/0.png", params={"track_id": 99}).status_code == 404
    assert httpx.get(f"{base_url}/views/9.png").status_code == 422


def test_view_png(base_url):
    r = httpx.get(f"{base_url}/views/1.png")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    assert r.content[:8] == b"\x89PNG\r\n\x1a\n"


def test_concurrent_requests(base_url):
    texts = ["apple", "red apple", "green apple", "yellow duck"] * 6

    def one(t):
        with httpx.Client() as c:
            r = c.post(f"{base_url}/query", json={"text": t})
            if r.status_code != 200:
                return r.status_code, None
            b = r.json()
            if b["kind"] == "question":
                r = c.post(f"{base_url}/clarify", json={"session_id": b["session_id"], "reply": "1"})
            return r.status_code, r.json()["track_id"]

    with ThreadPoolExecutor(8) as pool:
        out = list(pool.map(one, texts))
    assert all(code == 200 for code, _ in out)
    expected = {"red apple": 1, "green apple": 2, "yellow duck": 3}
    for t, (_, tid) in zip(texts, out, strict=True):
        if t in expected:
            assert tid == expected[t]
        else:
            assert tid in (1, 2)


def test_openapi_states_statuses_and_ranges(base_url):
    spec = httpx.get(f"{base_url}/openapi.json").json()
    q = spec["paths"]["/query"]["post"]["responses"]
    assert {"200", "413", "422", "429", "503"} <= set(q)
    assert {"404", "422"} <= set(spec["paths"]["/clarify"]["post"]["responses"])
    assert {"200", "404", "422"} <= set(spec["paths"]["/views/{view}.png"]["get"]["responses"])
    view = spec["components"]["schemas"]["QueryRequest"]["properties"]["view"]
    rng = next(a for a in view["anyOf"] if a.get("type") == "integer")
    assert rng["minimum"] == 0 and rng["maximum"] == 1  # the fake scene has 2 views
    assert spec["components"]["schemas"]["ValidationBody"]["properties"]["detail"]["type"] == "array"


def _app(tmp_path, **kw) -> TestClient:
    return TestClient(create_app(fake_field(tmp_path), **kw))


def test_sessions_capped_per_client_never_evicted(tmp_path):
    c = _app(tmp_path, per_client=2, max_sessions=3)
    sids = [c.post("/query", json={"text": "apple"}).json()["session_id"] for _ in range(2)]
    assert all(sids) and len(set(sids)) == 2
    for _ in range(20):  # specific queries open no session, so they never count against the cap
        assert c.post("/query", json={"text": "yellow duck"}).json()["session_id"] is None
    r = c.post("/query", json={"text": "apple"})
    assert r.status_code == 429 and "Retry-After" in r.headers
    # Refused, not evicted: both pending dialogues can still be answered.
    for sid in sids:
        r = c.post("/clarify", json={"session_id": sid, "reply": "the green one"})
        assert r.status_code == 200 and r.json()["track_id"] == 2 and r.json()["session_id"] is None
    # An answered question closes its session: the slots are free again, the old ids are gone.
    assert c.get("/health").json()["sessions"] == 0
    assert c.post("/clarify", json={"session_id": sids[0], "reply": "2"}).status_code == 404
    assert c.post("/query", json={"text": "apple"}).json()["session_id"] is not None


def test_bearer_token(tmp_path):
    c = _app(tmp_path, token="s3cret")
    assert c.get("/health").status_code == 200
    r = c.post("/query", json={"text": "yellow duck"})
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    assert (
        c.post("/query", json={"text": "yellow duck"}, headers={"Authorization": "Bearer nope"}).status_code
        == 401
    )
    ok = c.post("/query", json={"text": "yellow duck"}, headers={"Authorization": "Bearer s3cret"})
    assert ok.status_code == 200 and ok.json()["track_id"] == 3
    assert c.get("/views/0.png").status_code == 401
    assert "401" in c.get("/openapi.json").json()["paths"]["/query"]["post"]["responses"]


def test_bad_settings_and_binding(tmp_path, monkeypatch):
    with pytest.raises(SaafError, match="--session-ttl"):
        create_app(fake_field(tmp_path), session_ttl=-5)
    monkeypatch.delenv("SAAF_TOKEN", raising=False)
    with pytest.raises(SaafError, match="SAAF_TOKEN"):
        resolve_token("0.0.0.0", None)
    assert resolve_token("127.0.0.1", None) is None
    monkeypatch.setenv("SAAF_TOKEN", "t")
    assert resolve_token("0.0.0.0", None) == "t"
    busy = bind_socket("127.0.0.1", _free_port())
    try:
        with pytest.raises(SaafError, match="--port"):
            bind_socket("127.0.0.1", busy.getsockname()[1])
    finally:
        busy.close()
    with pytest.raises(SaafError, match="--host"):
        bind_socket("no-such-host.invalid", 8000)
    with pytest.raises(SaafError, match="--port"):
        bind_socket("127.0.0.1", 70000)


class _Clock:
    """The server module's ``time`` with ``monotonic`` read from ``now`` (the rest is the real module)."""

    def __init__(self) -> None:
        self.now = 1000.0

    def monotonic(self) -> float:
        return self.now

    def __getattr__(self, name: str):
        return getattr(time, name)


def test_sessions_expire(tmp_path, monkeypatch):
    import saaf.app.server

    clock = _Clock()
    monkeypatch.setattr(saaf.app.server, "time", clock)
    c = _app(tmp_path, session_ttl=5.0)
    kept, dropped = (c.post("/query", json={"text": "apple"}).json()["session_id"] for _ in range(2))
    clock.now += 4.9  # within the TTL: the session answers (and its use restarts its TTL)
    assert c.post("/clarify", json={"session_id": kept, "reply": "2"}).status_code == 200
    clock.now += 0.2  # 5.1 s after its last use: gone
    assert c.post("/clarify", json={"session_id": dropped, "reply": "2"}).status_code == 404
