"""The clip backend on a tiny randomly initialised CLIP saved to a tmp folder (no network, no weights)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from saaf.errors import SaafError
from saaf.features import Crop, get_encoder
from saaf.features.clip import save_random_clip
from saaf.features.crops import square_crop


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    path = save_random_clip(tmp_path_factory.mktemp("clip") / "tiny", seed=0)
    return get_encoder("clip", model=str(path), batch_size=3)


def _crops(n: int, seed: int = 0) -> list[Crop]:
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        img = rng.integers(0, 256, (40, 56, 3), dtype=np.uint8)
        mask = np.zeros((40, 56), bool)
        mask[3 + k : 20 + k, 5 + 2 * k : 30 + 2 * k] = True
        out.append(Crop(img, mask, k))
    return out


def test_shapes_and_normalisation(clip):
    f = clip.encode_images(_crops(5))
    t = clip.encode_texts(["a red apple", "mug", "a much longer description of a blue ceramic mug"])
    assert clip.dim == 16 and f.shape == (5, 16) and t.shape == (3, 16)
    assert f.dtype == np.float32 and t.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(f, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(t, axis=1), 1.0, atol=1e-5)
    assert not clip.simulated and clip.name == "clip"
    assert clip.encode_images([]).shape == (0, 16)


def test_batching_does_not_change_features(clip, tmp_path):
    one = get_encoder("clip", model=clip.model_id, batch_size=1)
    crops = _crops(5)
    np.testing.assert_allclose(one.encode_images(crops), clip.encode_images(crops), atol=1e-5)
    texts = ["a", "red apple", "a much longer description of a mug", "lemon"]
    np.testing.assert_allclose(one.encode_texts(texts), clip.encode_texts(texts), atol=1e-5)
    assert np.abs(clip.encode_texts(["a"]) - clip.encode_texts(["lemon"])).max() > 1e-3


def test_crop_ignores_background_and_follows_the_mask(clip):
    (c,) = _crops(1)
    other = c.image.copy()
    other[~c.mask] = 255 - other[~c.mask]  # change every pixel outside the mask
    a = clip.encode_images([c])
    b = clip.encode_images([Crop(other, c.mask, 0)])
    np.testing.assert_allclose(a, b, atol=1e-6)
    moved = clip.encode_images([Crop(c.image, np.roll(c.mask, 7, axis=1), 0)])
    assert float(np.abs(a - moved).max()) > 1e-3
    px = clip.preprocess([c])
    assert tuple(px.shape) == (1, 3, 32, 32)
    # the processor's input is the LangSplat square crop: resize + normalise only
    sq = square_crop(c.image, c.mask, 32)
    ref = clip.processor(images=[sq], return_tensors="pt")["pixel_values"]
    np.testing.assert_allclose(px.numpy(), ref.numpy(), atol=1e-6)


def test_missing_checkpoint_names_model_and_offline(tmp_path, monkeypatch):
    with pytest.raises(SaafError, match="local folder not found") as e:
        get_encoder("clip", model=str(tmp_path / "nope"))
    assert str(tmp_path / "nope") in str(e.value) and "hub id" not in str(e.value).split(":")[0]
    with pytest.raises(SaafError, match="dtype"):
        get_encoder("clip", model=str(tmp_path), dtype="int8")
    with pytest.raises(SaafError, match="unknown encoder"):
        get_encoder("openclip")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(SaafError, match="not in the local hub cache and HF_HUB_OFFLINE is set"):
        get_encoder("clip", model="saaf-tests/no-such-clip")
    with pytest.raises(SaafError, match="nor a valid hub id"):
        get_encoder("clip", model="no such model!")
    with pytest.raises(SaafError, match="no config.json"):
        get_encoder("clip", model=str(tmp_path))


def test_wrong_or_partial_checkpoints_are_refused(clip, tmp_path):
    import shutil

    from safetensors.torch import load_file, save_file

    from saaf.tracks.sam2 import save_random_sam2

    with pytest.raises(SaafError, match="model_type 'sam2_video'.*give it as tracks.sam2.model"):
        get_encoder("clip", model=str(save_random_sam2(tmp_path / "sam2")))
    # Vision weights only: the text tower would be random.
    part = tmp_path / "partial"
    shutil.copytree(clip.model_id, part)
    weights = load_file(part / "model.safetensors")
    save_file(
        {k: v for k, v in weights.items() if not k.startswith("text_model.")}, part / "model.safetensors"
    )
    with pytest.raises(SaafError, match=r"\d+ missing, 0 unexpected .*its parameters would be random"):
        get_encoder("clip", model=str(part))
    # Weights of something else beside CLIP's, beyond the tolerance; a few differing keys still load.
    from saaf.hub import KEY_TOLERANCE

    extra = {f"other_model.layer{i}.weight": torch.zeros(2) for i in range(KEY_TOLERANCE + 1)}
    save_file({**weights, **extra}, part / "model.safetensors")
    with pytest.raises(SaafError, match=rf"0 missing, {KEY_TOLERANCE + 1} unexpected"):
        get_encoder("clip", model=str(part))
    save_file({**weights, **dict(list(extra.items())[:KEY_TOLERANCE])}, part / "model.safetensors")
    assert get_encoder("clip", model=str(part)).dim == clip.dim
    if not torch.cuda.is_available():
        with pytest.raises(SaafError, match="CUDA is not available"):
            get_encoder("clip", model=clip.model_id, device="cuda")


def test_preprocessor_size_follows_the_model_and_provenance_hashes_the_weights(clip, tmp_path):
    import json
    import shutil

    other = tmp_path / "other_size"
    shutil.copytree(clip.model_id, other)
    pre = json.loads((other / "preprocessor_config.json").read_text())
    pre["crop_size"], pre["size"] = {"height": 48, "width": 48}, {"shortest_edge": 48}
    (other / "preprocessor_config.json").write_text(json.dumps(pre))
    enc = get_encoder("clip", model=str(other))
    assert tuple(enc.preprocess(_crops(1)).shape) == (1, 3, 32, 32)  # the model's size, not the file's
    np.testing.assert_allclose(enc.encode_images(_crops(2)), clip.encode_images(_crops(2)), atol=1e-5)
    a, b = clip.provenance(), enc.provenance()
    assert a["sha1"] == b["sha1"] and len(a["sha1"]) == 40 and a["model_type"] == "clip"  # same weights
    reseeded = save_random_clip(tmp_path / "reseeded", seed=1)
    assert get_encoder("clip", model=str(reseeded)).provenance()["sha1"] != a["sha1"]


def test_bfloat16_runs(clip):
    half = get_encoder("clip", model=clip.model_id, dtype="bfloat16")
    f = half.encode_images(_crops(2))
    assert f.dtype == np.float32 and f.shape == (2, 16)
    ref = clip.encode_images(_crops(2))
    assert float(np.min(np.sum(f * ref, axis=1))) > 0.95


def test_hub_id_resolves_from_the_local_cache_and_records_the_commit(clip, tmp_path, monkeypatch):
    """A hub id already in the Hugging Face cache loads offline; provenance names the snapshot's commit."""
    import shutil

    from huggingface_hub import constants

    commit = "0123456789abcdef0123456789abcdef01234567"
    repo = tmp_path / "hub" / "models--saaf-tests--tiny-clip"
    shutil.copytree(clip.model_id, repo / "snapshots" / commit)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(commit)
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hub"))
    enc = get_encoder("clip", model="saaf-tests/tiny-clip")
    prov = enc.provenance()
    assert prov["commit"] == commit and prov["sha1"] is None and prov["model"] == "saaf-tests/tiny-clip"
    np.testing.assert_allclose(enc.encode_texts(["mug"]), clip.encode_texts(["mug"]), atol=1e-6)
