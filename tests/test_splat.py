"""The rasterizer: C++ kernel vs the PyTorch reference (images and gradients), conventions, errors,
PLY round trips, densification."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from saaf.errors import MissingDependency, SaafError
from saaf.scene.camera import Camera
from saaf.splat import DefaultStrategy, Gaussians, rasterize
from saaf.splat.ply import read_ply
from saaf.splat.sh import eval_sh, rgb_to_sh0


def random_gaussians(n: int, d: int, seed: int, n_cams: int = 1):
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=g) - 0.5) * torch.tensor([1.6, 1.2, 0.8])
    means[:, 2] += 3.0
    quats = torch.randn(n, 4, generator=g)
    scales = torch.rand(n, 3, generator=g) * 0.12 + 0.02
    opac = torch.rand(n, generator=g) * 0.9 + 0.05
    colors = torch.rand(n_cams, n, d, generator=g)
    return means, quats, scales, opac, colors


def cameras(n_cams: int, width: int, height: int):
    viewmats = torch.eye(4).repeat(n_cams, 1, 1)
    for c in range(1, n_cams):  # small sideways shifts and a yaw
        a = 0.1 * c
        viewmats[c, :3, :3] = torch.tensor(
            [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]]
        )
        viewmats[c, 0, 3] = 0.2 * c
    f = 1.1 * width
    K = torch.tensor([[f, 0, width / 2 + 0.3], [0, f * 1.05, height / 2 - 0.2], [0, 0, 1.0]])
    return viewmats, K.repeat(n_cams, 1, 1)


def render_and_grads(backend, params, viewmats, Ks, width, height, mode="RGB+ED", bg=None):
    leaves = [p.detach().clone().requires_grad_(True) for p in params]
    out, alpha, meta = rasterize(
        *leaves, viewmats, Ks, width, height, backgrounds=bg, render_mode=mode, backend=backend
    )
    g = torch.Generator().manual_seed(123)
    w_out = torch.rand(out.shape, generator=g)
    w_alpha = torch.rand(alpha.shape, generator=g)
    ((out * w_out).sum() + (alpha * w_alpha).sum()).backward()
    return out.detach(), alpha.detach(), [p.grad for p in leaves], meta


@pytest.mark.parametrize("d", [1, 3, 8, 16])
def test_cpu_matches_torch_reference(d):
    width, height, n_cams = 37, 29, 2
    params = random_gaussians(150, d, seed=d, n_cams=n_cams)
    viewmats, Ks = cameras(n_cams, width, height)
    bg = torch.rand(n_cams, d, generator=torch.Generator().manual_seed(5))
    ref = render_and_grads("torch", params, viewmats, Ks, width, height, bg=bg)
    cpu = render_and_grads("cpu", params, viewmats, Ks, width, height, bg=bg)
    assert ref[0].shape == (n_cams, height, width, d + 1)
    assert ref[1].shape == (n_cams, height, width, 1)
    assert float(ref[1].max()) > 0.5, "the test scene should cover much of the image"
    torch.testing.assert_close(cpu[0], ref[0], atol=1e-4, rtol=0)
    torch.testing.assert_close(cpu[1], ref[1], atol=1e-4, rtol=0)
    for name, gc, gr in zip(["means", "quats", "scales", "opacities", "colors"], cpu[2], ref[2], strict=True):
        assert float(gr.abs().max()) > 0, name
        rel = float((gc - gr).norm() / gr.norm())
        assert rel < 1e-3, f"{name}: relative gradient error {rel:.2e}"
        torch.testing.assert_close(gc, gr, rtol=1e-3, atol=1e-3 * float(gr.abs().max()), msg=name)


def test_cpp_projection_matches_the_torch_reference_and_its_gradients():
    """The C++ projection (and its hand-written backward) against torch_ref.project under autograd: Gaussians
    behind the camera, far outside the view (the clamped Jacobian) and too transparent to draw included."""
    from saaf.splat.cpu import project_cpu
    from saaf.splat.torch_ref import Cameras, project

    width, height, n_cams = 41, 31, 3
    means, quats, scales, opac, _ = random_gaussians(400, 1, seed=7)
    means[:10, 2] = -1.0  # behind every camera
    means[10:20, 0] = 12.0  # far to the side: the Jacobian's clamp
    opac[20:30] = 1e-3  # below 1/255: culled
    viewmats, Ks = cameras(n_cams, width, height)
    outs = []
    for fn in (project, project_cpu):
        leaves = [t.clone().requires_grad_(True) for t in (means, quats, scales)]
        radii, m2d, depths, conics = fn(*leaves, opac, Cameras(viewmats, Ks, width, height))
        g = torch.Generator().manual_seed(3)
        loss = sum((t * torch.randn(t.shape, generator=g)).sum() for t in (m2d, depths, 0.01 * conics))
        loss.backward()
        outs.append((radii, m2d.detach(), depths.detach(), conics.detach(), [t.grad for t in leaves]))
    ref, cpp = outs
    assert torch.equal(cpp[0], ref[0])
    visible = (ref[0] > 0).all(-1)
    assert 0 < int(visible.sum()) < visible.numel(), "some pairs are culled, most are not"
    for a, b in zip(cpp[1:4], ref[1:4], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5 * float(b.abs().max()))
    for name, gc, gr in zip(["means", "quats", "scales"], cpp[4], ref[4], strict=True):
        assert float(gr.abs().max()) > 0, name
        rel = float((gc - gr).norm() / gr.norm())
        assert rel < 1e-5, f"{name}: relative gradient error {rel:.2e}"


def test_cpp_projection_refuses_camera_gradients():
    from saaf.splat.cpu import project_cpu
    from saaf.splat.torch_ref import Cameras

    means, quats, scales, opac, _ = random_gaussians(20, 1, seed=1)
    viewmats, Ks = cameras(1, 16, 12)
    with pytest.raises(SaafError, match="camera gradients"):
        project_cpu(means, quats, scales, opac, Cameras(viewmats.requires_grad_(True), Ks, 16, 12))
    # rasterize() then takes the torch projection, which does differentiate the cameras
    out, _, _ = rasterize(means, quats, scales, opac, torch.rand(20, 3), viewmats, Ks, 16, 12, backend="cpu")
    out.sum().backward()
    assert viewmats.grad is not None and float(viewmats.grad.abs().sum()) > 0


def test_shared_colors_and_modes_agree():
    width, height = 33, 21
    means, quats, scales, opac, colors = random_gaussians(80, 3, seed=1)
    viewmats, Ks = cameras(1, width, height)
    args = (means, quats, scales, opac, colors[0], viewmats, Ks, width, height)
    rgb, alpha, _ = rasterize(*args, render_mode="RGB")
    acc_d, _, _ = rasterize(*args, render_mode="D")
    exp_d, _, _ = rasterize(*args, render_mode="ED")
    both, _, _ = rasterize(*args, render_mode="RGB+ED")
    torch.testing.assert_close(both[..., :3], rgb)
    torch.testing.assert_close(both[..., 3:], exp_d)
    torch.testing.assert_close(exp_d * alpha.clamp(min=1e-10), acc_d, atol=1e-5, rtol=1e-5)
    hit = alpha[..., 0] > 0.5
    # Expected depth lies within the Gaussians' depth range where the image is covered.
    assert float(exp_d[..., 0][hit].min()) > 2.5 and float(exp_d[..., 0][hit].max()) < 3.5


def test_single_gaussian_follows_gsplat_conventions():
    """One isotropic Gaussian on a pixel centre: alpha = opacity there; 2D variance gets +0.3."""
    f, width, height = 50.0, 16, 16
    s = 0.02  # world std -> 1 px at z = 1 with f = 50
    means = torch.tensor([[0.0, 0.0, 1.0]])
    quats = torch.tensor([[1.0, 0.0, 0.0, 0.0]])
    scales = torch.full((1, 3), s)
    opac = torch.tensor([0.5])
    colors = torch.tensor([[1.0, 0.0, 0.0]])
    viewmats = torch.eye(4)[None]
    Ks = torch.tensor([[[f, 0, 8.5], [0, f, 8.5], [0, 0, 1]]])  # principal point on pixel (8, 8)'s centre
    for backend in ("torch", "cpu"):
        out, alpha, meta = rasterize(
            means, quats, scales, opac, colors, viewmats, Ks, width, height,
            backgrounds=torch.tensor([[0.0, 0.0, 1.0]]), backend=backend,
        )  # fmt: skip
        var = (s * f) ** 2 + 0.3
        assert float(alpha[0, 8, 8, 0]) == pytest.approx(0.5, abs=1e-6)
        assert float(alpha[0, 8, 9, 0]) == pytest.approx(0.5 * math.exp(-0.5 / var), abs=1e-6)
        assert out[0, 8, 8].tolist() == pytest.approx([0.5, 0.0, 0.5], abs=1e-6)
        # opacity-aware extent: min(3.33, sqrt(2 ln(255 o))) sigma, rounded up, per axis
        extend = min(3.33, math.sqrt(2 * math.log(0.5 * 255)))
        assert meta["radii"][0, 0].tolist() == [math.ceil(extend * math.sqrt(var))] * 2
        assert meta["means2d"].shape == (1, 1, 2) and meta["radii"].dtype == torch.int32
        assert meta["means2d"][0, 0].tolist() == pytest.approx([8.5, 8.5])


def test_transmittance_stop_and_alpha_clamp():
    """Opaque layers: alpha clamps at 0.999 and a pixel stops once T would drop to 1e-4 or below."""
    n = 4
    means = torch.tensor([[0.0, 0.0, 1.0 + 0.1 * i] for i in range(n)])
    quats = torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1)
    scales = torch.full((n, 3), 1.0)  # huge: alpha ~ opacity everywhere in the 8x8 image
    opac = torch.tensor([0.99999] * n)
    colors = torch.eye(4)[:, :n].T.contiguous()  # Gaussian i has channel i
    viewmats = torch.eye(4)[None]
    Ks = torch.tensor([[[10.0, 0, 4.5], [0, 10.0, 4.5], [0, 0, 1]]])  # on pixel (4, 4)'s centre
    for backend in ("torch", "cpu"):
        out, alpha, _ = rasterize(means, quats, scales, opac, colors, viewmats, Ks, 8, 8, backend=backend)
        a = 0.999  # clamped
        # front: a, second: a (1 - a) -> T = 1e-6 <= 1e-4, so the second is excluded (gsplat: exclusive)
        assert out[0, 4, 4, 0].item() == pytest.approx(a, rel=1e-4)
        assert out[0, 4, 4, 1:].abs().max().item() == 0.0
        assert alpha[0, 4, 4, 0].item() == pytest.approx(a, rel=1e-4)


def test_absgrad_and_means2d_grad_for_densification():
    width, height = 32, 24
    params = random_gaussians(60, 3, seed=3)
    viewmats, Ks = cameras(1, width, height)
    leaves = [p.clone().requires_grad_(True) for p in params]
    out, _, meta = rasterize(*leaves[:4], leaves[4][0], viewmats, Ks, width, height, absgrad=True)
    meta["means2d"].retain_grad()
    out.sum().backward()
    g, ga = meta["means2d"].grad, meta["means2d"].absgrad
    assert g.shape == ga.shape == (1, 60, 2)
    assert bool((ga >= g.abs() - 1e-6).all()) and float(ga.sum()) > float(g.abs().sum())
    culled = (meta["radii"] == 0).all(-1)
    assert float(g[culled].abs().sum()) == 0.0


@pytest.mark.parametrize(
    "change, where",
    [
        ({"means": "nan"}, "means"),
        ({"opacities": "inf"}, "opacities"),
        ({"width": 0}, "width/height"),
        ({"colors_shape": (5, 3)}, "colors"),
        ({"render_mode": "RGBD"}, "render_mode"),
        ({"backend": "vulkan"}, "backend"),
        ({"packed": True}, "packed"),
    ],
)
def test_bad_inputs_raise_saaf_error(change, where):
    width, height = 16, 12
    means, quats, scales, opac, colors = random_gaussians(10, 3, seed=0)
    colors = colors[0]
    viewmats, Ks = cameras(1, width, height)
    kw = {"render_mode": "RGB", "backend": "auto", "packed": False}
    if change.get("means") == "nan":
        means = means.clone()
        means[3, 1] = float("nan")
    if change.get("opacities") == "inf":
        opac = opac.clone()
        opac[0] = float("inf")
    if "width" in change:
        width = change["width"]
    if "colors_shape" in change:
        colors = torch.rand(change["colors_shape"])
    for k in ("render_mode", "backend", "packed"):
        if k in change:
            kw[k] = change[k]
    with pytest.raises(SaafError) as e:
        rasterize(means, quats, scales, opac, colors, viewmats, Ks, width, height, **kw)
    assert e.value.where == where


def test_gsplat_backend_without_gsplat_names_the_extra():
    try:
        import gsplat  # noqa: F401
    except ImportError:
        params = random_gaussians(5, 3, seed=0)
        viewmats, Ks = cameras(1, 8, 8)
        with pytest.raises(MissingDependency, match=r"saaf\[cuda\]"):
            rasterize(*params[:4], params[4][0], viewmats, Ks, 8, 8, backend="gsplat")
    else:
        pytest.skip("gsplat is installed; the CUDA parity test covers it")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA and gsplat")
def test_gsplat_parity_on_cuda():
    pytest.importorskip("gsplat")
    width, height = 37, 29
    params = random_gaussians(200, 8, seed=7, n_cams=2)
    viewmats, Ks = cameras(2, width, height)
    ref = render_and_grads("cpu", params, viewmats, Ks, width, height)
    cuda = render_and_grads("gsplat", [p.cuda() for p in params], viewmats.cuda(), Ks.cuda(), width, height)
    torch.testing.assert_close(cuda[0].cpu(), ref[0], atol=1e-3, rtol=1e-3)
    torch.testing.assert_close(cuda[1].cpu(), ref[1], atol=1e-3, rtol=1e-3)
    for gc, gr in zip(cuda[2], ref[2], strict=True):
        assert float((gc.cpu() - gr).norm() / gr.norm()) < 1e-2


def test_sh_degree_zero_is_the_dc_colour_and_view_dependence_follows_degree_one():
    rgb = torch.tensor([[0.2, 0.5, 0.9]])
    sh = torch.zeros(1, 4, 3)
    sh[:, 0] = rgb_to_sh0(rgb)
    dirs = torch.tensor([[0.0, 0.0, 1.0]])
    assert eval_sh(0, sh, dirs)[0].tolist() == pytest.approx(rgb[0].tolist(), abs=1e-6)
    sh[0, 2] = torch.tensor([0.1, 0.0, 0.0])  # the z basis
    assert eval_sh(1, sh, dirs)[0, 0].item() == pytest.approx(0.2 + 0.4886025 * 0.1, abs=1e-6)
    assert eval_sh(1, sh, -dirs)[0, 0].item() == pytest.approx(0.2 - 0.4886025 * 0.1, abs=1e-6)


def make_gaussians(n: int = 50, sh_degree: int = 1, seed: int = 0) -> Gaussians:
    means, quats, scales, opac, colors = random_gaussians(n, 3, seed)
    K = (sh_degree + 1) ** 2 - 1
    return Gaussians(
        means=means, quats=quats, scales=torch.log(scales), opacities=torch.logit(opac),
        sh0=rgb_to_sh0(colors[0])[:, None], shN=torch.randn(n, K, 3) * 0.05, sh_degree=sh_degree,
        step=7, background=(1.0, 1.0, 1.0),
    )  # fmt: skip


def test_gaussians_checkpoint_and_ply_round_trip(tmp_path):
    g = make_gaussians()
    g.save(tmp_path)
    back = Gaussians.load(tmp_path)
    assert back.step == 7 and back.sh_degree == 1 and back.background == (1.0, 1.0, 1.0)
    for k in ("means", "quats", "scales", "opacities", "sh0", "shN"):
        torch.testing.assert_close(getattr(back, k), getattr(g, k))
    raw = read_ply(tmp_path / "gaussians.ply")
    assert raw["sh_degree"] == 1
    from plyfile import PlyData

    names = [p.name for p in PlyData.read(str(tmp_path / "gaussians.ply"))["vertex"].properties]
    assert names[:9] == ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    assert names[9:54] == [f"f_rest_{i}" for i in range(45)]  # always 45, as the reference loader asserts
    assert names[54:] == ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    # f_rest is channel-major (3DGS): f_rest_0..2 are red's three degree-1 coefficients
    np.testing.assert_allclose(raw["shN"], g.shN.numpy(), rtol=1e-6)
    ply = Gaussians.load(tmp_path / "gaussians.ply")
    torch.testing.assert_close(ply.shN, g.shN)
    torch.testing.assert_close(ply.opacities, g.opacities)


def test_gaussians_render_and_activation():
    g = make_gaussians(sh_degree=0)
    cam = Camera(K=np.array([[40.0, 0, 20], [0, 40.0, 15], [0, 0, 1]]), w2c=np.eye(4), width=40, height=30)
    out = g.render(cam)
    assert (
        out["rgb"].shape == (30, 40, 3) and out["depth"].shape == (30, 40) and out["alpha"].shape == (30, 40)
    )
    empty = out["alpha"] < 1e-4
    if bool(empty.any()):  # background (white) where nothing is hit, depth 0 there
        assert float(out["rgb"][empty].min()) > 0.99 and float(out["depth"][empty].abs().max()) == 0.0
    feats = torch.rand(len(g), 5)
    f = g.render(cam, colors=feats)
    assert f["rgb"].shape == (30, 40, 5)
    a = g.activated()
    assert torch.allclose(a["quats"].norm(dim=-1), torch.ones(len(g)))
    assert bool((a["opacities"] > 0).all() and (a["opacities"] < 1).all())


def test_corrupt_checkpoint_and_ply_errors(tmp_path):
    g = make_gaussians()
    g.means[0, 0] = float("nan")
    g.save(tmp_path)
    with pytest.raises(SaafError, match="NaN"):
        Gaussians.load(tmp_path)
    (tmp_path / "bad.ply").write_bytes(
        b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n"
    )
    with pytest.raises(SaafError, match="missing"):
        Gaussians.load(tmp_path / "bad.ply")
    with pytest.raises(SaafError, match="not found"):
        Gaussians.load(tmp_path / "nothing")


def strategy_inputs(n: int, scale: float):
    """N Gaussians of one size with Adam optimizers; a one-camera ``info`` whose means2d has a gradient."""
    params = {
        "means": torch.nn.Parameter(torch.randn(n, 3)),
        "quats": torch.nn.Parameter(torch.randn(n, 4)),
        "scales": torch.nn.Parameter(torch.log(torch.full((n, 3), scale))),
        "opacities": torch.nn.Parameter(torch.zeros(n)),
    }
    opts = {k: torch.optim.Adam([p], lr=1e-3) for k, p in params.items()}
    m2d = torch.randn(1, n, 2, requires_grad=True)
    info = {"means2d": m2d * 1.0, "radii": torch.ones(1, n, 2, dtype=torch.int32), "width": 10, "height": 10,
            "n_cameras": 1, "gaussian_ids": None}  # fmt: skip
    return params, opts, info


def test_strategy_grows_and_prunes_with_optimizer_state():
    torch.manual_seed(0)
    n = 40
    params, opts, info = strategy_inputs(n, 0.005)
    params["scales"].data[:10] = math.log(0.5)  # large ones split
    params["opacities"].data[-5:] = -10.0  # transparent ones pruned
    strat = DefaultStrategy(refine_start_iter=0, refine_every=1, grow_grad2d=0.0, max_gaussians=0)
    strat.check_sanity(params, opts)
    state = strat.initialize_state(scene_scale=1.0)
    strat.step_pre_backward(params, opts, state, 1, info)
    (info["means2d"] ** 2).sum().backward()
    for p in params.values():
        p.grad = torch.zeros_like(p)
    for o in opts.values():
        o.step()
    done = strat.step_post_backward(params, opts, state, 1, info)
    # the 30 small ones duplicate (the 5 transparent ones among them), the 10 large ones split in two,
    # then the 5 transparent ones and their 5 copies are pruned
    assert done == {"duplicated": 30, "split": 10, "pruned": 10}
    assert len(params["means"]) == 40 + 30 + 10 - 10
    assert float(torch.sigmoid(params["opacities"].detach()).min()) > 0.4
    for k, p in params.items():
        assert opts[k].param_groups[0]["params"][0] is p
        assert opts[k].state[p]["exp_avg"].shape == p.shape
    assert state["grad2d"].shape == (len(params["means"]),)


def test_strategy_respects_max_gaussians():
    params, opts, info = strategy_inputs(20, 0.001)
    strat = DefaultStrategy(refine_start_iter=0, refine_every=1, grow_grad2d=0.0, max_gaussians=25)
    state = strat.initialize_state()
    strat.step_pre_backward(params, opts, state, 1, info)
    info["means2d"].sum().backward()
    done = strat.step_post_backward(params, opts, state, 1, info)
    assert done["duplicated"] == 5 and len(params["means"]) == 25
