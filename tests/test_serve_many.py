"""``saaf serve RUNS_DIR``: one server for a folder of runs, through a real client (uvicorn in a thread,
httpx): /scenes lists both runs, queries and clarifications are answered per scene, and --max-loaded 1
evicts the least recently used run, ending its pending sessions (memory stays at one field)."""

from __future__ import annotations

import shutil
import sys

import httpx
import pytest

from saaf.app.server import RunCache, create_runs_app, find_runs
from saaf.errors import SaafError
from test_server import serve
from tiny_runs import tiny_config, tiny_scene

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def runs_dir(tmp_path_factory):
    """RUNS/kitchen and RUNS/office fitted (tiny), and RUNS/unfinished: a run whose field never ran."""
    from saaf.app.fit import fit
    from saaf.scene.load import SceneSpec

    root = tmp_path_factory.mktemp("serve_many")
    runs = root / "runs"
    for name, seed in (("kitchen", 5), ("office", 1)):
        scene = tiny_scene(root / "scenes" / name, seed)
        fit(SceneSpec(scene, test_every=4, downscale=1), runs / name, config=tiny_config())
    shutil.copytree(runs / "office", runs / "unfinished")
    shutil.rmtree(runs / "unfinished" / "field")
    return runs


@pytest.fixture(scope="module")
def server(runs_dir):
    cache = RunCache(runs_dir, max_loaded=1)
    srv, thread, port = serve(create_runs_app(cache, session_ttl=30.0))
    yield cache, f"http://127.0.0.1:{port}"
    srv.should_exit = True
    thread.join(timeout=10)


def test_scenes_lists_every_finished_run_without_loading(server, runs_dir):
    cache, url = server
    assert sorted(find_runs(runs_dir)) == ["kitchen", "office"]  # 'unfinished' has no field stage
    r = httpx.get(f"{url}/scenes", timeout=60)
    assert r.status_code == 200
    scenes = {s["id"]: s for s in r.json()["scenes"]}
    assert sorted(scenes) == ["kitchen", "office"]
    for s in scenes.values():
        assert s["views"] == 8 and s["objects"] >= 3 and s["tracks"] >= s["objects"]
    assert cache.loads == 0 and httpx.get(f"{url}/health").json()["loaded"] == []
    spec = httpx.get(f"{url}/openapi.json").json()
    assert {"/scenes", "/scenes/{scene_id}/query", "/scenes/{scene_id}/clarify"} <= set(spec["paths"])


def test_queries_on_two_scenes_and_eviction(server):
    cache, url = server
    # an ambiguous query on the kitchen opens a session of the kitchen
    r = httpx.post(f"{url}/scenes/kitchen/query", json={"text": "apple"}, timeout=120)
    assert r.status_code == 200, r.text
    q = r.json()
    assert q["kind"] == "question" and q["session_id"] and len(q["candidates"]) >= 2
    assert all("apple" in c["label"] for c in q["candidates"])
    assert httpx.get(f"{url}/health").json()["loaded"] == ["kitchen"]

    # the office answers too, with its own views and masks; --max-loaded 1 evicts the kitchen
    r = httpx.post(f"{url}/scenes/office/query", json={"text": "red apple", "view": 1}, timeout=120)
    assert r.status_code == 200, r.text
    b = r.json()
    assert b["kind"] in ("answer", "question") and b["candidates"]
    health = httpx.get(f"{url}/health").json()
    assert health["loaded"] == ["office"] and health["max_loaded"] == 1 and cache.loads == 2
    assert health["in_memory"] == 1  # the kitchen's field went with its pending session
    if b["kind"] == "answer":
        assert b["mask_png"].startswith("/scenes/office/views/1.png?track_id=")
        png = httpx.get(f"{url}{b['mask_png']}", timeout=60)
        assert png.status_code == 200 and png.content[:4] == b"\x89PNG"

    # the kitchen's eviction ended its pending session (it would have kept the kitchen in memory)
    sid = q["session_id"]
    gone = httpx.post(f"{url}/scenes/kitchen/clarify", json={"session_id": sid, "reply": "1"}, timeout=120)
    assert gone.status_code == 404 and cache.loads == 2
    assert httpx.get(f"{url}/health").json()["sessions"] == 0

    # a session belongs to its scene, and is answered there
    r = httpx.post(f"{url}/scenes/kitchen/query", json={"text": "apple"}, timeout=120)
    sid = r.json()["session_id"]
    wrong = httpx.post(f"{url}/scenes/office/clarify", json={"session_id": sid, "reply": "1"})
    assert wrong.status_code == 404
    a = httpx.post(f"{url}/scenes/kitchen/clarify", json={"session_id": sid, "reply": "1"}, timeout=120)
    assert a.status_code == 200, a.text
    ans = a.json()
    assert ans["kind"] == "answer" and ans["session_id"] is None
    assert ans["track_id"] == q["candidates"][0]["track_id"]
    assert cache.loads == 3 and httpx.get(f"{url}/health").json()["loaded"] == ["kitchen"]

    # nothing holds the kitchen: evicted again, it is freed and read again
    httpx.post(f"{url}/scenes/office/query", json={"text": "rubber duck"}, timeout=120)
    loads = cache.loads
    r = httpx.post(f"{url}/scenes/kitchen/query", json={"text": "rubber duck"}, timeout=120)
    assert r.status_code == 200 and cache.loads == loads + 1
    assert httpx.get(f"{url}/health").json()["loads"] == cache.loads


def test_bad_requests(server):
    _, url = server
    r = httpx.post(f"{url}/scenes/nowhere/query", json={"text": "apple"})
    assert r.status_code == 404 and "GET /scenes" in r.json()["detail"]
    r = httpx.post(f"{url}/scenes/office/query", json={"text": "apple", "view": 8}, timeout=120)
    # the schema cannot bound a view (scenes differ): past the scene's views is a 404 naming them
    assert r.status_code == 404 and r.json()["detail"] == "scene 'office' has views 0..7, not 8"
    r = httpx.get(f"{url}/scenes/office/views/8.png", timeout=120)
    assert r.status_code == 404
    r = httpx.post(f"{url}/scenes/office/query", json={"text": "\x85\u3000"})  # Python's whitespace
    assert r.status_code == 422
    r = httpx.post(f"{url}/scenes/office/query", json={"text": "   "})
    assert r.status_code == 422
    r = httpx.post(f"{url}/scenes/unfinished/query", json={"text": "apple"})
    assert r.status_code == 404


def test_token_guards_every_scene_route(runs_dir):
    app = create_runs_app(RunCache(runs_dir, max_loaded=1), token="s3cret")
    srv, thread, port = serve(app)
    try:
        url = f"http://127.0.0.1:{port}"
        assert httpx.get(f"{url}/health").status_code == 200
        assert httpx.get(f"{url}/scenes").status_code == 401
        assert httpx.post(f"{url}/scenes/office/query", json={"text": "apple"}).status_code == 401
        ok = httpx.get(f"{url}/scenes", headers={"Authorization": "Bearer s3cret"}, timeout=60)
        assert ok.status_code == 200 and len(ok.json()["scenes"]) == 2
    finally:
        srv.should_exit = True
        thread.join(timeout=10)


def test_cli_refuses_a_folder_without_runs(tmp_path, capsys):
    from saaf.app.cli import main

    with pytest.raises(SaafError, match="--max-loaded"):
        RunCache(tmp_path, max_loaded=0)
    old, sys.argv = sys.argv, ["saaf", "serve", str(tmp_path), "--port", "1"]
    try:
        with pytest.raises(SystemExit) as e:
            main()
    finally:
        sys.argv = old
    assert e.value.code == 2
    want = f"error: {tmp_path}: holds no run folder with a 'field' stage (run.json and RUN/field/)"
    assert capsys.readouterr().err.strip() == want


@pytest.fixture(scope="module")
def broken_runs(runs_dir, tmp_path_factory):
    """A folder of copies of the office: one intact, and runs each with one corrupt file."""
    root = tmp_path_factory.mktemp("broken_runs") / "runs"
    for name in ("good", "bad_field", "bad_labels", "bad_calibration", "bad_splat"):
        shutil.copytree(runs_dir / "office", root / name)
    (root / "bad_field" / "field" / "language.pt").write_bytes(b"not a checkpoint")
    for p in (root / "bad_labels" / "labels").glob("*.json"):
        p.write_text("{not json", encoding="utf-8")
    for p in (root / "bad_calibration" / "calibration").glob("*.json"):
        p.write_text('{"tau": "high"}', encoding="utf-8")
    for p in (root / "bad_splat" / "splat").iterdir():
        if p.is_file():
            p.write_bytes(b"\x00" * 16)
    return root


def _no_server_path(text: str, root) -> None:
    """No absolute path of the server in ``text``: not the runs' tmp folder, nor any folder above it."""
    assert str(root) not in text and str(root.parent) not in text, text
    assert "/tmp/" not in text and "pytest-of-" not in text, text


def test_broken_runs_answer_without_a_server_path(broken_runs):
    from fastapi.testclient import TestClient

    cache = RunCache(broken_runs, max_loaded=2)
    c = TestClient(create_runs_app(cache), raise_server_exceptions=False)
    scenes = c.get("/scenes")
    assert scenes.status_code == 200
    _no_server_path(scenes.text, broken_runs)
    assert "good" in {s["id"] for s in scenes.json()["scenes"]}
    ok = c.post("/scenes/good/query", json={"text": "rubber duck"})
    assert ok.status_code == 200, ok.text
    for name in sorted(cache.runs()):
        if name == "good":
            continue
        for r in (
            c.post(f"/scenes/{name}/query", json={"text": "apple"}),
            c.post(f"/scenes/{name}/query", json={"text": "rubber duck", "view": 1}),
            c.get(f"/scenes/{name}/views/0.png"),
            c.get(f"/scenes/{name}/views/1.png", params={"track_id": 1}),
            c.post(f"/scenes/{name}/clarify", json={"session_id": "0" * 32, "reply": "1"}),
        ):
            _no_server_path(r.text, broken_runs)
            assert r.status_code != 500, (name, r.text)  # a broken run is the client's 503, not a crash
        _no_server_path(c.get("/health").text, broken_runs)


def _saaf() -> str:
    import pathlib

    exe = pathlib.Path(sys.executable).parent / "saaf"
    return str(exe) if exe.exists() else "saaf"


def _wait_for_health(proc, url: str, deadline: float, until_ok: bool):
    """Poll GET /health until it answers (any status) or, with ``until_ok``, until it says "ok"; the
    pause between polls is a wait on the process (which fails the test at once if it exits)."""
    import subprocess
    import time

    while True:
        assert time.monotonic() < deadline, f"no {'ok' if until_ok else 'answer'} from {url}/health in time"
        try:
            r = httpx.get(f"{url}/health", timeout=10)
            if not until_ok or (r.status_code == 200 and r.json()["status"] == "ok"):
                return r
            assert r.status_code == 503 and r.json()["status"] == "loading", r.text
        except httpx.TransportError:
            pass  # not listening yet
        try:
            code = proc.wait(timeout=0.25)
        except subprocess.TimeoutExpired:
            continue
        raise AssertionError(f"saaf serve exited with {code} before /health said ok")


def _serve_process(run, tmp_path):
    import subprocess

    from test_server import _free_port

    port = _free_port()
    log = open(tmp_path / "serve.log", "wb")  # noqa: SIM115 - closed by the caller's finally
    proc = subprocess.Popen(
        [_saaf(), "serve", str(run), "--port", str(port)], stdout=log, stderr=subprocess.STDOUT
    )
    return proc, f"http://127.0.0.1:{port}", log


def test_saaf_serve_answers_health_while_loading_then_ok(runs_dir, tmp_path):
    import time

    proc, url, log = _serve_process(runs_dir / "office", tmp_path)
    try:
        first = _wait_for_health(proc, url, time.monotonic() + 240, until_ok=False)
        assert first.status_code in (200, 503) and first.json()["status"] in ("ok", "loading")
        assert first.json()["views"] == 8  # the port answers with the scene's views before the load ends
        ok = _wait_for_health(proc, url, time.monotonic() + 300, until_ok=True)
        assert ok.json()["tracks"] >= 3 and ok.json()["gaussians"] > 0
        r = httpx.post(f"{url}/query", json={"text": "apple"}, timeout=120)
        assert r.status_code == 200 and r.json()["kind"] in ("question", "answer"), r.text
    finally:
        proc.terminate()
        proc.wait(timeout=60)
        log.close()


@pytest.mark.parametrize(
    "name,says", [("bad_field", "language.pt"), ("bad_calibration", "holds no 'scorer'")]
)
def test_saaf_serve_on_a_broken_run_exits_2_with_one_line(broken_runs, tmp_path, name, says):
    """The port opens, the load fails in the background, the server stops: one error line, exit 2."""
    proc, url, log = _serve_process(broken_runs / name, tmp_path)
    try:
        code = proc.wait(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
        log.close()
    out = (tmp_path / "serve.log").read_text(encoding="utf-8", errors="replace")
    assert code == 2, out
    assert "Traceback" not in out, out
    errors = [line for line in out.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and says in errors[0], out


def test_saaf_serve_runs_answers_health_then_ok_and_queries(runs_dir, tmp_path):
    """``saaf serve RUNS``: the port answers while the rasterizer is built, then "ok"; a scene's query
    loads it, and /health counts it in memory."""
    import time

    proc, url, log = _serve_process(runs_dir, tmp_path)
    try:
        first = _wait_for_health(proc, url, time.monotonic() + 240, until_ok=False)
        assert first.json()["status"] in ("ok", "loading") and first.json()["scenes"] == 2
        ok = _wait_for_health(proc, url, time.monotonic() + 300, until_ok=True).json()
        assert ok["loaded"] == [] and ok["in_memory"] == 0 and ok["detail"] is None
        r = httpx.post(f"{url}/scenes/office/query", json={"text": "rubber duck"}, timeout=120)
        assert r.status_code == 200, r.text
        health = httpx.get(f"{url}/health", timeout=30).json()
        assert health["loaded"] == ["office"] and health["in_memory"] == 1
    finally:
        proc.terminate()
        proc.wait(timeout=60)
        log.close()
