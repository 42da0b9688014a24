"""The issue's checks on the small run (built-in scene, offline preset, fast settings), held-out views:
specific queries retrieve their object (mean IoU >= 0.8, centroid within 3 cm), ambiguous ones are flagged
with their true ids among the candidates, and "apple" -> "the green one" ends on the green apple."""

from __future__ import annotations

import numpy as np
import pytest

from saaf.eval.checks import query_checks, scripted_dialogue
from saaf.pipeline import Run
from saaf.query import LanguageField
from saaf.tracks import TrackSet


@pytest.fixture(scope="module")
def field_and_checks(small_run):
    run = Run.open(small_run)
    lf = LanguageField.load(run)
    tracks = TrackSet.load(run.stage_dir("tracks"))
    views = lf.scene.split(8)[1]
    return lf, tracks, views, query_checks(lf, tracks, views)


def _object_ids(scene) -> set[int]:
    return {i.id for i in scene.objects}


def test_specific_queries_retrieve_their_object(field_and_checks):
    lf, _, _, checks = field_and_checks
    objects = _object_ids(lf.scene)
    rows = [r for r in checks["specific"] if set(r["ids"]) <= objects]
    assert len(rows) >= 7
    for r in rows:
        assert not r["flagged"], r
        assert r["target_gt"] == r["ids"][0], r
        assert r["views"] >= 1, r
        assert r["mean_iou"] >= 0.8, r


def test_specific_query_centroids_within_3cm(field_and_checks):
    lf, _, _, checks = field_and_checks
    objects = _object_ids(lf.scene)
    rows = [r for r in checks["specific"] if set(r["ids"]) <= objects]
    for r in rows:
        assert r.get("centroid_error_m", np.inf) <= 0.03, r


def test_ambiguous_queries_flagged_with_true_candidates(field_and_checks):
    _, _, _, checks = field_and_checks
    assert len(checks["ambiguous"]) >= 3
    for r in checks["ambiguous"]:
        assert r["flagged"], r
        assert r["recall"] == 1.0, r


def test_scripted_dialogue_ends_on_green_apple(field_and_checks):
    lf, tracks, views, _ = field_and_checks
    out = scripted_dialogue(lf, tracks, views[0])
    green = next(i.id for i in lf.scene.instances if i.label == "green apple")
    assert out["transcript"][0]["kind"] == "question"
    assert "apple" in out["transcript"][0]["saaf"]
    assert out["transcript"][1]["kind"] == "answer"
    assert out["final_gt"] == green


def test_mask_at_full_resolution_and_timings(field_and_checks, monkeypatch):
    import saaf.field.train

    lf, _, views, _ = field_and_checks
    renders = []
    render = saaf.field.train.render_features

    def counted(*args, **kwargs):
        renders.append(args)
        return render(*args, **kwargs)

    monkeypatch.setattr(saaf.field.train, "render_features", counted)
    lf.render._cache.clear()
    cam = lf.scene.frames[views[0]].camera
    res = lf.query("green apple", view=views[0])
    assert res.mask.shape == (cam.height, cam.width) and res.mask.dtype == bool
    assert res.mask.any()
    for part in ("encode", "compress", "score", "render", "locate"):
        assert res.timings[part] >= 0.0
    assert len(renders) == 1  # the view's feature map, rendered once
    again = lf.query("green apple", view=views[0])
    assert len(renders) == 1  # the second query reads the cached map
    lf.query("green apple", view=views[1])
    assert len(renders) == 2  # another view is rendered
    np.testing.assert_array_equal(again.mask, res.mask)
    assert len(res.gaussians) > 0 and res.box.shape == (2, 3)
    assert np.all(res.box[0] <= res.centroid) and np.all(res.centroid <= res.box[1])


def test_cli_query_json_and_png(small_run, tmp_path):
    import json

    from typer.testing import CliRunner

    from saaf.app.cli import app
    from saaf.errors import SaafError
    from saaf.io import read_image
    from saaf.query import rle_to_mask

    runner = CliRunner()
    out = tmp_path / "mask.png"
    res = runner.invoke(
        app, ["query", str(small_run), "green apple", "--view", "8", "--json", "--out", str(out)]
    )
    assert res.exit_code == 0, res.output
    body = json.loads(res.stdout.strip().splitlines()[-1])
    assert body["ambiguous"] is False and body["candidates"][0]["label"]
    mask = rle_to_mask(body["mask"])
    img = read_image(out)
    assert img.shape[:2] == mask.shape and mask.any()
    bad = runner.invoke(app, ["query", str(small_run), "green apple", "--view", "999"])
    assert isinstance(bad.exception, SaafError) and "out of range" in str(bad.exception)


def test_cli_chat_scripted_dialogue(small_run, tmp_path):
    from typer.testing import CliRunner

    from saaf.app.cli import app

    hist = tmp_path / "history"
    args = ["chat", str(small_run), "--view", "8", "--out", str(tmp_path / "masks"), "--history", str(hist)]
    res = CliRunner().invoke(app, args, input="apple\nthe green one\n\n")
    assert res.exit_code == 0, res.output
    assert "which one?" in res.stdout and "Here is a green apple." in res.stdout
    assert (tmp_path / "masks" / "answer_001.png").is_file()
    assert "the green one" in hist.read_text()
