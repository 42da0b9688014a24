"""Bounded schemathesis run (``--checks all``) against the HTTP API on a fake field: every generated
request, valid or not, must get a status and body the OpenAPI schema states (no 5xx, no undocumented
status, valid data accepted, invalid data rejected, auth enforced)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from saaf.app.server import RunCache, create_app, create_runs_app
from test_query_fakes import fake_field
from test_server import serve
from tiny_runs import tiny_config, tiny_scene

SCHEMATHESIS = Path(sys.executable).with_name("schemathesis")
pytestmark = pytest.mark.skipif(
    not SCHEMATHESIS.is_file() and shutil.which("schemathesis") is None,
    reason="schemathesis is not installed (pip install 'saaf[dev]')",
)


def _schemathesis(port: int, token: str | None) -> list[str]:
    exe = str(SCHEMATHESIS) if SCHEMATHESIS.is_file() else "schemathesis"
    cmd = [exe, "run", f"http://127.0.0.1:{port}/openapi.json", "--checks", "all", "--max-examples", "15",
           "--seed", "12", "--no-color", "--generation-deterministic", "--request-timeout", "60",
           # POST /clarify only answers a session a /query opened, which no schema link can hand the fuzzer:
           # its "missing test data" warning (every generated session id is unknown: 404, as documented) is
           # no failure; the sessions themselves are tested in test_server.py and test_serve_limits.py.
           "--warnings", "off"]  # fmt: skip
    if token:
        cmd += ["-H", f"Authorization: Bearer {token}"]
    return cmd


@pytest.mark.parametrize("token", [None, "fuzz-token"])
def test_schemathesis_checks_all(tmp_path, token):
    field = fake_field(tmp_path / "scene")
    field.overlay(0, None)  # build/load the rasterizer before the fuzzer's 10 s request timeout runs
    server, thread, port = serve(create_app(field, token=token), log_level="error")
    cmd = _schemathesis(port, token)
    try:
        # cwd: schemathesis keeps a failure cache in ./.schemathesis
        out = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    finally:
        server.should_exit = True
        thread.join(timeout=10)
    report = out.stdout + out.stderr
    assert out.returncode == 0, report[-4000:]
    assert "No issues found" in report, report[-3000:]
    generated = int(next(ln for ln in report.splitlines() if "generated" in ln).split()[0])
    assert generated >= 40  # four operations really were exercised


def test_schemathesis_runs_app(tmp_path):
    """The many-runs app (saaf serve RUNS_DIR) on one tiny fitted run: the fuzzer finds the scene id
    through GET /scenes (its links) and hits every scene route; the run is loaded before it starts, so
    the response-time check measures queries, not the first load."""
    from saaf.app.fit import fit
    from saaf.scene.load import SceneSpec

    scene = tiny_scene(tmp_path / "scenes" / "kitchen", 5)
    fit(SceneSpec(scene, test_every=4, downscale=1), tmp_path / "runs" / "kitchen", config=tiny_config())
    runs = RunCache(tmp_path / "runs", max_loaded=1)
    runs.get("kitchen").field.overlay(0, None)
    server, thread, port = serve(create_runs_app(runs), log_level="error")
    try:
        cmd = _schemathesis(port, None)
        out = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    finally:
        server.should_exit = True
        thread.join(timeout=10)
    report = out.stdout + out.stderr
    assert out.returncode == 0 and "❌" not in report, report[-4000:]
    # The one warning allowed: random session ids make /clarify answer 404 (the stateful phase reaches
    # it with the ids that /query returns).
    if "No issues found" not in report:
        warned = report.split("Missing test data:", 1)[1].split("💡", 1)[0]
        assert "Missing test data" in report and "POST /scenes/{scene_id}/clarify" in warned, report[-3000:]
        assert warned.count("- ") == 1, warned
    generated = int(next(ln for ln in report.splitlines() if "generated" in ln).split()[0])
    assert generated >= 50  # five operations really were exercised
    assert runs.loads == 1
