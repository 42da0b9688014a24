"""saaf eval on the shared small run: SaaF and both baselines in one run, queries from any path, skip."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from saaf.app.cli import app
from saaf.eval.evaluate import EvalConfig, run_eval
from saaf.io import read_json
from saaf.pipeline import Run


@pytest.fixture(scope="module")
def evaluated(small_run):
    res = run_eval(Run.open(small_run), EvalConfig())
    return res, read_json(res.dir / "metrics.json")


def test_eval_scores_all_methods_on_held_out_views(evaluated, small_run):
    res, m = evaluated
    scene = Run.open(small_run).scene()
    assert m["view_indices"] == scene.split(8)[1]
    assert set(m["methods"]) == {"saaf", "langsplat", "raw"}
    for d in m["methods"].values():
        assert 0.0 <= d["miou"] <= 1.0 and 0.0 <= d["miou_closed"] <= 1.0
    saaf = m["methods"]["saaf"]
    # Fast preset on the small scene: retrieval works and SaaF is not behind the LangSplat-style baseline.
    assert saaf["miou"] >= 0.6
    assert saaf["miou"] >= m["methods"]["langsplat"]["miou"] - 0.05
    assert saaf["ambiguity"]["auroc"] >= 0.7
    assert 0.0 <= saaf["clarification_recall"] <= 1.0
    assert saaf["centroid_error_m"] < 0.1
    # The baselines were trained into their own folders of the same run.
    for name in ("autoencoder_langsplat", "field_langsplat"):
        assert (small_run / name).is_dir()
    assert (
        read_json(small_run / "run.json")["stages"]["autoencoder_langsplat"]["config"]["variant"]
        == "langsplat"
    )


def test_track_ids_map_onto_ground_truth_objects(evaluated, small_run):
    _, m = evaluated
    scene = Run.open(small_run).scene()
    gt_objects = {i.id for i in scene.instances}
    mapped = [v for v in m["track_to_gt"].values() if v]
    assert mapped and set(mapped) <= gt_objects


def test_latency_is_timed_on_a_held_out_view_and_langsplat_decoding_costs_more(evaluated):
    """What the real run measures; how the parts add up to the total is
    test_eval_metrics.py::test_latency_parts_are_timed_apart_and_total_is_their_sum (fake clock)."""
    _, m = evaluated
    lat = m["latency_ms"]
    assert lat["view"] in m["view_indices"]
    for method in ("saaf", "langsplat"):
        parts = lat[method]
        assert set(parts) == {"text_encoding", "compression", "scoring", "total", "render"}
        assert all(v > 0 and math.isfinite(v) for v in parts.values()), (method, parts)  # each part timed
    # LangSplat-style decodes every pixel's d-dim code back to the encoder's D; SaaF compresses one text.
    assert lat["langsplat"]["compression"] > lat["saaf"]["compression"]
    assert lat["ratio_langsplat_over_saaf"] > 1


def test_eval_is_skipped_when_nothing_changed(evaluated, small_run):
    again = run_eval(Run.open(small_run), EvalConfig())
    assert again.skipped


def test_queries_file_outside_the_scene_folder(evaluated, small_run, tmp_path):
    scene = Run.open(small_run).scene()
    specific = [q for q in scene.queries if not q.ambiguous and len(q.ids) == 1][:2]
    ambiguous = [q for q in scene.queries if q.ambiguous][:1]
    chosen = specific + ambiguous
    f = tmp_path / "outside" / "q.json"
    f.parent.mkdir()
    f.write_text(json.dumps([{"text": q.text, "ids": q.ids, "ambiguous": q.ambiguous} for q in chosen]))
    res = CliRunner().invoke(app, ["eval", str(small_run), "--queries", str(f), "--json", "--no-baselines"])
    assert res.exit_code == 0, res.output
    m = json.loads(res.output[res.output.index("{") :])
    assert m["queries_file"] == str(f.resolve())
    assert [q["text"] for q in m["queries"]] == [q.text for q in chosen]
    assert set(m["methods"]["saaf"]["per_query_iou"]) <= {q.text for q in specific}
    assert set(m["methods"]) == {"saaf"}


def test_views_train_scores_training_views(small_run):
    from saaf.eval.evaluate import evaluate

    m, views = evaluate(Run.open(small_run), EvalConfig(views="train", baselines=False), progress=False)
    assert m["view_indices"] == Run.open(small_run).scene().split(8)[0]
    assert len(views) == len(m["view_indices"])
    assert np.isfinite(m["methods"]["saaf"]["miou"])
