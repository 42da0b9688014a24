"""Issue 23: objects standing on a shelf are cut from the shelf's region and tracked apart.

A tiny ray-cast shelf (a back panel and a board, one colour with the objects on it, so that colour
never cuts) with two small boxes standing on the board in front of the panel: their depth is continuous
with the board along their bases and no crease is resolved, so the depth/colour graph makes one region
of shelf and boxes. RANSAC planes are off (``plane_min_frac`` 1: a shelf too small in the view for
them, as in a room) so that only the region's own geometry can tell the boxes from the shelf.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from saaf.io import write_png
from saaf.scene.camera import GL_TO_CV, Camera, look_at_gl
from saaf.scene.scene import Frame, Instance, Scene
from test_track_offline import write_scene_folder

# (id, min corner, max corner): axis-aligned boxes, world z up, the cameras at -y looking at +y.
PANEL, BOARD, LEFT, RIGHT = 10, 11, 1, 2
BOXES = [
    (PANEL, (-0.40, 0.28, 0.00), (0.40, 0.30, 0.60)),
    (BOARD, (-0.40, 0.00, 0.18), (0.40, 0.28, 0.20)),
    (LEFT, (-0.20, 0.08, 0.20), (-0.12, 0.16, 0.30)),
    (RIGHT, (0.10, 0.10, 0.20), (0.18, 0.18, 0.28)),
]
FAR_Y = 1.2  # a far wall (id 0), well behind the shelf


def _render(cam: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """rgb [H, W, 3], z-depth [H, W] and instance ids [H, W] (0: the far wall) of one view."""
    h, w = cam.height, cam.width
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    d_cam = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], -1).reshape(-1, 3)
    dirs = d_cam @ cam.c2w[:3, :3].T
    o = cam.c2w[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_best = np.where(dirs[:, 1] > 0, (FAR_Y - o[1]) / dirs[:, 1], np.inf)
        ids = np.zeros(len(dirs), np.int32)
        for bid, lo, hi in BOXES:
            t0 = (np.asarray(lo) - o) / dirs
            t1 = (np.asarray(hi) - o) / dirs
            tn = np.max(np.minimum(t0, t1), 1)
            tf = np.min(np.maximum(t0, t1), 1)
            hit = (tn < tf) & (tn > 0) & (tn < t_best)
            t_best[hit], ids[hit] = tn[hit], bid
    rgb = np.where((ids > 0)[:, None], [0.6, 0.45, 0.3], [0.8, 0.8, 0.85]).astype(np.float32)
    z = np.where(np.isfinite(t_best), t_best, 0.0)  # z-depth: d_cam has z = 1
    return rgb.reshape(h, w, 3), z.reshape(h, w).astype(np.float32), ids.reshape(h, w)


def _camera(a: float, size: tuple[int, int] = (128, 96)) -> Camera:
    w, h = size
    eye = np.array([0.9 * np.sin(a), -0.9 * np.cos(a), 0.55])
    c2w = look_at_gl(eye, np.array([0.0, 0.15, 0.22])) @ GL_TO_CV
    K = Camera.intrinsics(1.1 * w, 1.1 * w, w / 2, h / 2)
    return Camera(K=K, w2c=np.linalg.inv(c2w), width=w, height=h)


def _shelf_scene(root: Path, views: int = 10) -> Scene:
    frames = []
    for i, a in enumerate(np.linspace(-0.5, 0.5, views)):
        cam = _camera(a)
        rgb, z, ids = _render(cam)
        ids[ids >= PANEL] = 0  # the shelf is background (id 0, no instance entry), as other tools write it
        name = f"frame_{i:03d}.png"
        write_png(root / "images" / name, (rgb * 255 + 0.5).astype(np.uint8))
        write_png(root / "instance" / name, ids.astype(np.uint16))
        write_png(root / "depth" / name, np.round(z * 1000).astype(np.uint16))
        frames.append(
            Frame(
                index=i,
                name=name,
                image_path=root / "images" / name,
                camera=cam,
                depth_path=root / "depth" / name,
                instance_path=root / "instance" / name,
            )
        )
    instances = [Instance(LEFT, "left box"), Instance(RIGHT, "right box")]
    return write_scene_folder(Scene(root=root, frames=frames, source_format="test", instances=instances))


NO_PLANES = {"plane_min_frac": 1.0}


def _objects_alone(props: list[np.ndarray], ids: np.ndarray) -> dict[int, bool]:
    """Per box: whether one proposal holds most of it and little of anything else."""
    out = {}
    for b in (LEFT, RIGHT):
        obj = ids == b
        best = max(props, key=lambda m: int((m & obj).sum()))
        out[b] = bool((best & obj).sum() >= 0.7 * obj.sum() and (best & ~obj).sum() <= 0.3 * obj.sum())
    return out


def test_the_shelf_region_would_hold_both_boxes_and_is_split_into_shelf_and_boxes():
    from saaf.tracks.offline import OfflineSegmenter, OfflineSegmenterConfig

    rgb, z, ids = _render(_camera(0.2))
    cam = _camera(0.2)
    # Without the rule the shelf's region holds both boxes (the case the rule is for).
    old = OfflineSegmenter(OfflineSegmenterConfig(**NO_PLANES, surface_planes=0)).propose(rgb, z, cam)
    shelf = ids >= PANEL
    big = max(old, key=lambda m: int((m & shelf).sum()))
    assert all((big & (ids == b)).sum() >= 0.7 * (ids == b).sum() for b in (LEFT, RIGHT))
    props = OfflineSegmenter(OfflineSegmenterConfig(**NO_PLANES)).propose(rgb, z, cam)
    assert np.sum(props, axis=0).max() == 1
    assert _objects_alone(props, ids) == {LEFT: True, RIGHT: True}
    big = max(props, key=lambda m: int((m & shelf).sum()))
    assert (big & shelf).sum() >= 0.9 * shelf.sum()  # the shelf stays one proposal


def test_a_convex_object_is_not_cut_into_faces():
    """A box seen on a corner shows two or three faces, each on its own plane and each behind the
    others' planes (convex): nothing of it stands in front of a face, so it stays one proposal; the
    same box on the shelf is cut from it."""
    from saaf.tracks.offline import OfflineSegmenter, OfflineSegmenterConfig

    seg = OfflineSegmenter(OfflineSegmenterConfig(**NO_PLANES, min_area=0.002))
    for a in (-0.6, 0.0, 0.6):
        cam = _camera(a, size=(256, 192))
        rgb, z, ids = _render(cam)
        alone = np.where(ids == LEFT, z, 0.0).astype(np.float32)  # the box alone, nothing around it
        props = seg.propose(rgb, alone, cam)
        assert len(props) == 1 and (props[0] & (ids == LEFT)).sum() >= 0.95 * (ids == LEFT).sum()
        assert _objects_alone(seg.propose(rgb, z, cam), ids)[LEFT]


@pytest.fixture(scope="module")
def shelf_scene(tmp_path_factory) -> Scene:
    return _shelf_scene(tmp_path_factory.mktemp("shelf"))


def test_objects_standing_on_a_shelf_get_tracks_of_their_own(shelf_scene):
    from saaf.tracks.config import TracksConfig
    from saaf.tracks.offline import OfflineSegmenterConfig
    from saaf.tracks.stage import track_scene

    scene = replace(shelf_scene, test_every=0)
    cfg = TracksConfig(offline=OfflineSegmenterConfig(**NO_PLANES))
    ts, _ = track_scene(scene, cfg, progress=False)
    obj = ts.metrics["summary"]["object"]
    assert obj["exactly_one_track"] == obj["eligible"] == 2
    assert obj["mean_iou"] >= 0.7
    # The rule off: the shelf's track swallows both boxes.
    off = TracksConfig(offline=OfflineSegmenterConfig(**NO_PLANES, surface_planes=0))
    ts_off, _ = track_scene(scene, off, progress=False)
    assert ts_off.metrics["summary"]["object"]["exactly_one_track"] < 2


def test_an_object_inside_a_surface_track_starts_its_own_when_it_stands_off_the_plane():
    """A counter's track took in the mug standing on it (one proposal held both in an earlier view);
    now the mug is a proposal of its own, a tenth of the counter's: by size alone it would be a fragment
    of the counter's track, but it stands off the plane of the proposal that refines that track, so it
    starts a track. A strip of the counter itself (on its plane) still joins; without depth, as before."""
    from saaf.tracks.config import TracksConfig
    from saaf.tracks.loop import _off_surface, associate

    h, w = 60, 80
    cam = Camera(K=Camera.intrinsics(80.0, 80.0, w / 2, h / 2), w2c=np.eye(4), width=w, height=h)
    depth = np.full((h, w), 1.0, np.float32)  # a surface facing the camera 1 m away
    mug = np.zeros((h, w), bool)
    mug[20:32, 30:42] = True  # 144 px, 10 cm in front of the surface
    depth[mug] = 0.9
    strip = np.zeros((h, w), bool)
    strip[50:54, 5:41] = True  # 144 px of the surface tracked apart
    counter = ~mug & ~strip
    track = np.ones((h, w), bool)  # the counter's track holds everything
    cfg = TracksConfig(min_area=0.01)
    off = _off_surface([counter, mug, strip], depth, cam)
    assert off(1, 0) and not off(2, 0)
    id_map, next_id, stats, _ = associate({1: track}, [counter, mug, strip], 2, cfg, off)
    assert stats["split"] == 1 and next_id == 3
    assert (id_map[mug] == 2).all() and (id_map[counter] == 1).all() and (id_map[strip] == 1).all()
    id_map, next_id, stats, _ = associate({1: track}, [counter, mug, strip], 2, cfg)
    assert stats["split"] == 0 and (id_map == 1).all()
    assert _off_surface([counter, mug], None, cam) is None


class _Frames:
    """FrameData's depth and camera for fixed arrays (what ``_merge_3d`` reads)."""

    def __init__(self, depths: dict[int, np.ndarray], cam: Camera) -> None:
        self.depths, self.cam = depths, cam

    def depth(self, f: int) -> np.ndarray:
        return self.depths[f]

    def camera(self, f: int) -> Camera:
        return self.cam


def test_a_track_joins_one_other_without_moving_the_group_it_is_in():
    """A piece of floor tracked where a book was (frames the book's track is not in, the same place:
    'respawned') joins the book's track; that it also lies on the floor's plane must not take the book
    into the floor: each track makes one link, its own."""
    from saaf.tracks.config import TracksConfig
    from saaf.tracks.loop import _merge_3d

    h, w = 60, 80
    cam = Camera(K=Camera.intrinsics(80.0, 80.0, w / 2, h / 2), w2c=np.eye(4), width=w, height=h)
    v, u = np.mgrid[0:h, 0:w]
    spot = (v >= 20) & (v < 40) & (u >= 30) & (u < 50)
    floor_d = np.full((h, w), 1.0, np.float32)  # the floor, facing the camera 1 m away
    book_d = floor_d.copy()
    book_d[spot] = np.where(u < 40, 0.93, 0.99)[spot]  # the book: two faces, not one plane
    # The floor piece, smaller than the book: mostly on the floor, a rim raised (the book's edge).
    part = spot & (u >= 34) & (u < 46)
    piece_d = floor_d.copy()
    piece_d[part & (v >= 37)] = 0.95
    floor, book, piece = 1, 2, 3
    maps, depths = {}, {}
    for f in range(4):
        m = np.full((h, w), floor, np.int32)
        if f < 2:
            m[spot] = book
        else:
            m[part] = piece
        maps[f], depths[f] = m, book_d if f < 2 else piece_d
    frames = _Frames(depths, cam)
    merges = _merge_3d(maps, frames, TracksConfig())
    assert merges >= 1
    assert (maps[0][spot] == book).all() and (maps[1][spot] == book).all()  # not the floor's
    assert (maps[2][part] == book).all()  # the piece joined the book


def test_a_track_does_not_take_the_surface_behind_it_from_a_proposal_that_holds_both():
    """A ball's track (1.0 m away) is taken over by a proposal that also holds the shelf's back panel
    behind it (1.3 m): the track takes the ball and leaves the panel, where it would otherwise drift onto
    the panel. A proposal that continues the ball in depth (it came further into view) is taken whole;
    without depth, as before."""
    from saaf.tracks.config import TracksConfig
    from saaf.tracks.loop import _behind, associate

    h, w = 60, 80
    depth = np.full((h, w), 1.3, np.float32)  # the panel
    ball = np.zeros((h, w), bool)
    ball[20:36, 30:46] = True
    depth[ball] = 1.0
    both = np.zeros((h, w), bool)
    both[10:50, 20:60] = True  # the ball and the panel around it
    assert (_behind(both, ball, depth) == (both & ~ball)).all()
    cfg = TracksConfig(min_area=0.01)
    cut = lambda m, t: _behind(m, t, depth)  # noqa: E731
    id_map, next_id, _, _ = associate({1: ball}, [both], 2, cfg, None, cut)
    assert (id_map[ball] == 1).all() and (id_map[both & ~ball] == 0).all() and next_id == 2
    id_map, _, _, _ = associate({1: ball}, [both], 2, cfg)
    assert (id_map[both] == 1).all()
    # The ball's other half came into view: its depth continues across the border and is kept.
    more = ball.copy()
    more[20:36, 46:52] = True
    depth[20:36, 46:52] = 1.01
    assert not _behind(more, ball, depth).any()
    id_map, _, _, _ = associate({1: ball}, [more], 2, cfg, None, cut)
    assert (id_map[more] == 1).all()


def test_two_sides_of_one_object_seen_by_turns_are_one_box_and_two_objects_side_by_side_are_not():
    """A ball tracked front and back by turns: the halves' boxes overlap little (IoU ~0.2) but their
    union is no longer than the ball, so the 3-D merge may join them; two like balls side by side, or a
    small thing against a large one, stay apart."""
    from saaf.arrays import box_iou
    from saaf.tracks.loop import _one_object

    front = np.array([[0.0, 0.0, 0.0], [0.08, 0.05, 0.08]])
    back = np.array([[0.0, 0.04, 0.0], [0.08, 0.09, 0.08]])
    assert box_iou(front, back) < 0.3 and _one_object(front, back)
    beside = front + np.array([0.075, 0.0, 0.0])  # a second ball touching the first
    assert not _one_object(front, beside)
    small = np.array([[0.07, 0.0, 0.0], [0.11, 0.04, 0.04]])  # a golf ball against it
    assert not _one_object(front, small)
