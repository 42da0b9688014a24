"""``ServeConfig``: ``saaf serve``'s options generated from it, the app factories reading it, and the
scene routes declared once (the one-run app's paths are the many-run app's without the scene prefix)."""

from __future__ import annotations

import dataclasses

import pytest
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from saaf.app.cli import app as saaf_app
from saaf.app.server import ServeConfig, _At, _scene_routes, create_app
from saaf.errors import SaafError
from saaf.query import QueryConfig
from test_query_fakes import fake_field


def _options(config) -> list[str]:
    """The option of every field of a config dataclass, a flattened nested config's fields included."""
    out = []
    for f in dataclasses.fields(config):
        if dataclasses.is_dataclass(
            f.default_factory if f.default_factory is not dataclasses.MISSING else None
        ):
            out += _options(f.default_factory)
        else:
            out.append(f"--{f.name.replace('_', '-')}")
    return out


def test_help_lists_every_setting():
    res = CliRunner().invoke(saaf_app, ["serve", "--help"])
    assert res.exit_code == 0, res.output
    for option in _options(ServeConfig):
        assert option in res.output, option


@pytest.mark.parametrize("command", ["query", "chat", "serve", "view", "eval"])
def test_every_query_command_takes_every_query_setting(command):
    """QueryConfig is the one source of the query options: each command that queries a run lists every
    one of its fields, under the field's own name, with the default written once (in QueryConfig)."""
    res = CliRunner().invoke(saaf_app, [command, "--help"], env={"COLUMNS": "200"})
    assert res.exit_code == 0, res.output
    for option in _options(QueryConfig):
        assert option in res.output, (command, option)
    assert "(default: fused)" in res.output


@pytest.mark.parametrize("option", ["--max-sessions", "--per-client", "--max-body", "--max-loaded"])
def test_limits_are_checked_by_option_name(tmp_path, option):
    res = CliRunner().invoke(saaf_app, ["serve", str(tmp_path), option, "0"])
    assert isinstance(res.exception, SaafError) and res.exception.where == option


def test_config_and_keywords_agree(tmp_path):
    field = fake_field(tmp_path)
    by_config = TestClient(create_app(field, ServeConfig(per_client=1)))
    by_keyword = TestClient(create_app(field, per_client=1))
    for c in (by_config, by_keyword):
        assert c.post("/query", json={"text": "apple"}).json()["session_id"]
        assert c.post("/query", json={"text": "apple"}).status_code == 429
    with pytest.raises(TypeError):
        create_app(field, colour="red")


def test_scene_routes_are_one_table(tmp_path):
    """One router holds the scene routes: the one-run app is it plus /health (the many-run app mounts
    the same router under /scenes/{scene_id}, test_serve_many)."""

    def at() -> _At:
        raise AssertionError("not called: no request is made")

    router = _scene_routes(at, None, 2, [], (), {})  # type: ignore[arg-type]
    paths = {r.path for r in router.routes}
    assert paths == {"/query", "/clarify", "/views/{view}.png"}
    one_run = create_app(fake_field(tmp_path)).openapi()["paths"]
    assert set(one_run) == paths | {"/health"}
