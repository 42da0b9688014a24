"""reclaim_hidden: an object track gets its pixels back in the frames another track covered it in."""

from __future__ import annotations

import numpy as np
import pytest

from test_track_offline import FLOOR_ID, WALL_ID, make_toy_scene


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    from saaf.tracks.base import FrameData

    scene = make_toy_scene(tmp_path_factory.mktemp("reclaim"), views=12)
    truth = {f: scene.load_instance(f).astype(np.int32) for f in range(len(scene.frames))}
    kinds = {FLOOR_ID: "background", WALL_ID: "background", **{i: "object" for i in (3, 4, 5, 6)}}
    return scene, FrameData(scene), truth, kinds


def test_an_object_covered_by_its_neighbours_track_in_early_frames_gets_them_back(toy):
    """Sphere 4 went into sphere 6's track in frames 0-2 (as a ball into the loaf it touched, before a
    proposal cut it apart) and into the floor's in frame 3 (a small object taken by the table): each of
    those frames gives it back, nothing else moves."""
    from saaf.tracks.config import TracksConfig
    from saaf.tracks.surfaces import reclaim_hidden

    scene, frames, truth, kinds = toy
    maps = {f: m.copy() for f, m in truth.items()}
    for f in (0, 1, 2):
        maps[f][truth[f] == 4] = 6
    maps[3][truth[3] == 4] = FLOOR_ID
    out, stats = reclaim_hidden(maps, frames, kinds, TracksConfig(min_area=0.01))
    assert stats["reclaimed"] == 4
    for f in (0, 1, 2, 3):
        sphere = truth[f] == 4
        assert (out[f][sphere] == 4).mean() > 0.9, f
        assert ((out[f] == 4) & ~sphere).sum() <= 0.05 * sphere.sum(), f
    for f in range(4, len(truth)):
        assert (out[f] == maps[f]).all()


def test_a_track_that_is_the_whole_of_another_there_is_left_to_the_merge(toy):
    """Sphere 4 tracked as track 7 in frames 0-3 (an id switch, not a part of a bigger mask): track 4's
    surface is all of track 7 there, so nothing moves; nor does a background track claim anything."""
    from saaf.tracks.config import TracksConfig
    from saaf.tracks.surfaces import reclaim_hidden

    scene, frames, truth, kinds = toy
    maps = {f: m.copy() for f, m in truth.items()}
    for f in (0, 1, 2, 3):
        maps[f][truth[f] == 4] = 7
        maps[f][truth[f] == WALL_ID] = FLOOR_ID  # the wall, a background track, missing in 0-3
    out, stats = reclaim_hidden(maps, frames, {**kinds, 7: "object"}, TracksConfig(min_area=0.01))
    assert stats["reclaimed"] == 0
    assert all((out[f] == maps[f]).all() for f in maps)


def test_tracks_json_entries_round_trip_unchanged():
    """Track.to_json writes what tracks.json always held (same keys, order and values); an entry written
    before kinds existed reads as an object."""
    import json

    from saaf.tracks.trackset import Track

    entry = {"id": 3, "areas": {"2": 40, "10": 7}, "best_frame": 2, "top_frames": [2, 10], "num_frames": 2}
    track = Track.from_json(entry)
    assert track.kind == "object" and track.areas == {2: 40, 10: 7}
    out = track.to_json()
    assert json.dumps(out) == json.dumps({**entry, "areas": {"2": 40, "10": 7}, "kind": "object"}), (
        "keys, order and values as before"
    )
    assert Track.from_json(out) == track
