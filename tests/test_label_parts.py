"""One object the tracker split into two tracks is one instance (labels.json ``part_of``), end to end through
the labels, the features, the space's training samples and the field's targets; look-alikes that stand
apart stay two, and ``merge_parts=False`` keeps every track its own instance."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from saaf.errors import SaafError
from saaf.field.train import track_codes
from saaf.io import write_json
from saaf.labels import LabelsConfig, labels_by_track, read_labels, run_labels
from saaf.labels.base import label_owners, part_roots
from saaf.labels.stage import LABELLERS
from saaf.pipeline import Run
from saaf.scene.load import SceneSpec
from test_encode import FRAMES, OBJECTS, W, gt_map, make_scene

# ground truth -> tracks: the two apples (named alike below) 7 and 3, the table 9; the mug (gt 3) is cut
# down its middle into tracks 5 (left half) and 6 (right half), as the tracker cut the suite's duck.
SPLIT_AT = 54


def _run(tmp: Path) -> Run:
    from saaf.tracks import TrackSet

    root = make_scene(tmp / "scene")
    # Two look-alikes: the green apple renamed to a second red apple (same name, same labels), apart.
    objects = [dict(o) for o in OBJECTS]
    objects[1].update(label="red apple", color="red", description="a shiny red apple")
    write_json(root / "scene.json", {"background_id": 0, "instances": objects})
    run = Run.create(tmp / "run", SceneSpec(root, test_every=8))

    def build(out: Path, work: Path) -> dict:
        maps = {}
        for f in (f for f in range(FRAMES) if f % 8):  # train views only, as a tracker gives them
            g = gt_map(f)
            t = np.zeros_like(g)
            for gid, tid in {1: 7, 2: 3, 4: 9}.items():
                t[g == gid] = tid
            left = np.arange(W)[None, :] < SPLIT_AT
            t[(g == 3) & left] = 5
            t[(g == 3) & ~left] = 6
            maps[f] = t.astype(np.uint16)
        TrackSet.from_maps(maps, backend="ground-truth").save(out)
        return {}

    run.run_stage("tracks", {"gt": "split mug"}, ["scene"], build)
    return run


def _labels(run: Run) -> dict:
    return json.loads((run.path / "labels" / "labels.json").read_text())


@pytest.fixture(scope="module")
def merged(tmp_path_factory) -> Run:
    run = _run(tmp_path_factory.mktemp("parts"))
    res = run_labels(run, LabelsConfig(backend="offline"))
    assert res.summary["merged_parts"] == 1
    return run


def test_split_object_is_one_instance_and_lookalikes_apart_stay_two(merged):
    data = _labels(merged)
    part_of = {i["track_id"]: i.get("part_of") for i in data["instances"]}
    # equal halves: the lower id is the root; the apples (same name, apart) and the table are untouched
    assert part_of == {3: None, 5: None, 6: 5, 7: None, 9: None}
    assert "blue mug" not in data["shared"] and "mug" not in data["shared"]
    assert sorted(data["shared"]["red apple"]) == [3, 7]  # look-alikes: an ambiguous name, kept so
    assert part_roots(read_labels(merged.stage_dir("labels")))[6] == 5
    owners = label_owners(data)
    assert owners["blue mug"] == [5] and sorted(owners["red apple"]) == [3, 7]


def test_space_features_and_field_see_the_root_only(merged):
    from saaf.autoencoder.train import AutoencoderConfig, build_samples, label_pairs, load_inputs
    from saaf.features import FeaturesConfig, run_features

    data = read_labels(merged.stage_dir("labels"))
    pairs = label_pairs(data)
    assert ("blue mug", 5, False) in pairs and not [p for p in pairs if p[1] == 6]
    assert ("red apple", 7, True) in pairs and ("red apple", 3, True) in pairs
    assert labels_by_track(data)[5][0]["text"] == "blue mug"

    run_features(merged, FeaturesConfig(encoder="simulated"))
    inputs = load_inputs(merged)
    ids = np.asarray(inputs.image["track_ids"])
    assert 6 not in ids and 5 in ids
    # the root's rows are crops of the whole mug: as large as both halves together
    tracks = {int(k): v for k, v in _track_areas(merged).items()}
    f = int(inputs.image["frame_idx"][ids == 5][0])
    assert int(inputs.image["areas"][ids == 5][0]) == tracks[5][f] + tracks[6][f]
    samples = build_samples(inputs, AutoencoderConfig())
    assert 6 not in set(samples.classes.tolist())
    mug = [t == "blue mug" for t in samples.texts]
    assert samples.shared[np.flatnonzero(mug)].tolist() == [False]

    # the field: the fragment's pixels get the root's code
    class _Identity:
        def encode(self, x):
            return x

    from saaf.tracks import TrackSet

    ts = TrackSet.load(merged.stage_dir("tracks"))
    codes = track_codes(inputs.image, ts.tracks, _Identity(), "best-frame", roots=part_roots(data))
    for f in ts.tracks[0].areas:
        if (6, int(f)) in codes and (5, int(f)) in codes:
            np.testing.assert_array_equal(codes[(6, int(f))], codes[(5, int(f))])
    assert any(k[0] == 6 for k in codes)


def _track_areas(run: Run) -> dict[int, dict[int, int]]:
    from saaf.tracks import TrackSet

    ts = TrackSet.load(run.stage_dir("tracks"))
    return {t.id: {int(f): int(a) for f, a in t.areas.items()} for t in ts.tracks}


def test_no_merge_parts_keeps_every_track(tmp_path):
    run = _run(tmp_path)
    on, off = LabelsConfig(backend="offline"), LabelsConfig(backend="offline", merge_parts=False)
    assert LABELLERS.digest_config(on) != LABELLERS.digest_config(off)
    res = run_labels(run, off)
    data = _labels(run)
    assert res.summary["merged_parts"] == 0 and not any("part_of" in i for i in data["instances"])
    assert sorted(data["shared"]["blue mug"]) == [5, 6]
    # switching it on reruns the stage (the flag is in the digest) and merges
    res = run_labels(run, on)
    assert not res.skipped and res.summary["merged_parts"] == 1


def test_touch_share_and_names_decide(tmp_path):
    from saaf.labels.stage import merge_parts, specific_names
    from saaf.tracks import TrackSet

    a = np.zeros((20, 40), np.uint16)
    a[5:15, 5:10], a[5:15, 10:15] = 1, 2  # touching halves
    a[5:15, 30:35] = 3  # apart
    ts = TrackSet.from_maps({0: a, 1: a.copy()}, backend="ground-truth")

    def inst(tid: int, name: str) -> dict:
        return {"track_id": tid, "kind": "object", "labels": [{"text": name, "level": "specific"}]}

    insts = [inst(1, "The Toy Duck"), inst(2, "a toy  duck"), inst(3, "toy duck")]
    assert specific_names(insts[0]) == specific_names(insts[1]) == {"toy duck"}
    assert merge_parts(insts, ts, [0, 1]) == 1 and insts[1]["part_of"] == 1 and "part_of" not in insts[2]
    vlm = [inst(1, "duck head"), inst(2, "duck body")]  # a VLM's crops: names differ, one is common
    vlm[0]["labels"].append({"text": "yellow rubber duck", "level": "specific"})
    vlm[1]["labels"].append({"text": "Yellow rubber duck", "level": "specific"})
    assert merge_parts(vlm, ts, [0, 1]) == 1 and vlm[1]["part_of"] == 1
    category = [inst(1, "toy duck"), inst(2, "toy boat")]
    category[0]["labels"].append({"text": "toy", "level": "category"})
    category[1]["labels"].append({"text": "toy", "level": "category"})
    assert merge_parts(category, ts, [0, 1]) == 0  # only specific names count
    other = [inst(1, "toy duck"), inst(2, "toy boat")]
    assert merge_parts(other, ts, [0, 1]) == 0  # touching, named otherwise: two objects
    b = a.copy()
    b[5:15, 10:15] = 0
    b[5:15, 20:25] = 2  # frame 1: the two apart
    ts2 = TrackSet.from_maps({0: a, 1: b}, backend="ground-truth")
    assert merge_parts([inst(1, "toy duck"), inst(2, "toy duck")], ts2, [0, 1], touch=0.5) == 1
    assert merge_parts([inst(1, "toy duck"), inst(2, "toy duck")], ts2, [0, 1], touch=0.8) == 0


def test_part_of_is_checked_and_old_files_load_unchanged(tmp_path):
    base = {"backend": "offline", "simulated": True, "shared": {}}
    lab = [{"text": "mug", "level": "specific"}]
    old = {**base, "instances": [{"track_id": 1, "labels": lab}, {"track_id": 2, "labels": lab}]}
    write_json(tmp_path / "old.json", old)
    data = read_labels(tmp_path / "old.json")
    assert part_roots(data) == {1: 1, 2: 2} and labels_by_track(data) == {1: lab, 2: lab}
    assert label_owners(data)["mug"] == [1, 2]
    for bad, match in (
        ([{"track_id": 1, "labels": lab, "part_of": 5}], "no other instance"),
        (
            [
                {"track_id": 1, "labels": lab, "part_of": 2},
                {"track_id": 2, "labels": lab, "part_of": 3},
                {"track_id": 3, "labels": lab},
            ],
            "itself part_of",
        ),
    ):
        write_json(tmp_path / "bad.json", {**base, "instances": bad})
        with pytest.raises(SaafError, match=match) as e:
            read_labels(tmp_path / "bad.json")
        assert "bad.json" in str(e.value)
