"""Bounded schemathesis run (``--checks all``) against the HTTP API on a fake field: every generated
request, valid or not, must get a status and body the OpenAPI schema states (no 5xx, no undocumented
status, valid data accepted, invalid data rejected, auth enforced)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from saaf.app.server import create_app
from test_query_fakes import fake_field
from test_server import serve

SCHEMATHESIS = Path(sys.executable).with_name("schemathesis")
pytestmark = pytest.mark.skipif(
    not SCHEMATHESIS.is_file() and shutil.which("schemathesis") is None,
    reason="schemathesis is not installed (pip install 'saaf[dev]')",
)


@pytest.mark.parametrize("token", [None, "fuzz-token"])
def test_schemathesis_checks_all(tmp_path, token):
    field = fake_field(tmp_path / "scene")
    field.overlay(0, None)  # build/load the rasterizer before the fuzzer's 10 s request timeout runs
    server, thread, port = serve(create_app(field, token=token), log_level="error")
    exe = str(SCHEMATHESIS) if SCHEMATHESIS.is_file() else "schemathesis"
    cmd = [exe, "run", f"http://127.0.0.1:{port}/openapi.json", "--checks", "all", "--max-examples", "15",
           "--seed", "12", "--no-color", "--generation-deterministic", "--request-timeout", "60"]  # fmt: skip
    if token:
        cmd += ["-H", f"Authorization: Bearer {token}"]
    try:
        # cwd: schemathesis keeps a failure cache in ./.schemathesis
        out = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    finally:
        server.should_exit = True
        thread.join(timeout=10)
    report = out.stdout + out.stderr
    assert out.returncode == 0, report[-4000:]
    assert "No issues found" in report
    generated = int(next(ln for ln in report.splitlines() if "generated" in ln).split()[0])
    assert generated >= 40  # four operations really were exercised
