"""The autoencoder's training loop on a tiny hand-made sample set: device option, weight average, resume."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from saaf.autoencoder.train import AutoencoderConfig, Samples, train_model
from saaf.errors import SaafError

pytestmark = pytest.mark.numeric  # run again under each CPU kernel (Makefile)


def _samples(n_per: int = 12, classes: int = 4, dim: int = 16, seed: int = 0) -> Samples:
    """``classes`` tight clusters of image rows plus one text row per class and one shared text."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(classes, dim)).astype(np.float32) * 3
    img = np.concatenate([c + 0.1 * rng.normal(size=(n_per, dim)) for c in centres]).astype(np.float32)
    cls = np.repeat(np.arange(1, classes + 1), n_per)
    txt = centres + 0.1 * rng.normal(size=centres.shape).astype(np.float32)
    shared_txt = centres[:2].mean(0, keepdims=True)
    feats = np.concatenate([img, txt, shared_txt, shared_txt]).astype(np.float32)
    n_img, n = len(img), len(feats)
    return Samples(
        feats=feats,
        classes=np.concatenate([cls, np.arange(1, classes + 1), [1, 2]]),
        is_text=np.arange(n) >= n_img,
        shared=np.arange(n) >= n - 2,
        texts=[None] * n_img + [f"t{i}" for i in range(classes)] + ["s", "s"],
        frame_idx=np.concatenate([np.zeros(n_img, np.int64), -np.ones(n - n_img, np.int64)]),
        areas=np.concatenate([np.ones(n_img, np.int64), np.zeros(n - n_img, np.int64)]),
    )


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error on a machine without CUDA")
def test_cuda_device_without_cuda_names_the_option():
    with pytest.raises(SaafError, match="--device") as e:
        AutoencoderConfig(device="cuda")
    assert "CUDA is not available" in str(e.value)
    with pytest.raises(SaafError, match="--device"):
        AutoencoderConfig(device="tpu")


def test_training_on_the_cpu_device_returns_a_cpu_model_and_is_deterministic():
    s = _samples()
    cfg = AutoencoderConfig(code_dim=3, epochs=6, batch_size=16, device="cpu")
    m1, h1 = train_model(s, cfg, progress=False)
    m2, h2 = train_model(s, cfg, progress=False)
    assert all(p.device.type == "cpu" for p in m1.parameters())
    assert [e["loss"] for e in h1["epochs"]] == [e["loss"] for e in h2["epochs"]]
    for a, b in zip(m1.state_dict().values(), m2.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_dense_metric_loss_equals_the_library_in_value_and_gradient(seed):
    from saaf.autoencoder.losses import metric_loss

    lmc = metric_loss(neg_margin=0.5)
    g = torch.Generator().manual_seed(seed)
    z = (2 * torch.randn(120, 8, generator=g)).requires_grad_()
    classes = torch.randint(0, 6, (120,), generator=g)
    dense = lmc(z, classes)
    (grad_dense,) = torch.autograd.grad(dense, z)
    lib = lmc.library(z, classes)
    (grad_lib,) = torch.autograd.grad(lib, z)
    assert float(lib.detach()) > 0.1  # both terms have pairs: the comparison is not 0 == 0
    torch.testing.assert_close(dense, lib, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(grad_dense, grad_lib, rtol=1e-4, atol=1e-8)
    # No pair violates a margin: both are exactly zero.
    one = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    assert float(lmc(one, torch.tensor([0, 1]))) == 0.0 == float(lmc.library(one, torch.tensor([0, 1])))


class _Stop(Exception):
    pass


def test_a_run_interrupted_while_averaging_resumes_to_the_same_model(tmp_path, monkeypatch):
    """The checkpoint carries the running weight average: an interrupted run resumed gives the model an
    uninterrupted one gives, bit for bit (8 epochs, the last 2 averaged, a checkpoint after epoch 7)."""
    import saaf.autoencoder.train as train

    s = _samples()
    cfg = AutoencoderConfig(code_dim=3, epochs=8, batch_size=16, checkpoint_every=7)
    whole, h_whole = train_model(s, cfg, progress=False)
    assert h_whole["averaged_epochs"] == [6, 8]

    real = train.write_torch

    def write_then_stop(path, obj):
        real(path, obj)
        assert obj["epoch"] == 7 and obj["average"] is not None
        raise _Stop

    monkeypatch.setattr(train, "write_torch", write_then_stop)
    with pytest.raises(_Stop):
        train_model(s, cfg, work_dir=tmp_path, progress=False)
    monkeypatch.setattr(train, "write_torch", real)
    resumed, h = train_model(s, cfg, work_dir=tmp_path, progress=False)
    assert [e["loss"] for e in h["epochs"]] == [e["loss"] for e in h_whole["epochs"]]
    for a, b in zip(whole.state_dict().values(), resumed.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_the_averaged_model_carries_batchnorm_statistics_of_its_own_weights():
    """The running statistics are re-estimated for the averaged weights (the last epoch's belong to other
    weights): the first BatchNorm's running mean is the mean of what the averaged first layer outputs
    over the samples (three equal batches in sample order)."""
    s = _samples()  # 54 samples: three batches of 18
    model, hist = train_model(s, AutoencoderConfig(code_dim=3, epochs=6, batch_size=18), progress=False)
    assert hist["averaged_epochs"] == [4, 6]
    with torch.no_grad():
        pre = model.encoder[0](torch.from_numpy(s.feats))
    torch.testing.assert_close(model.encoder[1].running_mean, pre.mean(0), rtol=1e-4, atol=1e-4)


def test_the_paper_and_langsplat_keep_their_lowest_loss_epoch():
    """Weight averaging is saaf's choice; the paper and LangSplat keep the lowest-loss epoch (one flag away
    for saaf: --keep lowest-loss), and that model is the one the epoch ended with (a rerun that stops at
    the best epoch gives the same weights)."""
    assert AutoencoderConfig().resolved().keep == "average"
    assert AutoencoderConfig(variant="paper").resolved().keep == "lowest-loss"
    assert AutoencoderConfig(variant="langsplat").resolved().keep == "lowest-loss"
    with pytest.raises(SaafError, match="--keep"):
        AutoencoderConfig(keep="median").resolved()
    s = _samples()
    cfg = AutoencoderConfig(code_dim=3, epochs=8, batch_size=16, keep="lowest-loss")
    model, hist = train_model(s, cfg, progress=False)
    losses = [e["loss"] for e in hist["epochs"]]
    assert hist["best_epoch"] == int(np.argmin(losses)) and "averaged_epochs" not in hist
    upto, _ = train_model(s, replace(cfg, epochs=hist["best_epoch"] + 1), progress=False)
    for a, b in zip(model.state_dict().values(), upto.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
