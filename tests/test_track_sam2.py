"""SAM2 backend on tiny randomly initialised models (no weights can be downloaded here): the automatic
mask path and a two-frame propagation run end to end; quality cannot be tested."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from saaf.errors import SaafError
from saaf.scene.camera import Camera
from saaf.scene.scene import Frame, Scene
from saaf.track.base import FrameData
from saaf.track.sam2 import Sam2Backend, Sam2Propagator, Sam2Segmenter, pixel_values
from saaf.track.tracker import Sam2Config

S, HID = 128, 128  # the video model needs hidden sizes > 64


def _configs():
    from transformers import Sam2Config as HFSam2Config
    from transformers import Sam2VideoConfig

    backbone = dict(
        model_type="sam2_hiera_det_model", hidden_size=12, num_attention_heads=1,
        embed_dim_per_stage=[12, 24, 48, 96], num_attention_heads_per_stage=[1, 1, 1, 1],
        blocks_per_stage=[1, 1, 2, 1], window_size_per_stage=[4, 4, 4, 4], global_attention_blocks=[3],
        image_size=[S, S], patch_kernel_size=[7, 7], patch_stride=[4, 4], patch_padding=[3, 3],
        query_stride=[2, 2], window_positional_embedding_background_size=[2, 2],
    )  # fmt: skip
    vision = dict(
        model_type="sam2_vision_model", backbone_config=backbone, backbone_channel_list=[96, 48, 24, 12],
        backbone_feature_sizes=[[S // 4] * 2, [S // 8] * 2, [S // 16] * 2], fpn_hidden_size=HID,
    )  # fmt: skip
    prompt = dict(hidden_size=HID, image_size=S, patch_size=16, mask_input_channels=8)
    decoder = dict(
        hidden_size=HID, mlp_dim=64, num_hidden_layers=2, num_attention_heads=2, iou_head_hidden_dim=32
    )
    video = Sam2VideoConfig(
        vision_config=vision, prompt_encoder_config=prompt, mask_decoder_config=decoder, image_size=S,
        memory_attention_hidden_size=HID, memory_attention_num_layers=1,
        memory_attention_feed_forward_hidden_size=64, memory_encoder_hidden_size=HID,
        mask_downsampler_embed_dim=HID, memory_fuser_embed_dim=HID, memory_fuser_intermediate_dim=64,
        memory_attention_rope_feat_sizes=[S // 16, S // 16], num_maskmem=3,
    )  # fmt: skip
    image = HFSam2Config(vision_config=vision, prompt_encoder_config=prompt, mask_decoder_config=decoder)
    return image, video


@pytest.fixture(scope="module")
def models():
    from transformers import Sam2Model, Sam2VideoModel

    torch.manual_seed(0)
    image_cfg, video_cfg = _configs()
    return Sam2Model(image_cfg), Sam2VideoModel(video_cfg)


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


def test_pixel_values_shape_and_normalisation():
    x = pixel_values(np.full((30, 40, 3), 0.485, np.float32), 64)
    assert x.shape == (3, 64, 64)
    assert abs(float(x[0].mean())) < 1e-5  # the mean colour maps to 0 in the red channel


def test_automatic_masks_are_disjoint_bool_masks(models, tmp_path):
    frames = _frames(tmp_path)
    seg = Sam2Segmenter(models[0], Sam2Config(points_per_side=4, pred_iou_thresh=-1e9))
    props = seg.propose(frames.image(0))
    assert props, "a random model still yields masks when every score is accepted"
    total = np.zeros((48, 64), int)
    for m in props:
        assert m.dtype == bool and m.shape == (48, 64) and m.any()
        total += m
    assert total.max() == 1
    assert (
        Sam2Segmenter(models[0], Sam2Config(points_per_side=4, pred_iou_thresh=1e9)).propose(frames.image(0))
        == []
    )


def test_two_frame_propagation_end_to_end(models, tmp_path):
    frames = _frames(tmp_path)
    prop = Sam2Propagator(models[1], frames, Sam2Config())
    with pytest.raises(SaafError):
        prop.propagate({0: {1: np.ones((48, 64), bool)}}, 1)
    prop.start([0, 1])
    a = np.zeros((48, 64), bool)
    a[5:25, 5:30] = True
    b = np.zeros((48, 64), bool)
    b[20:45, 35:60] = True
    out = prop.propagate({0: {3: a, 8: b}}, 1)
    assert set(out) <= {3, 8}
    for m in out.values():
        assert m.shape == (48, 64) and m.dtype == bool
    if len(out) == 2:
        assert not np.any(out[3] & out[8])
    assert prop.session.obj_ids == [3, 8]
    assert prop.propagate({}, 1) == {}


def test_tracking_loop_runs_on_sam2(models, tmp_path):
    from saaf.track.tracker import TrackConfig, associate, track_frames

    frames = _frames(tmp_path, n=3)
    cfg = TrackConfig(backend="sam2", sam2=Sam2Config(points_per_side=4, pred_iou_thresh=-1e9))
    backend = Sam2Backend(models[0], models[1], frames, cfg.sam2)
    maps, summary = track_frames(
        [0, 1, 2], frames, backend.segmenter, backend.propagator, cfg, progress=False
    )
    assert sorted(maps) == [0, 1, 2]
    assert all(m.shape == (48, 64) and m.dtype == np.int32 for m in maps.values())
    assert summary["raw_tracks"] >= 1 and maps[0].max() >= 1
    assert associate({}, [], 1, cfg)[0] is None


def test_missing_weights_give_a_clear_error(tmp_path):
    with pytest.raises(SaafError, match="cannot load SAM2 weights"):
        Sam2Backend.from_config(Sam2Config(model=str(tmp_path / "nothing")), _frames(tmp_path))
