"""SAM2 backend on tiny randomly initialised models saved locally (no weights can be downloaded here): the
automatic mask path, propagation, resume from saved frames, the whole loop through merge_and_filter and
the checkpoint checks. Recognition quality cannot be tested."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from saaf.errors import SaafError
from saaf.scene.camera import Camera
from saaf.scene.scene import Frame, Scene
from saaf.tracks.base import FrameData
from saaf.tracks.sam2 import (
    FrameCache,
    Sam2Backend,
    Sam2Config,
    Sam2Propagator,
    Sam2Segmenter,
    load_sam2,
    pixel_values,
    sam2_provenance,
    save_random_sam2,
)

LOOSE = dict(points_per_side=4, pred_iou_thresh=-1e9, min_mask_area=0.0)  # a random model's scores are noise


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return save_random_sam2(tmp_path_factory.mktemp("sam2") / "tiny", seed=0)


@pytest.fixture(scope="module")
def models(ckpt):
    """The image model as saved; the video model with its object-score head lifted by +4.

    At a target frame the random head scores every object ~7e-4: a coin toss on "present", on which an
    empty propagation would pass as well as a working one. The lift makes every conditioned object
    present, so the tests below can demand a mask for each track they propagate.
    """
    image, video, _ = load_sam2(Sam2Config(model=str(ckpt)))
    with torch.no_grad():
        video.mask_decoder.pred_obj_score_head.proj_out.bias += 4.0
    return image, video


def _frames(tmp_path, n: int = 2, w: int = 64, h: int = 48) -> FrameData:
    from saaf.io import write_png

    rng = np.random.default_rng(0)
    K = Camera.intrinsics(50, 50, w / 2, h / 2)
    frames = []
    for i in range(n):
        path = tmp_path / f"f{i}.png"
        write_png(path, rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
        frames.append(Frame(i, path.name, path, Camera(K=K, w2c=np.eye(4), width=w, height=h)))
    return FrameData(Scene(root=tmp_path, frames=frames, source_format="test"))


def _boxes() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    a = np.zeros((48, 64), bool)
    a[5:25, 5:30] = True
    b = np.zeros((48, 64), bool)
    b[20:45, 35:60] = True
    c = np.zeros((48, 64), bool)
    c[30:46, 2:20] = True
    return a, b, c


def test_pixel_values_shape_and_normalisation():
    x = pixel_values(np.full((30, 40, 3), 0.485, np.float32), 64)
    assert x.shape == (3, 64, 64)
    assert abs(float(x[0].mean())) < 1e-5  # the mean colour maps to 0 in the red channel


def test_automatic_masks_are_disjoint_capped_and_batch_independent(models, tmp_path):
    image = _frames(tmp_path).image(0)
    props = Sam2Segmenter(models[0], Sam2Config(**LOOSE)).propose(image)
    assert len(props) >= 2, "a random model still yields masks when every score is accepted"
    total = np.zeros((48, 64), int)
    for m in props:
        assert m.dtype == bool and m.shape == (48, 64) and m.any()
        total += m
    assert total.max() == 1
    assert [int(m.sum()) for m in props] == sorted((int(m.sum()) for m in props), reverse=True)
    # Every prompt kept (no skipping, no de-duplication, no cap): batches of 3 give the masks of one batch.
    every = dict(LOOSE, skip_covered=False, dedupe_iou=1.01, max_proposals=99)
    full = Sam2Segmenter(models[0], Sam2Config(**every))
    big = full.propose(image)
    small = Sam2Segmenter(models[0], Sam2Config(**every, points_per_batch=3)).propose(image)
    assert full.decoded == 16 and len(big) >= 2
    assert sorted(m.tobytes() for m in small) == sorted(m.tobytes() for m in big)
    # Skipping points inside kept masks decodes fewer prompts.
    skip = Sam2Segmenter(models[0], Sam2Config(**LOOSE, points_per_batch=2))
    assert skip.propose(image) and skip.decoded < 16
    assert len(Sam2Segmenter(models[0], Sam2Config(**LOOSE, max_proposals=2)).propose(image)) <= 2
    assert Sam2Segmenter(models[0], Sam2Config(**{**LOOSE, "pred_iou_thresh": 1e9})).propose(image) == []
    big = dict(LOOSE, min_mask_area=0.99)
    assert Sam2Segmenter(models[0], Sam2Config(**big)).propose(image) == []


def test_each_object_runs_once_per_frame_and_calls_are_independent(models, tmp_path, monkeypatch):
    frames = _frames(tmp_path, n=3)
    prop = Sam2Propagator(models[1], frames, Sam2Config())
    with pytest.raises(SaafError, match="start"):
        prop.propagate({0: {1: np.ones((48, 64), bool)}}, 1)
    prop.start([0, 1, 2])
    calls = []
    real = type(models[1])._run_single_frame_inference

    def counting(self, *args, **kwargs):
        calls.append((kwargs["obj_idx"], kwargs["frame_idx"]))
        return real(self, *args, **kwargs)

    monkeypatch.setattr(type(models[1]), "_run_single_frame_inference", counting)
    a, b, c = _boxes()
    out = prop.propagate({0: {3: a, 8: b}}, 1)
    assert set(out) == {3, 8}, "every conditioned object is present at the target"
    for m in out.values():
        assert m.shape == (48, 64) and m.dtype == bool and m.any()
    assert not np.any(out[3] & out[8])
    assert len(calls) == 4  # two objects: once at the source (conditioning), once at the target
    # Track 5 only in the second source; 3 in both: conditioned on the first (most trusted) only.
    calls.clear()
    again = prop.propagate({1: {3: a}, 0: {3: b, 5: c}}, 2)
    assert set(again) == {3, 5} and len(calls) == 4
    assert not np.any(again[3] & again[5])
    assert sorted(prop.session.obj_ids) in ([3], [5])  # only the last group's objects are in the session
    # The same inputs give the same masks whatever ran before (the resume relies on it).
    first = prop.propagate({0: {3: a, 8: b}}, 1)
    assert set(first) == set(out) and all(np.array_equal(first[k], out[k]) for k in out)
    assert prop.propagate({}, 1) == {}
    assert prop.propagate({0: {4: np.zeros((48, 64), bool)}}, 1) == {}


def test_saved_frames_are_replayed_without_the_model(models, tmp_path):
    frames = _frames(tmp_path, n=2)
    cfg = Sam2Config(**LOOSE)
    work = tmp_path / "work"
    seg = Sam2Segmenter(models[0], cfg, cache=FrameCache(work))
    props = seg.propose(frames.image(0))
    prop = Sam2Propagator(models[1], frames, cfg, cache=FrameCache(work))
    prop.start([0, 1])
    a, b, _ = _boxes()
    out = prop.propagate({0: {3: a, 8: b}}, 1)
    assert set(out) == {3, 8} and all(m.any() for m in out.values())
    assert len(list((work / "sam2").glob("*.npz"))) == 2

    class Broken(torch.nn.Module):
        config = models[1].config

        def forward(self, *args, **kwargs):
            raise AssertionError("a saved frame must not run the model again")

        get_image_embeddings = forward

    replay = Sam2Segmenter(Broken(), cfg, cache=FrameCache(work)).propose(frames.image(0))
    assert len(replay) == len(props) and all(np.array_equal(x, y) for x, y in zip(replay, props, strict=True))
    rprop = Sam2Propagator(Broken(), frames, cfg, cache=FrameCache(work))
    rprop.session = object()  # started, but never used for a saved frame
    again = rprop.propagate({0: {3: a, 8: b}}, 1)
    assert set(again) == set(out) and all(np.array_equal(again[k], out[k]) for k in out)
    # A changed input is not replayed.
    with pytest.raises((AssertionError, AttributeError)):
        rprop.propagate({0: {3: b}}, 1)


def test_sam2_tracking_through_merge_and_filter_gives_consistent_tracks(ckpt, tmp_path):
    from saaf.tracks.config import TracksConfig
    from saaf.tracks.geometry import camera_order
    from saaf.tracks.loop import merge_and_filter, track_frames
    from saaf.tracks.trackset import TrackSet
    from test_track_offline import make_toy_scene

    scene = make_toy_scene(tmp_path / "toy", views=5, size=(64, 48))
    frames = FrameData(scene)
    cfg = TracksConfig(
        backend="sam2", min_frames=2, min_area=0.0, sam2=Sam2Config(model=str(ckpt), **LOOSE, max_proposals=6)
    )
    backend = Sam2Backend.from_config(cfg.sam2, frames, tmp_path / "work")
    order = camera_order(frames, list(range(5)))
    raw, summary = track_frames(order, frames, backend.segmenter, backend.propagator, cfg, progress=False)
    assert summary["raw_tracks"] >= 1 and all(m.max() >= 1 for m in raw.values())
    maps, post = merge_and_filter(raw, frames, order, cfg)
    # Random masks over one depth-mapped scene overlap in 3-D: the merge runs (it once raised KeyError).
    assert post["tracks"] >= 1 and post["merged"] >= 1
    ids = sorted(set().union(*(set(np.unique(m).tolist()) for m in maps.values())) - {0})
    assert ids == list(range(1, post["tracks"] + 1))  # renumbered 1..T, nothing lost or invented
    ts = TrackSet.from_maps(maps, "sam2")
    for t in ts.tracks:
        assert t.num_frames >= cfg.min_frames
        assert t.areas[t.best_frame] == max(t.areas.values())
        assert all(int((maps[f] == t.id).sum()) == a for f, a in t.areas.items())


def test_checkpoint_checks_name_the_problem(ckpt, tmp_path):
    from transformers import Sam2Config as HFSam2Config
    from transformers import Sam2Model, Sam2VideoConfig

    with pytest.raises(SaafError, match="local folder not found"):
        load_sam2(Sam2Config(model=str(tmp_path / "nothing")))
    # An image-only SAM2 checkpoint would give the video model random memory modules.
    video_cfg = Sam2VideoConfig.from_pretrained(ckpt)
    image_cfg = HFSam2Config(
        vision_config=video_cfg.vision_config.to_dict(),
        prompt_encoder_config=video_cfg.prompt_encoder_config.to_dict(),
        mask_decoder_config=video_cfg.mask_decoder_config.to_dict(),
    )
    Sam2Model(image_cfg).save_pretrained(tmp_path / "image_only")
    with pytest.raises(SaafError, match="image-only SAM2 checkpoint"):
        load_sam2(Sam2Config(model=str(tmp_path / "image_only")))
    from saaf.features.clip import save_random_clip

    with pytest.raises(SaafError, match="CLIP checkpoint: give it as features.clip.model"):
        load_sam2(Sam2Config(model=str(save_random_clip(tmp_path / "clip"))))
    if not torch.cuda.is_available():
        with pytest.raises(SaafError, match="CUDA is not available"):
            load_sam2(Sam2Config(model=str(ckpt), device="cuda"))
    with pytest.raises(SaafError, match="sam2.max-proposals"):
        Sam2Config(max_proposals=0)
    with pytest.raises(SaafError, match="sam2.pred-iou-thresh: must be a finite number"):
        Sam2Config(pred_iou_thresh=float("nan"))
    with pytest.raises(SaafError, match="sam2.min-mask-area: must be >= 0 and <= 1"):
        Sam2Config(min_mask_area=-0.1)
    prov = sam2_provenance(Sam2Config(model=str(ckpt)))
    assert prov["model_type"] == "sam2_video" and len(prov["sha1"]) == 40 and prov["commit"] is None


def test_weights_missing_or_extra_beyond_a_few_are_refused(ckpt, tmp_path):
    """The right model_type is not enough: weights that would leave SAM2 modules random, or that belong
    to something else, are refused; a few (KEY_TOLERANCE: buffers that differ between versions) pass."""
    import shutil

    from safetensors.torch import load_file, save_file

    from saaf.hub import KEY_TOLERANCE

    weights = load_file(ckpt / "model.safetensors")
    memory = sorted(k for k in weights if k.startswith("memory_attention."))
    assert len(memory) > KEY_TOLERANCE

    def variant(name: str, tensors: dict) -> str:
        folder = tmp_path / name
        shutil.copytree(ckpt, folder)
        save_file(tensors, folder / "model.safetensors")
        return str(folder)

    no_memory = variant("no_memory", {k: v for k, v in weights.items() if k not in memory})
    with pytest.raises(SaafError, match=rf"{len(memory)} missing, \d+ unexpected .*would be random"):
        load_sam2(Sam2Config(model=no_memory))
    extra = {f"other_model.layer{i}.weight": torch.zeros(2) for i in range(KEY_TOLERANCE + 1)}
    with pytest.raises(SaafError, match=rf"0 missing, {KEY_TOLERANCE + 1} unexpected"):
        load_sam2(Sam2Config(model=variant("extra", {**weights, **extra})))
    one_short = variant("one_short", {k: v for k, v in weights.items() if k != memory[0]})
    image, video, _ = load_sam2(Sam2Config(model=one_short))  # within the tolerance
    assert video is not None and image is not None
