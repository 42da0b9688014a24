"""Field-stage parts on hand-made inputs: target codes per mode, id-map resampling, config validation."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from saaf.errors import SaafError
from saaf.field import FieldConfig
from saaf.field.train import pixel_grids, resample_ids, track_codes


class _Identity:
    def encode(self, feats):
        return np.asarray(feats, np.float32)


def _feats():
    # Track 1 seen in frames 1, 2, 3 (best 2); track 2 in frames 1, 3 (best 3); frame 3 of track 1 has no row.
    rows = [(1, 1), (1, 2), (2, 1), (2, 3)]
    feats = np.arange(len(rows) * 4, dtype=np.float32).reshape(len(rows), 4)
    return {
        "feats": feats,
        "track_ids": np.array([r[0] for r in rows], np.int32),
        "frame_idx": np.array([r[1] for r in rows], np.int32),
    }, feats


TRACKS = [
    SimpleNamespace(id=1, areas={1: 10, 2: 30, 3: 5}, best_frame=2),
    SimpleNamespace(id=2, areas={1: 7, 3: 20}, best_frame=3),
]


def test_best_frame_targets_are_one_code_per_track():
    image, feats = _feats()
    codes = track_codes(image, TRACKS, _Identity(), "best-frame")
    for f in (1, 2, 3):
        np.testing.assert_array_equal(codes[(1, f)], feats[1])
    for f in (1, 3):
        np.testing.assert_array_equal(codes[(2, f)], feats[3])
    assert set(codes) == {(1, 1), (1, 2), (1, 3), (2, 1), (2, 3)}


def test_per_frame_targets_use_each_frame_and_fall_back_to_best():
    image, feats = _feats()
    codes = track_codes(image, TRACKS, _Identity(), "per-frame")
    np.testing.assert_array_equal(codes[(1, 1)], feats[0])
    np.testing.assert_array_equal(codes[(1, 2)], feats[1])
    np.testing.assert_array_equal(codes[(1, 3)], feats[1])  # no own row: the best frame's
    np.testing.assert_array_equal(codes[(2, 1)], feats[2])


def test_missing_best_frame_feature_is_an_error():
    image, _ = _feats()
    bad = [SimpleNamespace(id=3, areas={1: 4}, best_frame=1)]
    with pytest.raises(SaafError, match="track 3"):
        track_codes(image, bad, _Identity(), "best-frame")


def test_resample_ids_nearest_at_pixel_centres():
    ids = np.arange(16).reshape(4, 4)
    half = resample_ids(ids, 2, 2)
    np.testing.assert_array_equal(half, [[5, 7], [13, 15]])
    assert resample_ids(ids, 4, 4) is ids
    up = resample_ids(ids, 8, 8)
    assert up.shape == (8, 8) and up[0, 0] == 0 and up[7, 7] == 15 and up[2, 5] == ids[1, 2]


def test_pixel_grids_cover_every_pixel_once_in_interleaved_grids():
    width = 6
    pixels = np.array([0, 1, 2, 7, 8, 13, 14, 20, 35])  # flat y * width + x
    grids = pixel_grids(pixels, width, 2)
    assert sorted(np.concatenate(grids).tolist()) == list(range(len(pixels)))
    for g in grids:  # one (y % 2, x % 2) per grid
        xy = {((p // width) % 2, (p % width) % 2) for p in pixels[g]}
        assert len(xy) == 1
    assert len(pixel_grids(pixels, width, 1)) == 1
    assert len(pixel_grids(np.array([0, 2, 12]), width, 2)) == 1  # only grid (0, 0) holds pixels


@pytest.mark.parametrize(
    "kw",
    [
        {"targets": "mean"},
        {"loss": "l2"},
        {"steps": 0},
        {"lr": 0},
        {"scale": 2.0},
        {"interleave": 0},
        {"out_name": "../x"},
    ],
)
def test_config_validation(kw):
    with pytest.raises(SaafError):
        FieldConfig(**kw).validate()
    FieldConfig().validate()


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error on a machine without CUDA")
def test_cuda_device_without_cuda_names_the_option():
    with pytest.raises(SaafError, match="--device") as e:
        FieldConfig(device="cuda")
    assert "CUDA is not available" in str(e.value)
    with pytest.raises(SaafError, match="--device"):
        FieldConfig(device="gpu0")
    assert FieldConfig(device="cpu").device == "cpu"
