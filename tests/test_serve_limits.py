"""The fleet server's limits on their own (issue 25): the global session limit degrades by per-client
share instead of locking every newcomer out for a TTL, and a run that cannot be loaded is a 503 that
names no absolute server path."""

from __future__ import annotations

import pytest
from fastapi import HTTPException

from saaf.app.server import RunCache, Sessions
from saaf.errors import SaafError
from saaf.pipeline import Run


def _open(sessions: Sessions, client: str, n: int = 1) -> list[str]:
    return [sessions.new(None, client, None) for _ in range(n)]  # type: ignore[arg-type]


def test_a_full_server_still_gives_a_newcomer_a_slot_from_the_busiest_client():
    s = Sessions(ttl=600.0, max_sessions=6, per_client=6)
    flood = _open(s, "10.0.0.1", 4) + _open(s, "10.0.0.2", 2)  # full
    assert len(s) == 6
    mine = _open(s, "192.168.1.7")  # the flooder's least recently used session makes room
    assert len(s) == 6 and s.get(mine[0]) is not None
    with pytest.raises(HTTPException) as gone:
        s.get(flood[0])
    assert gone.value.status_code == 404
    s.get(flood[1])  # used again: now the flooder's newest, its oldest is flood[2]
    _open(s, "192.168.1.7")  # 3 (flooder) vs 1: the flooder gives up flood[2]
    with pytest.raises(HTTPException):
        s.get(flood[2])
    for sid in (flood[1], flood[3], *flood[4:]):
        s.get(sid)
    # every client now holds two: nobody holds two more than the asker, so the asker is refused
    with pytest.raises(HTTPException) as full:
        _open(s, "192.168.1.7")
    assert full.value.status_code == 503 and "Retry-After" in full.value.headers
    assert len(s) == 6


def test_a_client_never_loses_its_own_sessions_to_its_own_traffic():
    s = Sessions(ttl=600.0, max_sessions=3, per_client=10)
    own = _open(s, "10.0.0.1", 3)
    with pytest.raises(HTTPException) as full:
        _open(s, "10.0.0.1")
    assert full.value.status_code == 503
    assert all(s.get(sid) for sid in own)


def test_a_run_that_cannot_be_loaded_names_no_server_path(tmp_path):
    scene = tmp_path / "scene"
    scene.mkdir()
    run = Run.create(tmp_path / "runs" / "kitchen", scene)
    run.run_stage("field", {}, [], lambda out, work: (out / "language.pt").write_bytes(b"x"))

    def broken(path):
        raise SaafError(path / "field" / "language.pt", f"unreadable checkpoint under {path}")

    cache = RunCache(tmp_path / "runs", max_loaded=1, loader=broken)
    with pytest.raises(HTTPException) as e:
        cache.get("kitchen")
    assert e.value.status_code == 503
    assert str(tmp_path) not in e.value.detail
    assert (
        e.value.detail
        == "scene 'kitchen' cannot be loaded now: field/language.pt: unreadable checkpoint under ."
    )


class _Field:
    """What RunCache reads of a loaded field: its scene's frames and its track ids."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.scene = type("S", (), {"frames": [0, 1]})()
        self.track_ids = [1, 2]


def test_an_evicted_scene_ends_its_sessions_so_memory_stays_at_max_loaded(tmp_path):
    import gc
    import weakref

    from saaf.app.server import create_runs_app

    scene = tmp_path / "scene"
    scene.mkdir()
    for name in ("kitchen", "office"):
        run = Run.create(tmp_path / "runs" / name, scene)
        run.run_stage("field", {}, [], lambda out, work: (out / "language.pt").write_bytes(b"x"))
    alive: list[weakref.ref] = []

    def load(path):
        field = _Field(path.name)
        alive.append(weakref.ref(field))
        return field

    cache = RunCache(tmp_path / "runs", max_loaded=1, loader=load)
    create_runs_app(cache)
    assert cache.on_evict.__func__ is Sessions.close_scene  # the app wires evictions to its sessions
    sessions = Sessions(ttl=600.0, max_sessions=10, per_client=10)  # this test's own, to hold dialogues
    cache.on_evict = sessions.close_scene
    pending = [sessions.new(cache.get("kitchen").field, "10.0.0.1", None, "kitchen") for _ in range(2)]  # type: ignore[arg-type]
    cache.get("office")  # evicts the kitchen: both of its pending dialogues end with it
    gc.collect()
    assert [r() is not None for r in alive] == [False, True]  # one field in memory, the office's
    for sid in pending:
        with pytest.raises(HTTPException) as e:
            sessions.get(sid, "kitchen")
        assert e.value.status_code == 404
    assert len(sessions) == 0 and cache.loaded() == ["office"]


def _two_runs(tmp_path) -> tuple[RunCache, list]:
    """RUNS/kitchen and RUNS/office served from fake fields (test_query_fakes) under --max-loaded 1, and
    weak references to every field the cache loaded."""
    import weakref

    from test_query_fakes import fake_field

    scene = tmp_path / "scene"
    scene.mkdir()
    for name in ("kitchen", "office"):
        run = Run.create(tmp_path / "runs" / name, scene)
        run.run_stage("field", {}, [], lambda out, work: (out / "language.pt").write_bytes(b"x"))
    alive: list = []

    def load(path):
        field = fake_field(tmp_path / "fake" / path.name)
        alive.append((path.name, weakref.ref(field)))
        return field

    return RunCache(tmp_path / "runs", max_loaded=1, loader=load), alive


def test_max_loaded_1_ends_pending_sessions_of_the_evicted_scene_through_the_app(tmp_path):

    from fastapi.testclient import TestClient

    from saaf.app.server import create_runs_app

    cache, alive = _two_runs(tmp_path)
    c = TestClient(create_runs_app(cache))
    pending = []
    for _ in range(2):  # two pending dialogues on the kitchen: each would hold its field
        r = c.post("/scenes/kitchen/query", json={"text": "apple"})
        assert r.status_code == 200 and r.json()["kind"] == "question"
        pending.append(r.json()["session_id"])
    health = c.get("/health").json()
    assert health["loaded"] == ["kitchen"] and health["in_memory"] == 1 and health["sessions"] == 2

    r = c.post("/scenes/office/query", json={"text": "apple"})  # evicts the kitchen
    assert r.status_code == 200 and r.json()["kind"] == "question"
    office_sid = r.json()["session_id"]
    health = c.get("/health").json()  # (no collection here: the eviction itself frees the field)
    assert health["loaded"] == ["office"] and health["in_memory"] == 1 and health["sessions"] == 1
    assert [(name, ref() is not None) for name, ref in alive] == [("kitchen", False), ("office", True)]
    for sid in pending:  # the kitchen's dialogues ended with it
        r = c.post("/scenes/kitchen/clarify", json={"session_id": sid, "reply": "1"})
        assert r.status_code == 404 and r.json()["detail"] == "unknown or expired session"
    assert cache.loads == 2  # the refused /clarify loaded nothing
    # the office's own dialogue goes on
    r = c.post("/scenes/office/clarify", json={"session_id": office_sid, "reply": "the green one"})
    assert r.status_code == 200 and r.json()["track_id"] == 2
    # the kitchen again: read anew (nothing held it), the office evicted in its turn
    assert c.post("/scenes/kitchen/query", json={"text": "yellow duck"}).json()["track_id"] == 3
    health = c.get("/health").json()
    assert health["loaded"] == ["kitchen"] and health["in_memory"] == 1 and cache.loads == 3
    assert sum(ref() is not None for _, ref in alive) == 1


def test_a_query_answered_while_its_scene_was_evicted_opens_no_session():
    s = Sessions(ttl=600.0, max_sessions=10, per_client=10)
    with pytest.raises(HTTPException) as e:
        s.new(None, "10.0.0.1", None, "kitchen", alive=lambda: False)  # type: ignore[arg-type]
    assert e.value.status_code == 503 and e.value.headers["Retry-After"] == "1"
    assert len(s) == 0
    s.new(None, "10.0.0.1", None, "kitchen", alive=lambda: True)  # type: ignore[arg-type]
    assert len(s) == 1


def test_holds_and_in_memory(tmp_path):
    cache, _ = _two_runs(tmp_path)
    assert cache.in_memory() == []
    kitchen = cache.get("kitchen")
    assert cache.holds("kitchen", kitchen) and not cache.holds("office", kitchen)
    office = cache.get("office")  # evicts the kitchen; ``kitchen`` here still holds its field
    assert not cache.holds("kitchen", kitchen) and cache.holds("office", office)
    assert cache.in_memory() == ["kitchen", "office"]  # held by this test: counted
    again = cache.get("kitchen")  # evicts the office
    assert again.field is kitchen.field and cache.loads == 2  # reused, never in memory twice
    # the first item's field is loaded again: a query answered on it may open its session
    assert cache.holds("kitchen", kitchen) and not cache.holds("office", office)
    del again
    del kitchen, office
    import gc

    gc.collect()
    assert cache.in_memory() == ["kitchen"]


@pytest.mark.parametrize(
    "text,want",
    [
        ("/srv/saaf/runs/kitchen/field/language.pt: not a checkpoint", "language.pt: not a checkpoint"),
        ("cannot read '/tmp/x/scene.json' (bad JSON)", "cannot read 'scene.json' (bad JSON)"),
        ("PosixPath('/home/u/run/labels/')", "PosixPath('labels')"),
        ("file=/var/lib/a.npz, then /opt/b", "file=a.npz, then b"),
        ("[Errno 2] No such file or directory: /data/runs/x", "[Errno 2] No such file or directory: x"),
        ("(in /a/b/c.pt)", "(in c.pt)"),
        ("fetched file:///srv/runs/x.ply", "fetched file://x.ply"),
        # kept: URLs (their //host and path), relative paths, home-relative ones, a lone slash, routes
        ("see https://example.com/a/b.html", "see https://example.com/a/b.html"),
        ("a proxy at //cache.local/x", "a proxy at //cache.local/x"),
        ("RUN/field/language.pt is missing", "RUN/field/language.pt is missing"),
        ("./scene/images and ../x/y and ~/z", "./scene/images and ../x/y and ~/z"),
        ("1/2 of 3 / 4", "1/2 of 3 / 4"),
        ("no path here", "no path here"),
    ],
)
def test_no_paths(text, want):
    from saaf.app.server import no_paths

    assert no_paths(text) == want


def test_a_40_address_flood_leaves_a_newcomer_answerable():
    """Issue 25's flood: 40 addresses asking for 32 sessions each fill the 1000 slots; a new client's
    ambiguous query still gets a session, and every flooder keeps its fair share."""
    import time

    s = Sessions(ttl=600.0, max_sessions=1000, per_client=32)
    started = time.monotonic()
    refused = 0
    for round_ in range(32):
        for a in range(40):
            try:
                s.new(None, f"10.0.{a}.1", None)  # type: ignore[arg-type]
            except HTTPException as e:
                assert e.status_code == 503, round_
                refused += 1
    assert len(s) == 1000 and refused > 0
    newcomer = s.new(None, "192.168.1.7", None)  # type: ignore[arg-type]
    assert s.get(newcomer) is not None and len(s) == 1000
    counts: dict[str, int] = {}
    for v in s._items.values():
        counts[v.client] = counts.get(v.client, 0) + 1
    assert sorted(counts.values()) == [1, 24] + [25] * 39  # a fair share each; one gave a slot up
    assert time.monotonic() - started < 60  # the full-server path is one pass over the sessions
