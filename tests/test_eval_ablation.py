"""The ablation grid: folder naming, one trained cell on the small run, and its table in the report."""

from __future__ import annotations

import math

from saaf.eval.ablation import GRID, cell_names, run_ablation
from saaf.eval.evaluate import EvalConfig, run_eval
from saaf.eval.report import write_report
from saaf.io import read_json
from saaf.pipeline import Run


def test_grid_and_folder_names():
    assert len(GRID) == 6 and len(set(GRID)) == 6
    assert cell_names(True, "multiple") == ("autoencoder", "field")  # SaaF itself
    assert cell_names(False, "multiple") == ("autoencoder", "field_pf_multiple")
    assert cell_names(True, "none") == ("autoencoder_labels_none", "field_bf_none")
    assert len({cell_names(*c) for c in GRID}) == 6


def test_one_cell_trains_its_field_and_scores(small_run):
    run = Run.open(small_run)
    rows = run_ablation(run, EvalConfig(), cells=[(False, "multiple"), (True, "multiple")], progress=False)
    pf, bf = rows
    assert (pf["field"], bf["field"]) == ("field_pf_multiple", "field")
    manifest = run.meta["stages"]["field_pf_multiple"]
    assert manifest["config"]["targets"] == "per-frame"
    assert manifest["config"]["steps"] == run.meta["stages"]["field"]["config"]["steps"]
    for r in rows:
        assert 0.0 <= r["miou"] <= 1.0 and math.isfinite(r["auroc"])
    # The best-frame cell is SaaF itself: the same retrieval figure as the main evaluation.
    main = read_json(run_eval(run, EvalConfig()).dir / "metrics.json")
    assert bf["miou"] == main["methods"]["saaf"]["miou"]

    html = write_report({**main, "ablation": rows}, [], run)
    assert 'id="ablation-table"' in html and "field_pf_multiple" not in html
    assert html.count("<tr>") > len(rows)
