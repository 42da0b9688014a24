"""The offline labeller (a ground-truth simulator of the VLM) and the labels stage, on a tiny scene and on
the built-in scene, with tracks made from the ground-truth instance maps under other ids."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from saaf.errors import SaafError
from saaf.labels import LEVELS, LabelsConfig, run_labels
from saaf.pipeline import Run
from test_encode import make_run


def _levels(inst: dict) -> set[str]:
    return {lab["level"] for lab in inst["labels"]}


def _texts(data: dict, track_id: int) -> list[str]:
    return [lab["text"] for i in data["instances"] if i["track_id"] == track_id for lab in i["labels"]]


def test_offline_labels_levels_shared_and_counts(tmp_path):
    run = make_run(tmp_path, test_every=4)
    res = run_labels(run, LabelsConfig(backend="offline"))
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
    assert run_labels(run, LabelsConfig(backend="offline")).skipped


def test_leaky_track_gets_its_dominant_objects_labels(tmp_path):
    clean = make_run(tmp_path / "a")
    leaky = make_run(tmp_path / "b", leak=True)
    run_labels(clean, LabelsConfig(backend="offline"))
    run_labels(leaky, LabelsConfig(backend="offline"))
    a = json.loads((clean.path / "labels" / "labels.json").read_text())
    b = json.loads((leaky.path / "labels" / "labels.json").read_text())
    assert _texts(b, 3) == _texts(a, 3) and "green apple" in _texts(b, 3)


def test_label_cli_and_errors(tmp_path):
    from saaf.app.cli import app

    run = make_run(tmp_path)
    r = CliRunner().invoke(app, ["labels", str(run.path), "--backend", "offline"])
    assert r.exit_code == 0, r.output
    assert "SIMULATED" in r.output and (run.path / "labels" / "labels.json").is_file()
    r = CliRunner().invoke(app, ["labels", str(run.path), "--backend", "gpt"])
    assert isinstance(r.exception, SaafError) and "unknown labeller" in str(r.exception)
    empty = Run.create(tmp_path / "r2", run.scene_root)
    with pytest.raises(SaafError, match="saaf track"):
        run_labels(empty, LabelsConfig(backend="offline"))


@pytest.fixture(scope="module")
def builtin_run(small_scene, tmp_path_factory):
    """A run of the built-in scene whose tracks are its ground-truth maps with ids shifted by 100."""
    from saaf.tracks import TrackSet

    run = Run.create(tmp_path_factory.mktemp("builtin") / "run", small_scene)
    scene = run.scene()

    def build(out: Path, work: Path) -> dict:
        maps = {}
        for f in scene.split(8)[0]:
            g = scene.load_instance(f)
            maps[f] = np.where(g > 0, g + 100, 0).astype(np.uint16)
        TrackSet.from_maps(maps, backend="ground-truth").save(out)
        return {}

    run.run_stage("tracks", {"gt": True}, ["scene"], build)
    run_labels(run, LabelsConfig(backend="offline"))
    return run


def test_builtin_scene_offline_preset(builtin_run):
    from saaf.features import FeaturesConfig, load_encoder_for, run_features

    scene = builtin_run.scene()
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
    from saaf.labels.wordnet import DEBIAN_WORDNET, prepare_wordnet

    root = prepare_wordnet(DEBIAN_WORDNET, tmp_path / "nltk")
    wn_dir = root / "corpora" / "wordnet"
    lex = (wn_dir / "lexnames").read_text().splitlines()
    assert len(lex) == 45 and lex[6] == "06\tnoun.artifact\t1" and lex[44] == "44\tadj.ppl\t3"
    assert (wn_dir / "index.sense").is_file() and (wn_dir / "data.noun").is_file()
    with pytest.raises(SaafError, match="wordnet-base"):
        prepare_wordnet(tmp_path / "empty", tmp_path / "nltk2")


def make_bg0_run(tmp: Path, mislabel: float = 0.0) -> tuple[Run, dict]:
    """The tiny scene written as other tools write it: table and wall are id 0 with no scene.json entry.

    Track 9 covers the table and the red apple standing on it (the apple has no track of its own, as a
    small object merged into its support); track 11 is the wall above; 3 and 5 are the green apple and mug.
    """
    from saaf.io import write_json, write_png
    from saaf.tracks import TrackSet
    from test_encode import FRAMES, OBJECTS, gt_map, make_scene

    root = make_scene(tmp / "scene")
    write_json(root / "scene.json", {"background_id": 0, "instances": [o for o in OBJECTS if o["id"] != 4]})
    maps = {}
    for f in range(FRAMES):
        g = gt_map(f)
        write_png(root / "instance" / f"frame_{f:03d}.png", np.where(g == 4, 0, g).astype(np.uint16))
        t = np.zeros_like(g)
        t[(g == 4) | (g == 1)] = 9
        t[(g == 0)] = 11
        t[g == 2], t[g == 3] = 3, 5
        maps[f] = t.astype(np.uint16)
    run = Run.create(tmp / "run", root)
    run.run_stage(
        "tracks", {"bg0": True}, ["scene"], lambda out, work: TrackSet.from_maps(maps, "gt").save(out)
    )
    run_labels(run, LabelsConfig(backend="offline", mislabel=mislabel))
    return run, json.loads((run.path / "labels" / "labels.json").read_text())


def test_background_as_id_0_gets_no_object_label(tmp_path):
    from saaf.labels.offline import BACKGROUND_LABELS

    run, data = make_bg0_run(tmp_path)
    kinds = {i["track_id"]: i["kind"] for i in data["instances"]}
    assert kinds == {3: "object", 5: "object", 9: "background", 11: "background"}
    # The table track holds ~1150 table px and ~150-250 apple px: dominated by background, it is a surface
    # (before background was counted it was named "red apple").
    for tid in (9, 11):
        assert set(_texts(data, tid)) == set(BACKGROUND_LABELS), tid
    object_texts = set(_texts(data, 3)) | set(_texts(data, 5))
    assert not object_texts & set(_texts(data, 9))
    assert "green apple" in _texts(data, 3) and "blue mug" in _texts(data, 5)
    # Background labels are shared by the two surfaces; no object text is shared with a surface.
    assert sorted(data["shared"]["surface"]) == [9, 11]
    assert all(set(ids) <= {9, 11} or not set(ids) & {9, 11} for ids in data["shared"].values())


def test_mislabel_copies_object_names_onto_background_tracks_only(tmp_path):
    from saaf.labels.offline import BACKGROUND_LABELS

    _, clean = make_bg0_run(tmp_path / "clean")
    _, data = make_bg0_run(tmp_path / "wrong", mislabel=1.0)
    names = {"red apple", "green apple", "blue mug"}
    for tid in (9, 11):  # every background track got one object's name, its article forms and "the ..."
        wrong = [t for t in _texts(data, tid) if t not in BACKGROUND_LABELS]
        assert len(wrong) == 3 and wrong[0] in names and wrong[1:] == [f"a {wrong[0]}", f"the {wrong[0]}"]
    assert "red apple" not in _texts(data, 3) + _texts(data, 5)  # object tracks keep their own labels
    # A copy on a background track is no evidence of ambiguity: the object texts shared are the same.
    assert "green apple" in _texts(data, 11) and "green apple" not in data["shared"]
    assert data["shared"] == clean["shared"]
    with pytest.raises(SaafError, match="mislabel"):
        run_labels(
            Run.open(tmp_path / "wrong" / "run"), LabelsConfig(backend="offline", mislabel=1.5), force=True
        )


def test_a_track_the_tracker_marks_background_gets_no_object_labels(tmp_path):
    from saaf.labels.offline import BACKGROUND_LABELS, OfflineLabeller
    from saaf.labels.stage import label_tracks, track_views
    from saaf.tracks import TrackSet

    run, _ = make_bg0_run(tmp_path)
    tracks = TrackSet.load(run.path / "tracks")
    for t in tracks.tracks:
        if t.id == 5:  # the mug's own track, marked background by the tracker (tracks.json "kind")
            t.kind = "background"
    data = label_tracks(track_views(run.scene(), tracks, set(range(10))), OfflineLabeller())
    mug = next(i for i in data["instances"] if i["track_id"] == 5)
    assert mug["kind"] == "background" and {lab["text"] for lab in mug["labels"]} == set(BACKGROUND_LABELS)
    assert "blue mug" not in data["shared"] and sorted(data["shared"]["surface"]) == [5, 9, 11]


class FixedLabeller:
    """A third labeller for the registry test: one specific label per track, 'thing <id>'."""

    name, simulated = "fixed", False

    def __init__(self, prefix: str) -> None:
        self.prefix = prefix

    def label(self, views):
        from saaf.labels import Label

        return [Label(f"{self.prefix} {views.track_id}", "specific"), Label("thing", "category")]

    def kind(self, views) -> str:
        return "object"


def test_a_registered_labeller_runs_the_stage(tmp_path, monkeypatch):
    """A new labeller is its module plus one registration line; labels.json reads back through the one
    reader (read_labels), and every track shares the category label."""
    from saaf.labels import labels_by_track, read_labels
    from saaf.labels.stage import LABELLERS
    from saaf.registry import Backend

    monkeypatch.setitem(
        LABELLERS, "fixed", Backend(f"{__name__}:FixedLabeller", lambda cfg: {"prefix": "item"})
    )
    run = make_run(tmp_path)
    run_labels(run, LabelsConfig(backend="fixed"))
    data = read_labels(run.require("labels"))
    by_track = labels_by_track(data)
    assert sorted(by_track) == [3, 5, 7, 9]
    assert by_track[7][0] == {"text": "item 7", "level": "specific"}
    assert sorted(data["shared"]["thing"]) == [3, 5, 7, 9]


def test_read_labels_names_the_file_of_a_bad_layout(tmp_path):
    from saaf.labels import read_labels

    bad = tmp_path / "labels.json"
    bad.write_text(json.dumps({"instances": [{"track_id": "x", "labels": []}]}))
    with pytest.raises(SaafError, match=r"labels\.json: not a labels\.json of the documented layout"):
        read_labels(tmp_path)
