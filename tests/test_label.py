"""The offline labeller (a ground-truth simulator of the VLM) and the labels stage, on a tiny scene and on
the built-in scene, with tracks made from the ground-truth instance maps under other ids."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from saaf.errors import SaafError
from saaf.label import LEVELS, LabelConfig, run_label
from saaf.pipeline import Run
from test_encode import make_run


def _levels(inst: dict) -> set[str]:
    return {lab["level"] for lab in inst["labels"]}


def _texts(data: dict, track_id: int) -> list[str]:
    return [lab["text"] for i in data["instances"] if i["track_id"] == track_id for lab in i["labels"]]


def test_offline_labels_levels_shared_and_counts(tmp_path):
    run = make_run(tmp_path)
    res = run_label(run, LabelConfig(backend="offline", test_every=4))
    data = json.loads((run.path / "labels" / "labels.json").read_text())
    assert data["backend"] == "offline" and data["simulated"] is True and res.summary["simulated"]
    assert sorted(i["track_id"] for i in data["instances"]) == [3, 5, 7, 9]
    for inst in data["instances"]:
        assert _levels(inst) == set(LEVELS), inst["track_id"]
        texts = [lab["text"].lower() for lab in inst["labels"]]
        assert len(texts) == len(set(texts))
    for tid in (3, 5, 7):  # objects: ~50-100 labels each
        assert 50 <= len(_texts(data, tid)) <= 100
    # track 7 = red apple, 3 = green apple, 5 = mug
    assert "red apple" in _texts(data, 7) and "red apple" not in _texts(data, 3)
    assert data["shared"]["apple"] == [3, 7] and sorted(data["shared"]["fruit"]) == [3, 7]
    assert "red apple" not in data["shared"] and "mug" not in data["shared"]
    level = {
        lab["text"]: lab["level"] for i in data["instances"] if i["track_id"] == 7 for lab in i["labels"]
    }
    assert level["red apple"] == "specific" and level["apple"] == "category"
    assert level["red"] == "attribute" and level["fruit"] == "supercategory"
    assert level["edible fruit"] == "supercategory"  # a WordNet hypernym the scene does not name
    assert "crimson apple" in level or "reddish apple" in level  # WordNet colour synonyms
    # unchanged inputs and config: skipped
    assert run_label(run, LabelConfig(backend="offline", test_every=4)).skipped


def test_leaky_track_gets_its_dominant_objects_labels(tmp_path):
    clean = make_run(tmp_path / "a")
    leaky = make_run(tmp_path / "b", leak=True)
    run_label(clean, LabelConfig(backend="offline"))
    run_label(leaky, LabelConfig(backend="offline"))
    a = json.loads((clean.path / "labels" / "labels.json").read_text())
    b = json.loads((leaky.path / "labels" / "labels.json").read_text())
    assert _texts(b, 3) == _texts(a, 3) and "green apple" in _texts(b, 3)


def test_label_cli_and_errors(tmp_path):
    from saaf.app.cli import app

    run = make_run(tmp_path)
    r = CliRunner().invoke(app, ["label", str(run.path), "--backend", "offline"])
    assert r.exit_code == 0, r.output
    assert "SIMULATED" in r.output and (run.path / "labels" / "labels.json").is_file()
    r = CliRunner().invoke(app, ["label", str(run.path), "--backend", "gpt"])
    assert isinstance(r.exception, SaafError) and "unknown labeller" in str(r.exception)
    empty = Run.create(tmp_path / "r2", run.scene_root)
    with pytest.raises(SaafError, match="saaf track"):
        run_label(empty, LabelConfig(backend="offline"))


@pytest.fixture(scope="module")
def builtin_run(small_scene, tmp_path_factory):
    """A run of the built-in scene whose tracks are its ground-truth maps with ids shifted by 100."""
    from saaf.track import TrackSet

    run = Run.create(tmp_path_factory.mktemp("builtin") / "run", small_scene)
    scene = run.load_scene()

    def build(out: Path, work: Path) -> dict:
        maps = {}
        for f in scene.split(8)[0]:
            g = scene.load_instance(f)
            maps[f] = np.where(g > 0, g + 100, 0).astype(np.uint16)
        TrackSet.from_maps(maps, backend="ground-truth").save(out)
        return {}

    run.run_stage("tracks", {"gt": True}, ["scene"], build)
    run_label(run, LabelConfig(backend="offline"))
    return run


def test_builtin_scene_offline_preset(builtin_run):
    from saaf.encode import FeaturesConfig, load_encoder_for, run_features

    scene = builtin_run.load_scene()
    data = json.loads((builtin_run.path / "labels" / "labels.json").read_text())
    assert len(data["instances"]) == len(scene.instances)
    for inst in data["instances"]:
        assert _levels(inst) == set(LEVELS), inst["track_id"]
        assert 30 <= len(inst["labels"]) <= 100
    tid = {i.label: i.id + 100 for i in scene.instances}
    assert sorted(data["shared"]["apple"]) == sorted([tid["red apple"], tid["green apple"]])
    assert sorted(data["shared"]["mug"]) == sorted([tid["red mug"], tid["blue mug"]])
    assert {tid["red apple"], tid["green apple"], tid["lemon"]} <= set(data["shared"]["fruit"])
    assert "green apple" not in data["shared"]

    res = run_features(builtin_run, FeaturesConfig(encoder="simulated"))
    assert res.summary["simulated"] and res.summary["num_text"] == len(
        {lab["text"] for i in data["instances"] for lab in i["labels"]}
    )
    enc = load_encoder_for(builtin_run)
    t = enc.encode_texts(["red apple", "crimson apple", "blue mug", "lemon", "yellow citrus fruit", "table"])
    assert t[0] @ t[1] > t[0] @ t[2] + 0.2
    assert t[3] @ t[4] > t[3] @ t[5]
    assert t[2] @ t[0] < t[2] @ enc.encode_texts(["blue coffee mug"])[0]


def test_prepare_wordnet_writes_lexnames_and_names_missing_files(tmp_path):
    from saaf.label.wordnet import DEBIAN_WORDNET, prepare_wordnet

    root = prepare_wordnet(DEBIAN_WORDNET, tmp_path / "nltk")
    wn_dir = root / "corpora" / "wordnet"
    lex = (wn_dir / "lexnames").read_text().splitlines()
    assert len(lex) == 45 and lex[6] == "06\tnoun.artifact\t1" and lex[44] == "44\tadj.ppl\t3"
    assert (wn_dir / "index.sense").is_file() and (wn_dir / "data.noun").is_file()
    with pytest.raises(SaafError, match="wordnet-base"):
        prepare_wordnet(tmp_path / "empty", tmp_path / "nltk2")
