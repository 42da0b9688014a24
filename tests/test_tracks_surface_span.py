"""Issue 23: a flat object that fills one close-up view (a book on the floor) is no background surface: a
surface spans much of most of the views that see it (TracksConfig.surface_span_frames)."""

from __future__ import annotations

import numpy as np

from test_track_offline import FLOOR_ID, make_toy_scene


def test_span_is_the_larger_extent_fraction():
    from saaf.tracks.surfaces import _span

    m = np.zeros((10, 20), np.int32)
    m[2:4, 0:15] = 7
    assert _span(m, 7) == 0.75 and _span(m, 3) == 0.0


def test_a_flat_track_that_fills_only_a_close_up_stays_an_object(tmp_path):
    from saaf.tracks.base import FrameData
    from saaf.tracks.config import TracksConfig
    from saaf.tracks.surfaces import mark_background

    scene = make_toy_scene(tmp_path / "toy")
    frames = list(range(len(scene.frames)))
    maps = {}
    for f in frames:
        gt = scene.load_instance(f)
        m = np.zeros_like(gt, np.int32)
        floor = gt == FLOOR_ID
        if f > 0:  # elsewhere only a corner patch of it, as a book is when seen from afar
            h, w = gt.shape
            patch = np.zeros_like(floor)
            patch[h - h // 4 :, : w // 4] = True
            floor &= patch
        m[floor] = 10
        maps[f] = m
    _, kinds, _ = mark_background(
        {f: m.copy() for f, m in maps.items()}, FrameData(scene), frames, TracksConfig()
    )
    assert "background" not in kinds.values()
    # Counted in its largest frame alone (the rule before), the same track was a surface.
    old = TracksConfig(surface_span_frames=0.0)
    _, kinds, _ = mark_background({f: m.copy() for f, m in maps.items()}, FrameData(scene), frames, old)
    assert list(kinds.values()) == ["background"]
