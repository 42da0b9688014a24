"""The rendering matrix of frozen Gaussians (C++ ``weights``): its product with features is the render."""

from __future__ import annotations

import numpy as np
import torch

from saaf.field.train import render_features, render_rows, view_matrix
from saaf.scene.camera import Camera
from saaf.splat.cpu import render_weights


def _gaussians(n: int = 400, seed: int = 0) -> dict[str, torch.Tensor]:
    """Overlapping Gaussians 2-3 m in front of the camera, enough of them for pixels to stop early."""
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=g) - 0.5) * torch.tensor([1.2, 0.9, 1.0])
    means[:, 2] += 2.5
    return {
        "means": means,
        "quats": torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1),
        "scales": torch.exp(torch.randn(n, 3, generator=g) * 0.3) * 0.06,
        "opacities": torch.rand(n, generator=g) * 0.9 + 0.05,
    }


def _camera(width: int = 45, height: int = 37) -> Camera:
    K = np.array([[40.0, 0, width / 2], [0, 40.0, height / 2], [0, 0, 1]])
    return Camera(K=K, w2c=np.eye(4), width=width, height=height)


def test_matrix_product_is_the_render_and_the_transpose_matches():
    gs, cam = _gaussians(), _camera()
    feats = torch.randn(len(gs["means"]), 5, generator=torch.Generator().manual_seed(1))
    img, alpha = render_features(gs, feats, cam)
    pixels = torch.arange(cam.width * cam.height)
    matrix, transposed = render_weights(
        gs["means"], gs["quats"], gs["scales"], gs["opacities"],
        torch.as_tensor(cam.w2c, dtype=torch.float32), torch.as_tensor(cam.K, dtype=torch.float32),
        cam.width, cam.height, pixels,
    )  # fmt: skip
    torch.testing.assert_close(matrix @ feats, img.reshape(-1, 5), rtol=1e-5, atol=1e-5)
    dense = matrix.to_dense()
    # Every row's weights sum to the pixel's alpha (no background here), and some pixels are saturated.
    torch.testing.assert_close(dense.sum(1), alpha.reshape(-1), rtol=1e-5, atol=1e-5)
    assert float(alpha.max()) > 0.99 and float(alpha.min()) < 0.01
    torch.testing.assert_close(transposed.to_dense(), dense.t())
    for m in (matrix, transposed):  # CSR with columns ascending in each row
        crow, col = m.crow_indices(), m.col_indices()
        for r in range(len(crow) - 1):
            seg = col[crow[r] : crow[r + 1]]
            assert bool((seg[1:] > seg[:-1]).all())


def test_view_matrix_rows_and_gradient_match_the_rasterizer():
    gs, cam = _gaussians(seed=2), _camera(33, 29)
    pixels = np.random.default_rng(0).choice(cam.width * cam.height, 300, replace=False)
    view = view_matrix(gs, cam, pixels)
    g = torch.Generator().manual_seed(3)
    target = torch.randn(len(pixels), 4, generator=g)
    a = torch.randn(len(gs["means"]), 4, generator=g).requires_grad_(True)
    b = a.detach().clone().requires_grad_(True)
    rendered = render_features(gs, a, cam)[0].reshape(-1, 4)[torch.as_tensor(pixels)]
    (rendered - target).abs().mean().backward()
    rows = render_rows(view, b)
    (rows - target).abs().mean().backward()
    torch.testing.assert_close(rows, rendered, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(b.grad, a.grad, rtol=1e-4, atol=1e-7)
    assert float(a.grad.abs().sum()) > 0


def test_views_past_the_memory_budget_render_the_same_rows():
    from saaf.field.train import _predict

    gs, cam = _gaussians(seed=4), _camera(30, 26)
    pixels = np.arange(0, cam.width * cam.height, 3)
    feats = torch.randn(len(gs["means"]), 3, generator=torch.Generator().manual_seed(5))
    view = view_matrix(gs, cam, pixels)
    assert view.nbytes == 16 * view.matrix.values().numel() + 4 * (len(pixels) + len(gs["means"]) + 2)
    fallback = _predict(gs, (cam, torch.as_tensor(pixels)), feats)
    torch.testing.assert_close(_predict(gs, view, feats), fallback, rtol=1e-5, atol=1e-5)
