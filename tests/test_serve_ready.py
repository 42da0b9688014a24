"""Readiness (issue 25): the port answers at once while the field loads in the background; /health says
"loading" (503, Retry-After) and every scene route 503 until queries can be answered, then "ok"; a load
that fails is "failed" with a reason naming no server path, and stops ``serve`` with its error.

Each test waits on a condition (an Event, ``Readiness.wait``), never on a sleep."""

from __future__ import annotations

import threading

import pytest
from fastapi.testclient import TestClient

from saaf.app.server import Readiness, RunCache, bind_socket, create_app, create_runs_app, serve
from saaf.errors import SaafError
from saaf.pipeline import Run
from test_query_fakes import fake_field
from test_server import _free_port

WAIT = 120.0  # seconds: generous, the machine may be loaded


def _loading(tmp_path, field=None):
    """A Readiness whose work waits on the returned Event, then gives the fake field."""
    go = threading.Event()
    field = field or fake_field(tmp_path / "scene")

    def work():
        assert go.wait(WAIT), "the test never let the load finish"
        return field

    return Readiness(work), go


def test_health_says_loading_until_the_field_is_loaded(tmp_path):
    ready, go = _loading(tmp_path)
    app = create_app(ready, num_views=2)
    c = TestClient(app)
    ready.start()
    assert ready.status == "loading"
    r = c.get("/health")
    assert r.status_code == 503 and r.headers["Retry-After"] == str(Readiness.RETRY_AFTER)
    body = r.json()
    assert body["status"] == "loading" and body["views"] == 2 and body["sessions"] == 0
    assert body["tracks"] is None and body["gaussians"] is None and body["detail"] is None
    for r in (c.post("/query", json={"text": "yellow duck"}), c.get("/views/0.png")):
        assert r.status_code == 503 and "Retry-After" in r.headers
        assert "loading the field" in r.json()["detail"] and "/health" in r.json()["detail"]
    # the schema is there at once, its view range from num_views
    spec = c.get("/openapi.json").json()
    assert "503" in spec["paths"]["/health"]["get"]["responses"]
    assert c.post("/query", json={"text": "duck", "view": 2}).status_code == 422  # schema: 0..1

    go.set()
    assert ready.wait(WAIT) and ready.status == "ok" and ready.seconds is not None
    r = c.get("/health")
    assert r.status_code == 200 and "Retry-After" not in r.headers
    assert r.json()["status"] == "ok" and r.json()["tracks"] == 3 and r.json()["gaussians"] > 0
    b = c.post("/query", json={"text": "yellow duck", "view": 1}).json()
    assert b["kind"] == "answer" and b["track_id"] == 3
    assert c.get("/views/1.png").status_code == 200


def test_a_field_still_loading_needs_its_views(tmp_path):
    ready, go = _loading(tmp_path)
    with pytest.raises(SaafError, match="num_views"):
        create_app(ready)
    with pytest.raises(SaafError, match="no views"):
        create_app(ready, num_views=0)
    go.set()


def test_a_loaded_field_is_ready_at_once(tmp_path):
    c = TestClient(create_app(Readiness.of(fake_field(tmp_path))))
    assert c.get("/health").json()["status"] == "ok"


@pytest.mark.parametrize("kind", ["saaf", "other"])
def test_a_failed_load_is_failed_with_no_server_path(tmp_path, kind):
    run = tmp_path / "runs" / "kitchen"

    def work():
        if kind == "saaf":
            raise SaafError(run / "field" / "language.pt", f"not a checkpoint (read from {run}/field)")
        raise RuntimeError(f"cannot open {run}/field/language.pt")

    failed = []
    ready = Readiness(work)
    # on_fail (serve: stop the server) runs before a waiter sees the failure, not after
    ready.on_fail = lambda e: failed.append((e, ready.wait(0)))
    c = TestClient(create_app(ready, num_views=2))
    ready.start()
    assert ready.wait(WAIT) and ready.status == "failed"
    assert len(failed) == 1 and failed[0][0] is ready.error and failed[0][1] is False
    r = c.get("/health")
    assert r.status_code == 503 and "Retry-After" not in r.headers  # retrying will not help
    body = r.json()
    assert body["status"] == "failed" and body["tracks"] is None
    want = (
        "language.pt: not a checkpoint (read from field)"
        if kind == "saaf"
        else "internal error: RuntimeError"
    )
    assert body["detail"] == want
    q = c.post("/query", json={"text": "yellow duck"})
    assert q.status_code == 503 and q.json()["detail"].endswith(want)
    for resp in (r, q, c.get("/views/0.png")):
        assert str(tmp_path) not in resp.text and "/runs/" not in resp.text


def test_a_failure_names_files_relative_to_its_run(tmp_path):
    run = tmp_path / "runs" / "kitchen"

    def work():
        raise SaafError(run / "field" / "language.pt", f"unreadable (under {run})")

    ready = Readiness(work, run=run).start()
    assert ready.wait(WAIT)
    assert ready.problem() == "field/language.pt: unreadable (under .)"


def test_the_many_runs_server_is_loading_while_it_warms_up(tmp_path):
    scene = tmp_path / "scene"
    scene.mkdir()
    run = Run.create(tmp_path / "runs" / "kitchen", scene)
    run.run_stage("field", {}, [], lambda out, work: (out / "language.pt").write_bytes(b"x"))
    go = threading.Event()
    ready = Readiness(lambda: go.wait(WAIT), what="the rasterizer")
    cache = RunCache(tmp_path / "runs", max_loaded=1, loader=lambda path: fake_field(path / "fake"))
    c = TestClient(create_runs_app(cache, ready=ready))
    ready.start()
    r = c.get("/health")
    assert r.status_code == 503 and r.json()["status"] == "loading" and "Retry-After" in r.headers
    assert r.json()["scenes"] == 1 and r.json()["in_memory"] == 0
    q = c.post("/scenes/kitchen/query", json={"text": "yellow duck"})
    assert q.status_code == 503 and "the rasterizer" in q.json()["detail"] and "Retry-After" in q.headers
    assert cache.loads == 0  # nothing is loaded while the server warms up
    go.set()
    assert ready.wait(WAIT)
    assert c.get("/health").json()["status"] == "ok"
    q = c.post("/scenes/kitchen/query", json={"text": "yellow duck"})
    assert q.status_code == 200 and q.json()["track_id"] == 3


def test_serve_stops_and_raises_when_the_load_fails(tmp_path):
    """``serve`` binds, answers while loading, and ends with the load's error (the CLI's exit 2)."""
    run = tmp_path / "run"

    def load():
        raise SaafError(run / "field" / "language.pt", "not a checkpoint")

    sock = bind_socket("127.0.0.1", _free_port())
    raised: list[BaseException] = []

    def main():
        try:
            serve(load, sock=sock, num_views=2)
        except BaseException as e:  # noqa: BLE001 - the test reads it
            raised.append(e)

    thread = threading.Thread(target=main, daemon=True)
    thread.start()
    thread.join(WAIT)
    assert not thread.is_alive(), "serve did not stop after a failed load"
    assert len(raised) == 1 and isinstance(raised[0], SaafError)
    assert raised[0].where == str(run / "field" / "language.pt")


def test_the_warm_up_loads_what_the_first_query_would(tmp_path, monkeypatch):
    """``serve``'s background work leaves nothing for the first query to load: the text encoder, the
    rasterizer (a first render) and the parser's WordNet (4 s, once found inside the first query)."""
    import importlib

    from saaf.app.server import _warm, _warm_runs

    parse_module = importlib.import_module("saaf.query.parse")  # (saaf.query.parse is also a function)

    field = fake_field(tmp_path)
    for warm in (lambda: _warm(field), _warm_runs):
        parse_module._wordnet.cache_clear()
        parse_module.singular.cache_clear()
        warm()
        assert parse_module._wordnet.cache_info().currsize == 1
