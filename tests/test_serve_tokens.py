"""``saaf serve --tokens FILE`` (issue 25): the file's lines and its errors (each names the file and the
line, never a token), and the session limits per token and per address through the app: robots behind
one NAT with a token each get ``--per-client`` each, one token used from many addresses gets
``--per-client`` in all, ``--per-address`` caps an address whatever its tokens."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from saaf.app.serve_config import ServeConfig, check_config, read_tokens
from saaf.app.server import Sessions, Tokens, create_app, resolve_token
from saaf.errors import SaafError
from test_query_fakes import fake_field
from tiny_runs import run_cli

SECRETS = ("alice-s3cret-1", "bob-s3cret-2", "carol:with:colons", "bare-s3cret-4")


def _file(tmp_path, text: str, name: str = "tokens.txt"):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


# ---- read_tokens -------------------------------------------------------------------------------------
def test_a_good_file_names_each_token(tmp_path):
    path = _file(
        tmp_path,
        "# robots of the kitchen fleet\n"
        "\n"
        "alice:alice-s3cret-1\n"
        "   bob:bob-s3cret-2   \n"  # spaces around a line are dropped
        "carol.v2@lab_1-x:carol:with:colons\n"  # split at the first colon: the token keeps its colons
        "bare-s3cret-4\n"  # no colon: a bare token, named by its line
        "  # an indented comment\n",
    )
    assert read_tokens(path) == {
        "alice": "alice-s3cret-1",
        "bob": "bob-s3cret-2",
        "carol.v2@lab_1-x": "carol:with:colons",
        "line 6": "bare-s3cret-4",
    }
    assert read_tokens(str(path)) == read_tokens(path)
    check_config(ServeConfig(tokens=path))  # the command checks the file with its other options


@pytest.mark.parametrize(
    "text,line,problem",
    [
        ("alice:alice-s3cret-1\nbad name!:bob-s3cret-2\n", 2, "a name is 1-64 letters"),
        ("alice:alice-s3cret-1\n:bob-s3cret-2\n", 2, "a name is 1-64 letters"),
        ("#\n" + "x" * 65 + ":bob-s3cret-2\n", 2, "a name is 1-64 letters"),
        ("alice:\n", 1, "the token is empty or holds a space"),
        ("\n\nalice:alice s3cret\n", 3, "the token is empty or holds a space"),
        ("alice-s3cret-1 bob-s3cret-2\n", 1, "the token is empty or holds a space"),
        ("alice:alice-s3cret-1\n# c\nalice:bob-s3cret-2\n", 3, "the name 'alice' is used on line 1 too"),
        ("alice:alice-s3cret-1\nbob:alice-s3cret-1\n", 2, "the same token as line 1"),
        ("alice-s3cret-1\n\nbob:alice-s3cret-1\n", 3, "the same token as line 1"),
    ],
)
def test_each_bad_line_names_the_file_and_the_line_never_the_token(tmp_path, text, line, problem):
    path = _file(tmp_path, text)
    with pytest.raises(SaafError) as e:
        read_tokens(path)
    assert e.value.where == str(path)
    assert e.value.problem.startswith(f"--tokens: line {line}: ") and problem in e.value.problem
    for secret in ("alice-s3cret-1", "bob-s3cret-2", "s3cret"):
        assert secret not in str(e.value)


@pytest.mark.parametrize(
    "make,problem",
    [
        (lambda p: p, "--tokens: file not found"),
        (lambda p: (p.write_text("", encoding="utf-8"), p)[1], "--tokens: holds no token"),
        (lambda p: (p.write_text("# only\n\n  \n", encoding="utf-8"), p)[1], "--tokens: holds no token"),
        (lambda p: (p.mkdir(), p)[1], "--tokens: is a folder"),
        (lambda p: (p.write_bytes(b"alice:\xff\xfe\n"), p)[1], "--tokens: not UTF-8 text"),
    ],
    ids=["missing", "empty", "comments-only", "folder", "not-utf8"],
)
def test_a_missing_empty_or_unreadable_file(tmp_path, make, problem):
    path = make(tmp_path / "tokens.txt")
    with pytest.raises(SaafError) as e:
        read_tokens(path)
    assert e.value.where == str(path) and e.value.problem.startswith(problem)
    with pytest.raises(SaafError):
        check_config(ServeConfig(tokens=path))


@pytest.mark.parametrize(
    "text,says",
    [("alice:alice-s3cret-1\nbob:alice-s3cret-1\n", "line 2: the same token as line 1"), (None, "not found")],
)
def test_serve_with_a_bad_tokens_file_is_one_line_and_exit_2(tmp_path, capsys, text, says):
    path = tmp_path / "tokens.txt"
    if text is not None:
        path.write_text(text, encoding="utf-8")
    # nothing is loaded or bound before the options are checked: the run need not even exist
    code, out, err = run_cli(
        ["serve", str(tmp_path / "no-run"), "--tokens", str(path), "--port", "1"], capsys
    )
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"error: {path}: --tokens: ") and says in lines[0]
    assert "s3cret" not in err and "Traceback" not in err


def test_a_tokens_file_allows_binding_beyond_loopback(tmp_path, monkeypatch):
    monkeypatch.delenv("SAAF_TOKEN", raising=False)
    path = _file(tmp_path, "alice:alice-s3cret-1\n")
    assert resolve_token("0.0.0.0", None, path) is None  # no shared token; the file's tokens guard it
    assert resolve_token("0.0.0.0", "shared", path) == "shared"
    with pytest.raises(SaafError, match="--token"):
        resolve_token("0.0.0.0", None, None)


def test_tokens_tell_clients_apart():
    tokens = Tokens("shared-s3cret", {"alice": "alice-s3cret-1", "bob": "bob-s3cret-2"})
    assert tokens
    assert tokens.client("alice-s3cret-1") == (True, "token alice")
    assert tokens.client("bob-s3cret-2") == (True, "token bob")
    assert tokens.client("shared-s3cret") == (True, None)  # the shared token: clients by address
    for wrong in ("", "alice-s3cret", "alice-s3cret-1 ", "ALICE-S3CRET-1", "\udcff"):
        assert tokens.client(wrong) == (False, None)
    assert not Tokens() and Tokens(named={"a": "x"}) and Tokens("x")
    assert "s3cret" not in repr(vars(tokens))  # only digests are kept


# ---- the limits through the app ----------------------------------------------------------------------
@pytest.fixture()
def make_app(tmp_path):
    field = fake_field(tmp_path / "scene")
    path = _file(tmp_path, "alice:alice-s3cret-1\nbob:bob-s3cret-2\n")

    def make(**kw):
        return create_app(field, ServeConfig(tokens=path, **kw))

    return make


def _client(app, address: str, token: str | None) -> TestClient:
    scheme = "" if token is not None and token.startswith("Basic ") else "Bearer "
    headers = {"Authorization": f"{scheme}{token}"} if token is not None else {}
    return TestClient(app, client=(address, 40000), headers=headers)


def _ask(c: TestClient):
    """An ambiguous query: 200 with a session id, or the status of its refusal."""
    r = c.post("/query", json={"text": "apple"})
    if r.status_code == 200:
        assert r.json()["kind"] == "question" and r.json()["session_id"]
    return r


def test_two_tokens_from_one_address_each_get_per_client(make_app):
    app = make_app(per_client=2)
    alice, bob = _client(app, "10.0.0.1", "alice-s3cret-1"), _client(app, "10.0.0.1", "bob-s3cret-2")
    assert [_ask(alice).status_code for _ in range(2)] == [200, 200]
    assert [_ask(bob).status_code for _ in range(2)] == [200, 200]  # alice's two do not count for bob
    for c in (alice, bob):
        r = _ask(c)
        assert r.status_code == 429 and "this client has 2" in r.json()["detail"]
        assert "Retry-After" in r.headers
    assert alice.get("/health").json()["sessions"] == 4
    # no token (an address) beside them: its own client
    assert _ask(_client(app, "10.0.0.9", None)).status_code == 401


def test_one_token_from_many_addresses_is_limited_in_all(make_app):
    app = make_app(per_client=2)
    codes = [_ask(_client(app, f"10.0.1.{i}", "alice-s3cret-1")).status_code for i in range(1, 5)]
    assert codes == [200, 200, 429, 429]
    # another token from the same addresses is not held back by alice's sessions
    assert _ask(_client(app, "10.0.1.3", "bob-s3cret-2")).status_code == 200


def test_per_address_caps_an_address_whatever_its_tokens(make_app):
    app = make_app(per_client=2, per_address=3)
    nat = "192.168.7.1"
    alice, bob = _client(app, nat, "alice-s3cret-1"), _client(app, nat, "bob-s3cret-2")
    assert [_ask(alice).status_code for _ in range(2)] == [200, 200]
    assert _ask(bob).status_code == 200
    r = _ask(bob)  # bob holds one of his two, but the address holds three
    assert r.status_code == 429 and "this address has 3" in r.json()["detail"]
    assert "Retry-After" in r.headers
    # the same tokens from another address are still served
    assert _ask(_client(app, "192.168.7.2", "bob-s3cret-2")).status_code == 200


def test_a_wrong_token_is_401_and_the_shared_token_still_works(make_app):
    app = make_app(per_client=2, token="shared-s3cret")
    for token in (None, "nope", "alice-s3cret-1x", "shared-s3cre", "Basic shared-s3cret"):
        r = _client(app, "10.0.2.1", token).post("/query", json={"text": "yellow duck"})
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
        assert "s3cret" not in r.text
    assert _client(app, "10.0.2.1", None).get("/health").status_code == 200  # /health needs none
    shared_a, shared_b = _client(app, "10.0.2.1", "shared-s3cret"), _client(app, "10.0.2.2", "shared-s3cret")
    ok = shared_a.post("/query", json={"text": "yellow duck"})
    assert ok.status_code == 200 and ok.json()["track_id"] == 3
    # the shared token's clients are told apart by address: two each
    assert [_ask(shared_a).status_code for _ in range(3)] == [200, 200, 429]
    assert [_ask(shared_b).status_code for _ in range(2)] == [200, 200]
    # a named token from the shared token's address is a client of its own
    assert _ask(_client(app, "10.0.2.1", "alice-s3cret-1")).status_code == 200
    sid = _ask(_client(app, "10.0.2.1", "bob-s3cret-2")).json()["session_id"]
    r = _client(app, "10.0.2.1", "bob-s3cret-2").post("/clarify", json={"session_id": sid, "reply": "2"})
    assert r.status_code == 200 and r.json()["track_id"] == 2
    spec = shared_a.get("/openapi.json").json()
    assert "401" in spec["paths"]["/query"]["post"]["responses"]


def test_sessions_count_for_client_and_address():
    s = Sessions(ttl=600.0, max_sessions=100, per_client=2, per_address=3)
    for client in ("token a", "token a", "token b"):
        s.new(None, client, None, address="10.0.0.1")  # type: ignore[arg-type]
    with pytest.raises(Exception) as e:
        s.new(None, "token c", None, address="10.0.0.1")  # type: ignore[arg-type]
    assert e.value.status_code == 429 and "address" in e.value.detail
    s.new(None, "token b", None, address="10.0.0.2")  # type: ignore[arg-type]
    with pytest.raises(Exception) as e:
        s.new(None, "token a", None, address="10.0.0.3")  # type: ignore[arg-type]
    assert e.value.status_code == 429 and "client" in e.value.detail
    assert len(s) == 4


def test_the_shared_token_must_not_be_a_named_one(tmp_path, monkeypatch, capsys):
    path = _file(tmp_path, "alice:alice-s3cret-1\nbob:bob-s3cret-2\n")
    with pytest.raises(SaafError) as e:
        check_config(ServeConfig(token="bob-s3cret-2", tokens=path))
    assert e.value.where == "--token" and "'bob'" in e.value.problem and "s3cret" not in str(e.value)
    with pytest.raises(SaafError, match="--token"):
        create_app(fake_field(tmp_path / "scene"), ServeConfig(token="alice-s3cret-1", tokens=path))
    # $SAAF_TOKEN is the shared token too: refused before anything is bound or loaded, in one line
    monkeypatch.setenv("SAAF_TOKEN", "alice-s3cret-1")
    code, _, err = run_cli(["serve", str(tmp_path / "no-run"), "--tokens", str(path), "--port", "1"], capsys)
    assert code == 2 and err.strip().startswith("error: --token: is also the token 'alice'"), err
    assert len(err.strip().splitlines()) == 1 and "s3cret" not in err


def test_a_byte_order_mark_is_not_part_of_the_first_name(tmp_path):
    path = tmp_path / "tokens.txt"
    path.write_bytes("alice:alice-s3cret-1\r\nbob-s3cret-2\r\n".encode("utf-8-sig"))
    assert read_tokens(path) == {"alice": "alice-s3cret-1", "line 2": "bob-s3cret-2"}


def test_the_many_runs_server_counts_a_token_over_all_its_scenes(tmp_path):
    from saaf.app.server import create_runs_app
    from test_serve_limits import _two_runs

    cache, _ = _two_runs(tmp_path)
    cache.max_loaded = 2
    path = _file(tmp_path, "alice:alice-s3cret-1\nbob:bob-s3cret-2\n")
    app = create_runs_app(cache, ServeConfig(tokens=path, per_client=2))
    assert _client(app, "10.0.3.1", None).get("/scenes").status_code == 401
    assert _client(app, "10.0.3.1", "nope").get("/scenes").status_code == 401
    assert _client(app, "10.0.3.1", None).get("/health").status_code == 200
    alice = [_client(app, f"10.0.3.{i}", "alice-s3cret-1") for i in (1, 2, 3)]
    assert alice[0].get("/scenes").status_code == 200

    def ask(c, scene):
        return c.post(f"/scenes/{scene}/query", json={"text": "apple"}).status_code

    assert [ask(alice[0], "kitchen"), ask(alice[1], "office"), ask(alice[2], "kitchen")] == [200, 200, 429]
    assert ask(_client(app, "10.0.3.3", "bob-s3cret-2"), "office") == 200
