"""Issue 23: the room's tracking rules on tiny synthetic frames, and the fit's memory limit."""

from __future__ import annotations

from pathlib import Path

import pytest

from saaf.errors import SaafError
from saaf.scene.limits import FitMemory, check_fit_memory, estimate_fit_memory
from saaf.scene.synth.config import SynthConfig


def test_room_layout_defaults_to_640x480_and_table_tops_stay_320x240():
    assert SynthConfig(layout="room").image_size == (640, 480)
    assert SynthConfig().image_size == (320, 240)
    assert SynthConfig(layout="room", size=(320, 240)).image_size == (320, 240)


class _Cam:
    def __init__(self, w: int, h: int) -> None:
        self.width, self.height = w, h


class _Scene:
    def __init__(self, views: int, w: int, h: int) -> None:
        self.frames = [type("F", (), {"camera": _Cam(w, h)})() for _ in range(views)]


def test_memory_estimate_grows_with_views_pixels_and_gaussians():
    small = estimate_fit_memory(_Scene(24, 320, 240), 2, 20_000)
    more_views = estimate_fit_memory(_Scene(96, 320, 240), 2, 20_000)
    more_px = estimate_fit_memory(_Scene(24, 640, 480), 2, 20_000)
    more_g = estimate_fit_memory(_Scene(24, 320, 240), 2, 2_000_000)
    assert more_views.tracker_bytes > small.tracker_bytes and more_views.splat_bytes > small.splat_bytes
    # The tracker works at 320x240 at most (TracksConfig.max_pixels): 640x480 grows its full-size id maps.
    assert more_px.tracker_bytes > small.tracker_bytes + 24 * (640 * 480 - 320 * 240) * 4 - 1
    full = estimate_fit_memory(_Scene(24, 640, 480), 2, 20_000, track_pixels=0)
    assert full.tracker_bytes > 3 * small.tracker_bytes
    assert more_g.splat_bytes > small.splat_bytes + 1_000_000 * 59 * 4
    no_splat = estimate_fit_memory(_Scene(24, 320, 240), 2, 20_000, splat=False)
    assert no_splat.splat_bytes == 0 and no_splat.tracker_bytes == small.tracker_bytes


def test_memory_limit_names_the_option_to_lower():
    big_splat = FitMemory(200, 1920, 1080, 1, 5_000_000, splat_bytes=40 << 30, tracker_bytes=3 << 30)
    with pytest.raises(SaafError) as e:
        check_fit_memory(big_splat, available=8 << 30)
    assert (
        e.value.where == "--downscale" and "40.0 GiB" in str(e.value) and "8.0 GiB available" in str(e.value)
    )
    big_track = FitMemory(5000, 1920, 1080, 4, 20_000, splat_bytes=1 << 30, tracker_bytes=50 << 30)
    with pytest.raises(SaafError) as e:
        check_fit_memory(big_track, available=8 << 30)
    assert e.value.where == "--views"
    check_fit_memory(FitMemory(24, 320, 240, 2, 20_000, 1 << 20, 1 << 20), available=8 << 30)  # fits


def test_fit_refuses_a_scene_too_large_before_the_run_folder_exists(tmp_path: Path, monkeypatch):
    from saaf.app.fit import fit
    from saaf.scene.synth import builtin_scene

    monkeypatch.setattr("saaf.scene.limits.available_bytes", lambda: 1 << 20)  # a 1 MiB machine
    out = tmp_path / "run"
    with pytest.raises(SaafError, match="GiB available|MiB"):
        fit(builtin_scene(), out, fast=True)
    assert not out.exists()


def test_scene_checks_memory_note_counts_the_splats_default_budget():
    """saaf scene check's note assumes the splat stage's default Gaussian cap, which the scene layer keeps
    as a copy of its own (it cannot import the splat's config)."""
    from saaf.scene.limits import DEFAULT_MAX_GAUSSIANS
    from saaf.splat.fit import SplatConfig

    assert SplatConfig().strategy.max_gaussians == DEFAULT_MAX_GAUSSIANS
