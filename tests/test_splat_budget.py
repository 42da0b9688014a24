"""Issue 23: the splat's start and Gaussian cap follow the scene (depth top-up, training-view pixels), and
the fast field's steps follow its views."""

from __future__ import annotations

import numpy as np


def _depth_scene(w: int = 64, h: int = 48, views: int = 4, points: int = 100, downscale: int = 1):
    from saaf.scene.camera import Camera, look_at_gl
    from saaf.scene.scene import Frame, Scene

    K = Camera.intrinsics(50.0, 50.0, w / 2, h / 2)
    frames = []
    for i in range(views):
        a = 2 * np.pi * i / views
        c2w = look_at_gl(np.array([2 * np.cos(a), 2 * np.sin(a), 0.5]))
        cam = Camera.from_c2w_gl(c2w, K, w, h)
        frames.append(Frame(index=i, name=f"f{i}", image_path="x", camera=cam, depth_path="d"))
    rng = np.random.default_rng(0)
    scene = Scene(
        root=".",
        frames=frames,
        source_format="test",
        points_xyz=rng.uniform(-0.5, 0.5, (points, 3)),
        points_rgb=np.full((points, 3), 128, np.uint8),
    )
    scene.downscale = downscale
    scene.load_depth = lambda i: np.full((h, w), 2.0, np.float32)  # type: ignore[method-assign]
    scene.load_image = lambda i: np.full((h, w, 3), 0.5, np.float32)  # type: ignore[method-assign]
    return scene


def test_sparse_points_are_topped_up_from_depth_to_init_points():
    from saaf.splat.fit import SplatConfig, initial_points

    scene = _depth_scene()
    train = [0, 1, 2, 3]
    xyz, rgb, source = initial_points(scene, train, SplatConfig(init_points=500))
    assert source == "points+depth" and len(xyz) == len(rgb) == 500
    np.testing.assert_allclose(xyz[:100], scene.points_xyz)  # every sparse point is kept
    xyz, _, source = initial_points(scene, train, SplatConfig(init_points=500, depth_top_up=False))
    assert source == "points" and len(xyz) == 100
    xyz, _, source = initial_points(scene, train, SplatConfig(init_points=50))
    assert source == "points" and len(xyz) == 50  # enough points: subsampled as before


def test_splat_budget_follows_the_training_views_pixels():
    from saaf.splat.fit import SplatConfig, pixel_budget

    cfg = SplatConfig(init_points=10_000, scale_to_pixels=True)
    big, note = pixel_budget(cfg, _depth_scene(640, 480, downscale=2))
    assert (big.init_points, big.strategy.max_gaussians, big.mcmc.cap_max) == (40_000, 80_000, 80_000)
    assert note == {"pixel_factor": 4.0, "scaled": True, "init_points": 40_000, "max_gaussians": 80_000}
    small, _ = pixel_budget(cfg, _depth_scene(320, 240, downscale=2))
    assert (small.init_points, small.strategy.max_gaussians) == (10_000, 20_000)
    # saaf splat's own default keeps the counts it is given; saaf fit's presets scale them.
    fixed, note = pixel_budget(SplatConfig(init_points=10_000), _depth_scene(640, 480))
    assert (fixed.init_points, fixed.strategy.max_gaussians, note["scaled"]) == (10_000, 20_000, False)


def test_field_steps_follow_the_views_when_visits_per_view_is_set():
    from saaf.app.presets import preset_config
    from saaf.field.train import FieldConfig, field_steps

    assert field_steps(FieldConfig(steps=150), 84) == 150
    assert field_steps(FieldConfig(steps=150, visits_per_view=8.0), 18) == 150  # the built-in scene
    assert field_steps(FieldConfig(steps=150, visits_per_view=8.0), 84) == 672  # the 96-view room
    fast = preset_config("offline", fast_mode=True)
    assert fast.field.visits_per_view == 8.0 and fast.splat.scale_to_pixels and fast.splat.depth_top_up
    assert preset_config("offline").field.visits_per_view == 0.0
    assert preset_config("offline").splat.scale_to_pixels and preset_config("real").splat.scale_to_pixels
