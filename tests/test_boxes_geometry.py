"""3D boxes from geometry (issue 23): a track's pixels back-projected with depth, checked against the other
views, boxed with the bottom taken to the surface the object stands on; the Locator's "track" mode and
its fall-backs; the per-size box report."""

from __future__ import annotations

import numpy as np
import pytest

from saaf.errors import SaafError
from saaf.eval.metrics import by_size, size_class
from saaf.query.boxes import consistent, geometry_box, track_boxes, track_points
from saaf.query.config import QueryConfig
from saaf.query.locate import Locator
from saaf.scene.camera import Camera, look_at_gl

# A ball of radius R resting on the plane z = 0 at the origin: its true box.
R = 0.05
BALL = np.array([[-R, -R, 0.0], [R, R, 2 * R]])
W, H = 160, 120


def _cameras(n: int = 12, elevation_deg: float = 35.0, dist: float = 0.6) -> dict[int, Camera]:
    """``n`` cameras on a ring looking at the ball from above (its bottom is never seen)."""
    K = Camera.intrinsics(150.0, 150.0, W / 2, H / 2)
    e = np.radians(elevation_deg)
    cams = {}
    for i in range(n):
        a = 2 * np.pi * i / n
        eye = dist * np.array([np.cos(a) * np.cos(e), np.sin(a) * np.cos(e), np.sin(e)])
        cams[i] = Camera.from_c2w_gl(look_at_gl(eye, (0.0, 0.0, R)), K, W, H)
    return cams


def _raycast(cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """(z-depth [H, W], track ids [H, W]: 1 on the ball, 0 on the plane) by casting each pixel's ray."""
    c = cam.center
    d = cam.unproject(np.ones((cam.height, cam.width))) - c  # unit camera-z: the ray parameter is z-depth
    s = np.array([0.0, 0.0, R])
    oc = c - s
    a = np.einsum("hwk,hwk->hw", d, d)
    b = 2 * np.einsum("hwk,k->hw", d, oc)
    disc = b * b - 4 * a * (oc @ oc - R * R)
    t_ball = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_plane = np.where(d[..., 2] < 0, -c[2] / d[..., 2], np.inf)
    ball = t_ball < t_plane
    depth = np.where(ball, t_ball, np.where(np.isfinite(t_plane), t_plane, 0.0))
    return depth.astype(np.float32), ball.astype(np.int32)


@pytest.fixture(scope="module")
def views():
    cams = _cameras()
    rendered = {f: _raycast(c) for f, c in cams.items()}
    return cams, {f: r[0] for f, r in rendered.items()}, {f: r[1] for f, r in rendered.items()}


def test_the_ball_box_reaches_the_surface_it_stands_on(views):
    """The back-projected pixels reach the ball's sides and top to within a pixel's footprint (~0.6 cm
    here); its bottom is hidden from every camera, and the ring around its mask shows the plane it rests
    on: the box's bottom is lowered to z = 0. Without the ring the bottom stays well above."""
    cams, depth, ids = views
    boxes = track_boxes(ids, cams, depth.get)
    np.testing.assert_allclose(boxes[1], BALL, atol=0.008)
    pts, ring, _ = track_points(ids, cams, depth.get)
    assert geometry_box(pts[1], None)[0, 2] > 0.015  # the lowest visible point is well above the plane
    assert abs(geometry_box(pts[1], ring[1])[0, 2]) < 0.003


def test_a_mask_leaking_in_one_view_is_voted_out(views):
    """One frame's mask spills 6 px onto the plane beside the ball: those points are outside the mask in
    the other views (the visual-hull test), so the box does not stretch; every point of the true masks
    passes the test."""
    from scipy import ndimage

    cams, depth, ids = views
    leaky = dict(ids)
    leaky[0] = ndimage.binary_dilation(ids[0] == 1, iterations=6).astype(np.int32)
    pts, ring, grid = track_points(leaky, cams, depth.get)
    keep = consistent(pts[1], 1, grid, cams)
    stretched = geometry_box(pts[1], ring[1])
    assert np.max(np.abs(stretched - BALL)) > 0.02
    np.testing.assert_allclose(geometry_box(pts[1], ring[1], keep), BALL, atol=0.01)
    clean, _, grid_clean = track_points(ids, cams, depth.get)
    assert consistent(clean[1], 1, grid_clean, cams).mean() > 0.95


def test_eroding_the_mask_keeps_the_points_away_from_its_edge(views):
    """``erode_px`` takes only the pixels that far inside each mask: fewer points and a box inside the
    full one. The sides barely move (a side seen at a mask's edge in one view is inside the mask in the
    views at right angles), the bottom rises: the lowest visible points lie at the mask's lower edge in
    every view."""
    cams, depth, ids = views
    full, _, _ = track_points(ids, cams, depth.get)
    inner, _, _ = track_points(ids, cams, depth.get, erode_px=2)
    assert len(inner[1]) < 0.8 * len(full[1])
    b_full, b_inner = geometry_box(full[1]), geometry_box(inner[1])
    assert np.all(b_inner[0] >= b_full[0] - 0.001) and np.all(b_inner[1] <= b_full[1] + 0.001)
    assert b_inner[0, 2] > b_full[0, 2] + 0.005


def test_frames_without_depth_add_no_points(views):
    """A frame whose depth is unknown (None) adds no points; the box comes from the others."""
    cams, depth, ids = views
    boxes = track_boxes(ids, cams, lambda f: None if f % 2 else depth[f])
    np.testing.assert_allclose(boxes[1], BALL, atol=0.01)
    assert track_boxes(ids, cams, lambda f: None) == {}


def _locator(box: str, boxes: dict[int, np.ndarray]) -> Locator:
    rng = np.random.default_rng(0)
    n = 200
    means = rng.uniform(-1, 1, (n, 3))
    feats = np.tile([1.0, 0.0], (n, 1))
    return Locator(
        means=means,
        opacities=np.full(n, 0.9),
        features=feats,
        extents=np.full((n, 3), 0.01),
        tau=0.5,
        box=box,
        track_boxes=boxes,
    )


def test_locator_reads_the_target_track_box_and_falls_back_to_the_gaussians():
    """Mode "track": the answer's track box and its centre, the Gaussians as selected; mode "gaussians",
    a track without a box, no track, or an answer over several codes: the Gaussians' box."""
    geo = {7: np.array([[0.0, 0.0, 0.0], [0.1, 0.2, 0.3]])}
    code = np.array([[1.0, 0.0]])
    tracked = _locator("track", geo)
    plain = _locator("gaussians", geo)
    sel = tracked.select(code, 7)
    base = plain.select(code, 7)
    np.testing.assert_array_equal(sel.box, geo[7])
    np.testing.assert_allclose(sel.centroid, [0.05, 0.1, 0.15])
    np.testing.assert_array_equal(sel.indices, base.indices)
    assert not np.allclose(base.box, geo[7])
    for other in (tracked.select(code, 3), tracked.select(code), tracked.select(np.repeat(code, 2, 0), 7)):
        np.testing.assert_allclose(other.box, base.box)
    sel.box[0, 0] = 5.0  # a caller's edit never reaches the cached box
    assert tracked.track_boxes[7][0, 0] == 0.0


def test_box_mode_is_validated():
    assert QueryConfig().box == "track"
    assert QueryConfig(box="gaussians").box == "gaussians"
    with pytest.raises(SaafError, match="--box"):
        QueryConfig(box="hull")


def test_size_classes_by_the_largest_side():
    assert size_class(np.array([[0, 0, 0], [0.07, 0.07, 0.07]])) == "small"
    assert size_class(np.array([[0, 0, 0], [0.07, 0.07, 0.11]])) == "medium"
    assert size_class(np.array([[0, 0, 0], [0.07, 0.07, 0.22]])) == "large"
    out = by_size([("small", 0.5), ("small", 0.7), ("large", 0.2)])
    assert out["small"] == {"n": 2, "mean": pytest.approx(0.6)}
    assert out["medium"]["n"] == 0 and np.isnan(out["medium"]["mean"])
