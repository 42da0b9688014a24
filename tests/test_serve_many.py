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
