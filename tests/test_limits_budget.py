"""Issue 23: the resolution and the Gaussian budget follow the scene (saaf.scene.limits), and the tracker
works below the images' size (ScaledFrames) and hands back full-size masks."""

from __future__ import annotations

import numpy as np
import pytest

from saaf.scene.limits import (
    MAX_SCALED_GAUSSIANS,
    SPLAT_REFERENCE_PIXELS,
    TRACK_MAX_PIXELS,
    estimate_fit_memory,
    pixel_factor,
    scaled_count,
    track_factor,
)
from test_track_room import _Scene  # a scene of views of one size, all the estimate reads


def test_gaussian_counts_grow_with_the_training_views_pixels_never_below_the_given():
    assert SPLAT_REFERENCE_PIXELS == 160 * 120
    assert pixel_factor(320, 240, 2) == 1.0 and scaled_count(20_000, 320, 240, 2) == 20_000
    assert pixel_factor(640, 480, 2) == 4.0 and scaled_count(20_000, 640, 480, 2) == 80_000
    assert scaled_count(20_000, 640, 480, 1) == 320_000
    assert scaled_count(20_000, 100, 80, 2) == 20_000  # a smaller scene keeps the preset's counts
    assert scaled_count(0, 640, 480, 2) == 0  # no cap stays no cap
    assert scaled_count(20_000, 7680, 4320, 1) == MAX_SCALED_GAUSSIANS
    assert scaled_count(2 * MAX_SCALED_GAUSSIANS, 7680, 4320, 1) == 2 * MAX_SCALED_GAUSSIANS  # as given


def test_tracker_factor_keeps_frames_within_its_pixel_budget():
    assert track_factor(320, 240) == 1 and track_factor(640, 480) == 2
    assert track_factor(1920, 1080) == 6 and (1920 // 6) * (1080 // 6) <= TRACK_MAX_PIXELS
    assert track_factor(640, 480, 0) == 1
    assert track_factor(4000, 10) == 1  # never below 8 pixels a side


def test_tracks_config_holds_the_limits_frame_budget_and_sam2_sees_full_frames():
    from saaf.tracks.config import TracksConfig
    from saaf.tracks.config import track_factor as tracker_factor

    assert TracksConfig().max_pixels == TRACK_MAX_PIXELS
    assert tracker_factor(TracksConfig(), 640, 480) == 2
    assert tracker_factor(TracksConfig(backend="sam2"), 640, 480) == 1
    with pytest.raises(Exception, match="max-pixels"):
        TracksConfig(max_pixels=-1)


def test_memory_estimate_counts_the_scaled_cap_and_the_trackers_frame_size():
    est = estimate_fit_memory(_Scene(96, 640, 480), 2, 20_000)
    assert est.gaussians == 80_000
    assert estimate_fit_memory(_Scene(96, 640, 480), 2, 20_000, scaled=False).gaussians == 20_000
    full = estimate_fit_memory(_Scene(96, 640, 480), 2, 20_000, track_pixels=0)
    assert full.tracker_bytes > est.tracker_bytes  # per-frame arrays at 640x480, not 320x240


def test_scaled_frames_average_images_sample_depth_and_scale_cameras():
    from saaf.scene.camera import Camera
    from saaf.scene.scene import Frame, Scene
    from saaf.tracks.base import ScaledFrames, block_mean, upsample_ids

    K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    cam = Camera(K=K, w2c=np.eye(4), width=64, height=48)
    scene = Scene(
        root=".",
        frames=[Frame(index=0, name="f", image_path="x", camera=cam)],
        source_format="test",
    )
    img = np.random.default_rng(0).random((48, 64, 3)).astype(np.float32)
    depth = np.arange(48 * 64, dtype=np.float32).reshape(48, 64)
    scene.load_image = lambda i: img  # type: ignore[method-assign]
    frames = ScaledFrames(scene, 2, depth_fn=lambda i: depth)
    small = frames.camera(0)
    assert (small.width, small.height) == (32, 24) and small.fx == 50.0 and small.cx == 16.0
    np.testing.assert_allclose(frames.image(0)[3, 5], img[6:8, 10:12].mean((0, 1)), rtol=1e-6)
    assert frames.depth(0)[3, 5] == depth[7, 11]  # a sample, never an average across an edge
    assert block_mean(img, 1) is img
    ids = np.array([[1, 2], [3, 0]], np.int32)
    up = upsample_ids(ids, 2, 5, 5)
    assert up.shape == (5, 5) and (up[:2, :2] == 1).all() and (up[4, :2] == 3).all() and up[4, 4] == 0
