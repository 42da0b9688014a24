"""The HTML report: self-contained, every section and figure present, and it renders in headless Chromium."""

from __future__ import annotations

import re
import shutil
import subprocess

import pytest

from saaf.eval.evaluate import EvalConfig, run_eval
from saaf.pipeline import Run

SECTIONS = ["summary", "queries", "ambiguity", "masks", "boxes", "latency"]
TABLES = ["summary-table", "query-table", "box-table", "latency-table"]
FIGURES = ["fig-ambiguity", "fig-masks-0", "fig-boxes", "fig-latency"]


@pytest.fixture(scope="module")
def report(small_run):
    res = run_eval(Run.open(small_run), EvalConfig())
    return res.dir / "report.html"


def test_report_is_self_contained_with_every_part(report):
    text = report.read_text(encoding="utf-8")
    for sid in SECTIONS + TABLES + FIGURES:
        assert f'id="{sid}"' in text, sid
    assert "SIMULATED" in text
    # Figures are embedded; nothing is fetched from elsewhere.
    assert len(re.findall(r'src="data:image/png;base64,[A-Za-z0-9+/=]{200,}"', text)) >= len(FIGURES)
    assert not re.search(r'(src|href)="(http|file|/)', text)
    assert "<script" not in text


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(_chromium() is None, reason="chromium not installed (Debian package 'chromium')")
def test_report_renders_in_headless_chromium(report, tmp_path):
    flags = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars"]
    shot = tmp_path / "report.png"
    subprocess.run(
        [*flags, f"--screenshot={shot}", "--window-size=1200,3000", report.as_uri()],
        check=True,
        capture_output=True,
        timeout=120,
    )
    assert shot.is_file() and shot.stat().st_size > 20_000
    dom = subprocess.run(
        [*flags, "--dump-dom", report.as_uri()], check=True, capture_output=True, text=True, timeout=120
    ).stdout
    for sid in SECTIONS + TABLES + FIGURES:
        assert f'id="{sid}"' in dom, sid
    assert dom.count("<img") >= len(FIGURES)
    from PIL import Image

    im = Image.open(shot).convert("L")
    lo, hi = im.getextrema()
    assert hi - lo > 100  # the page drew content, not a blank canvas
