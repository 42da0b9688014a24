"""The HTTP API through a real client: uvicorn in a thread on a free port, httpx against it."""

from __future__ import annotations

import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest
import uvicorn

from saaf.app.server import create_app
from test_query_fakes import fake_field


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def base_url(tmp_path_factory):
    app = create_app(fake_field(tmp_path_factory.mktemp("scene")), session_ttl=5.0)
    port = _free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:
        assert time.monotonic() < deadline, "server did not start"
        time.sleep(0.05)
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
    b = httpx.post(f"{base_url}/query", json={"text": "yellow duck"}).json()
    assert b["kind"] == "answer" and b["track_id"] == 3 and b["question"] is None


@pytest.mark.parametrize(
    "payload,status",
    [({"text": ""}, 422), ({"text": "x" * 10_000}, 422), ({"text": "duck", "view": 99}, 422),
     ({"text": "duck", "view": -1}, 422), ({"view": 0}, 422), ({"text": 5}, 422), ({"text": "   "}, 422)],
)  # fmt: skip
def test_bad_queries_are_4xx(base_url, payload, status):
    r = httpx.post(f"{base_url}/query", json=payload)
    assert r.status_code == status, r.text
    assert "detail" in r.json()


def test_malformed_json_and_oversized_body(base_url):
    r = httpx.post(f"{base_url}/query", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 422
    big = b'{"text": "' + b"a" * 100_000 + b'"}'
    r = httpx.post(f"{base_url}/query", content=big, headers={"content-type": "application/json"})
    assert r.status_code == 413


def test_unknown_session_is_404(base_url):
    r = httpx.post(f"{base_url}/clarify", json={"session_id": "nope", "reply": "2"})
    assert r.status_code == 404
    assert httpx.get(f"{base_url}/views/0.png", params={"session_id": "nope"}).status_code == 404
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


def test_sessions_expire(base_url):
    sid = httpx.post(f"{base_url}/query", json={"text": "apple"}).json()["session_id"]
    time.sleep(5.5)
    assert httpx.post(f"{base_url}/clarify", json={"session_id": sid, "reply": "2"}).status_code == 404
