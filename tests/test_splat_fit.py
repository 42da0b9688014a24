"""The splat stage on a tiny scene rendered from known Gaussians: it fits, resumes, exports, and fails
clearly on bad scenes."""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from saaf.errors import SaafError
from saaf.io import write_png
from saaf.pipeline import Run
from saaf.scene.camera import Camera, look_at_gl
from saaf.scene.load import SceneSpec
from saaf.scene.scene import Scene
from saaf.splat import Gaussians, SplatConfig, rasterize, run_splat
from saaf.splat.fit import fit_scene, ssim
from saaf.splat.strategy import DefaultStrategy

W, H, VIEWS = 48, 36, 9


def orbit_c2w_gl(angle: float, radius: float = 2.0, height: float = 0.8) -> np.ndarray:
    """Camera-to-world (OpenGL axes) on a circle, looking at the origin."""
    return look_at_gl(np.array([radius * math.cos(angle), radius * math.sin(angle), height]))


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory):
    """A folder scene (transforms.json, images, millimetre depth) rendered from 300 coloured Gaussians."""
    root = tmp_path_factory.mktemp("tiny_scene")
    g = torch.Generator().manual_seed(0)
    n = 300
    means = (torch.rand(n, 3, generator=g) - 0.5) * 0.8
    quats = torch.randn(n, 4, generator=g)
    scales = torch.rand(n, 3, generator=g) * 0.05 + 0.03
    opac = torch.rand(n, generator=g) * 0.5 + 0.5
    colors = torch.rand(n, 3, generator=g)
    f = 50.0
    K = Camera.intrinsics(f, f, W / 2, H / 2)
    frames = []
    (root / "images").mkdir()
    (root / "depth").mkdir()
    for i in range(VIEWS):
        c2w = orbit_c2w_gl(2 * math.pi * i / VIEWS)
        cam = Camera.from_c2w_gl(c2w, K, W, H)
        out, alpha, _ = rasterize(
            means, quats, scales, opac, colors, torch.tensor(cam.w2c, dtype=torch.float32)[None],
            torch.tensor(K, dtype=torch.float32)[None], W, H, backgrounds=torch.ones(1, 3),
            render_mode="RGB+ED", backend="cpu",
        )  # fmt: skip
        rgb = (out[0, ..., :3].clamp(0, 1).numpy() * 255).round().astype(np.uint8)
        depth = torch.where(alpha[0, ..., 0] > 0.5, out[0, ..., 3], torch.zeros(H, W))
        write_png(root / "images" / f"frame_{i:03d}.png", rgb)
        write_png(root / "depth" / f"frame_{i:03d}.png", (depth.numpy() * 1000).round().astype(np.uint16))
        frames.append({"file_path": f"images/frame_{i:03d}.png", "transform_matrix": c2w.tolist()})
    meta = {"fl_x": f, "fl_y": f, "cx": W / 2, "cy": H / 2, "w": W, "h": H, "camera_model": "PINHOLE",
            "depth_unit_scale_factor": 0.001, "frames": frames}  # fmt: skip
    (root / "transforms.json").write_text(json.dumps(meta))
    return root


def spec(root: Path, **kw) -> SceneSpec:
    """The tiny scene at full size with every 4th view held out."""
    return SceneSpec(root, **{"test_every": 4, "downscale": 1, **kw})


def small_cfg(refine_start: int = 40, refine_every: int = 40, **kw) -> SplatConfig:
    strategy = DefaultStrategy(
        refine_start_iter=refine_start, refine_stop_iter=0, refine_every=refine_every, max_gaussians=2000
    )
    return SplatConfig(
        **{"steps": 150, "init_points": 600, "checkpoint_every": 0, "strategy": strategy, **kw}
    )


def test_fit_reaches_good_held_out_psnr_from_depth(tiny_scene):
    scene = spec(tiny_scene).load()
    g, m = fit_scene(scene, small_cfg())
    assert m["init"] == "depth"
    assert m["test_views"] == [0, 4, 8] and 0 not in m["train_views"]
    assert m["train_psnr"] > 24.0, m
    assert m["test_psnr"] > 20.0, m
    assert m["n_gaussians"] > 600  # densification grew the set
    assert len(g) == m["n_gaussians"] and g.background == (1.0, 1.0, 1.0)


@pytest.mark.parametrize("rule", ["box", "rays"])
def test_random_init_also_learns(tiny_scene, rule):
    scene = spec(tiny_scene).load()
    for f in scene.frames:
        f.depth_path = None
    _, m = fit_scene(scene, small_cfg(steps=60, refine_start=1000, random_init=rule))
    assert m["init"] == f"random-{rule}"
    # a white image against these renders scores ~10 dB; even 60 steps from random points beat it
    assert m["train_psnr"] > 13.0, m


def test_box_init_is_uniform_in_the_box_the_cameras_look_at(tiny_scene):
    """Without points or depth the default (3DGS) starts from uniform points in a cube around the point the
    orbit looks at (the origin here), about as wide as a camera sees there; an explicit box wins."""
    from saaf.splat.fit import camera_box, initial_points

    scene = spec(tiny_scene).load()
    for f in scene.frames:
        f.depth_path = None
    train, _ = scene.split()
    cams = [scene.frames[i].camera for i in train]
    box = camera_box(cams)
    centre, half = (box[:3] + box[3:]) / 2, (box[3:] - box[:3]) / 2
    np.testing.assert_allclose(centre, 0.0, atol=1e-6)  # every optical axis passes through the origin
    dist = np.linalg.norm(cams[0].center)  # all cameras are this far from it
    np.testing.assert_allclose(half, dist * min(W / 2 / cams[0].fx, H / 2 / cams[0].fy), rtol=1e-6)
    cfg = SplatConfig(init_points=4000)
    xyz, rgb, source = initial_points(scene, train, cfg)
    assert source == "random-box" and xyz.shape == (4000, 3) and rgb.shape == (4000, 3)
    assert (xyz >= box[:3]).all() and (xyz <= box[3:]).all()
    # uniform: each half of the box along each axis holds about half the points
    assert np.abs((xyz > centre).mean(0) - 0.5).max() < 0.03
    assert np.abs(xyz - centre).max(0).min() > 0.95 * half.min()  # it fills the box, not a corner of it
    xyz, _, _ = initial_points(scene, train, SplatConfig(init_points=500, init_box=(0, 0, 0, 1, 2, 3)))
    assert (xyz >= 0).all() and (xyz <= [1, 2, 3]).all() and xyz[:, 2].max() > 2.5
    with pytest.raises(SaafError, match="init-box"):
        SplatConfig(init_box=(0, 0, 0, 1, -1, 1))
    with pytest.raises(SaafError, match="random-init"):
        SplatConfig(random_init="sphere")


def test_run_splat_writes_artifacts_and_skips_when_unchanged(tiny_scene, tmp_path):
    run = Run.create(tmp_path / "run", spec(tiny_scene))
    cfg = small_cfg(steps=30, refine_start=1000)
    res = run_splat(run, cfg)
    assert not res.skipped
    d = run.stage_dir("splat")
    for name in ("gaussians.ply", "checkpoint.pt", "metrics.json"):
        assert (d / name).is_file(), name
    metrics = json.loads((d / "metrics.json").read_text())
    assert metrics["steps"] == 30 and metrics["test_psnr"] is not None
    ck = torch.load(d / "checkpoint.pt", weights_only=True)
    assert {"means", "quats", "scales", "opacities", "sh0", "shN", "sh_degree", "step"} <= set(ck)
    assert ck["sh0"].shape == (len(ck["means"]), 1, 3)
    from_ply = Gaussians.load(d / "gaussians.ply")
    torch.testing.assert_close(from_ply.means, ck["means"])
    assert run_splat(run, cfg).skipped


def test_resume_after_a_crash_matches_an_uninterrupted_fit(tiny_scene, tmp_path, monkeypatch):
    scene = spec(tiny_scene).load()
    cfg = small_cfg(steps=40, refine_start=5, refine_every=10, checkpoint_every=20)
    straight, _ = fit_scene(scene, cfg)

    from saaf.splat import strategy

    original = strategy.DefaultStrategy.step_post_backward

    def crash_at_30(self, params, optimizers, state, step, info, packed=False):
        if step == 30:
            raise KeyboardInterrupt
        return original(self, params, optimizers, state, step, info, packed)

    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.setattr(strategy.DefaultStrategy, "step_post_backward", crash_at_30)
    with pytest.raises(KeyboardInterrupt):
        fit_scene(scene, cfg, work_dir=work)
    monkeypatch.setattr(strategy.DefaultStrategy, "step_post_backward", original)
    assert (work / "train.pt").is_file()
    resumed, m = fit_scene(scene, cfg, work_dir=work)
    assert m["resumed_from"] == 20
    assert len(resumed) == len(straight)
    torch.testing.assert_close(resumed.means, straight.means, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(resumed.sh0, straight.sh0, atol=1e-5, rtol=1e-5)


_FIT_IN_A_FRESH_PROCESS = """
import pickle, sys, torch
from saaf.scene.load import SceneSpec
from saaf.splat.fit import fit_scene
torch.set_num_threads(int(sys.argv[3]))
with open(sys.argv[2], "rb") as f:
    cfg = pickle.load(f)
g, _ = fit_scene(SceneSpec(sys.argv[1], test_every=4, downscale=1).load(), cfg)
torch.save({k: getattr(g, k) for k in ("means", "quats", "scales", "opacities", "sh0")}, sys.argv[4])
"""


def test_fits_are_bit_identical_run_to_run_and_at_any_thread_count(tiny_scene, tmp_path):
    """Same seed, same Gaussians to the bit: twice in this process at one thread, once in a fresh process
    (another heap layout and hash seed) at two threads. The compositor's backward sums each Gaussian's
    tiles in one order whatever the thread count (per-thread sums made 1 and 2 threads differ)."""
    import pickle
    import subprocess
    import sys

    scene = spec(tiny_scene).load()
    cfg = small_cfg(steps=60, refine_start=10, refine_every=20)  # densification (and its split noise) too
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        first, m = fit_scene(scene, cfg)
        second, _ = fit_scene(scene, cfg)
    finally:
        torch.set_num_threads(threads)
    assert m["n_gaussians"] > 600  # it grew: the split's random samples are part of what must repeat
    (tmp_path / "cfg.pkl").write_bytes(pickle.dumps(cfg))
    out = tmp_path / "fresh.pt"
    args = [str(tiny_scene), str(tmp_path / "cfg.pkl"), "2", str(out)]
    env = {**os.environ, "PYTHONHASHSEED": "123", "OMP_NUM_THREADS": "2"}
    subprocess.run(
        [sys.executable, "-c", _FIT_IN_A_FRESH_PROCESS, *args], check=True, env=env, capture_output=True
    )
    fresh = torch.load(out, weights_only=True)
    for k in ("means", "quats", "scales", "opacities", "sh0"):
        assert torch.equal(getattr(first, k), getattr(second, k)), k
        assert torch.equal(getattr(first, k), fresh[k]), k


def test_cli_splat_command(tiny_scene, tmp_path):
    from saaf.app.cli import app

    out = tmp_path / "cli_run"
    args = [
        "splat",
        str(tiny_scene),
        "--out",
        str(out),
        "--steps",
        "20",
        "--downscale",
        "2",
        "--test-every",
        "4",
    ]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "held-out PSNR" in res.output
    m = json.loads((out / "splat" / "metrics.json").read_text())
    assert m["resolution"] == [W // 2, H // 2]
    res2 = CliRunner().invoke(app, args)
    assert "skipped" in res2.output


def test_bad_scenes_and_configs_raise_saaf_error(tiny_scene, tmp_path):
    scene = spec(tiny_scene).load()
    empty = Scene(root=tmp_path, frames=[], source_format="transforms")
    with pytest.raises(SaafError, match="no frames"):
        fit_scene(empty, small_cfg())
    with pytest.raises(SaafError, match="no pixels"):
        fit_scene(spec(tiny_scene, downscale=100).load(), small_cfg())
    with pytest.raises(SaafError, match="--steps"):
        run_splat(Run.create(tmp_path / "r", spec(tiny_scene)), small_cfg(steps=-1))
    zero = Scene(root=tmp_path, frames=list(scene.frames), source_format="transforms")
    f0 = zero.frames[1]
    zero.frames[1] = type(f0)(
        index=f0.index, name=f0.name, image_path=f0.image_path,
        camera=Camera(K=f0.camera.K, w2c=f0.camera.w2c, width=0, height=0),
    )  # fmt: skip
    with pytest.raises(SaafError, match="zero-size"):
        fit_scene(zero, small_cfg())
    with pytest.raises(SaafError, match="learning rate"):
        run_splat(Run.create(tmp_path / "r", spec(tiny_scene)), small_cfg(lr_means=float("nan")))
    # a checkpoint whose parameters went non-finite: resuming names the bad parameter
    work = tmp_path / "work"
    work.mkdir()
    fit_scene(scene, small_cfg(steps=5, checkpoint_every=5), work_dir=work)
    ck = torch.load(work / "train.pt", weights_only=True)
    ck["params"]["means"][0, 0] = float("nan")
    torch.save(ck, work / "train.pt")
    with pytest.raises(SaafError, match="NaN or infinite"):
        fit_scene(scene, small_cfg(steps=10, checkpoint_every=5), work_dir=work)


def test_ssim_is_one_for_equal_images_and_drops_with_noise():
    g = torch.Generator().manual_seed(0)
    a = torch.rand(1, 3, 24, 24, generator=g)
    assert float(ssim(a, a)) == pytest.approx(1.0, abs=1e-5)
    noisy = (a + 0.2 * torch.randn(a.shape, generator=g)).clamp(0, 1)
    assert float(ssim(a, noisy)) < 0.9


def test_ssim_matches_a_direct_2d_window():
    """The separable filter equals the 11x11 Gaussian window applied directly (zero padding, as 3DGS)."""
    import torch.nn.functional as F

    from saaf.splat.fit import gaussian_window

    g = torch.Generator().manual_seed(1)
    a, b = torch.rand(1, 3, 20, 17, generator=g), torch.rand(1, 3, 20, 17, generator=g)
    w1 = gaussian_window()
    w = (w1[:, None] * w1[None, :])[None, None].expand(3, 1, 11, 11)
    conv = lambda x: F.conv2d(x, w, padding=5, groups=3)  # noqa: E731
    mu_a, mu_b = conv(a), conv(b)
    s_aa, s_bb, s_ab = conv(a * a) - mu_a**2, conv(b * b) - mu_b**2, conv(a * b) - mu_a * mu_b
    c1, c2 = 0.01**2, 0.03**2
    direct = (
        ((2 * mu_a * mu_b + c1) * (2 * s_ab + c2)) / ((mu_a**2 + mu_b**2 + c1) * (s_aa + s_bb + c2))
    ).mean()
    assert float(ssim(a, b)) == pytest.approx(float(direct), abs=1e-6)


def test_cpp_ssim_matches_the_torch_ssim_and_its_gradient():
    """The C++ SSIM a training step uses (one float32 CPU pair) against the grouped-convolution version:
    values and gradients, on an image smaller than the window too (zero padding everywhere)."""
    from saaf.splat.cpu import ssim_cpu
    from saaf.splat.fit import gaussian_window, ssim_torch

    g = torch.Generator().manual_seed(0)
    for h, w in [(29, 37), (5, 7)]:
        b = torch.rand(1, 3, h, w, generator=g)
        a0 = (b + 0.2 * torch.randn(b.shape, generator=g)).clamp(0, 1)
        out = []
        for fn in (ssim_torch, ssim):
            a = a0.clone().requires_grad_(True)
            v = fn(a, b)
            (3.0 * v).backward()
            out.append((float(v.detach()), a.grad))
        assert 0.2 < out[0][0] < 0.99
        assert abs(out[0][0] - out[1][0]) < 1e-6
        rel = float((out[0][1] - out[1][1]).norm() / out[0][1].norm())
        assert rel < 1e-5, rel
    with pytest.raises(SaafError, match="first image only"):
        ssim_cpu(a0[0], b[0].requires_grad_(True), gaussian_window())


def test_a_time_budget_ends_the_fit_and_a_loose_one_changes_nothing(tiny_scene, monkeypatch):
    import types

    import saaf.splat.fit as fit_module

    scene = spec(tiny_scene).load()
    cfg = small_cfg(steps=60)
    plain, m_plain = fit_scene(scene, cfg)
    loose, m_loose = fit_scene(scene, dataclasses.replace(cfg, time_budget_s=1e6))
    assert m_loose["steps"] == m_plain["steps"] == 60
    assert torch.equal(loose.means, plain.means)  # the steps' schedule is ahead of a loose budget's
    # A clock that moves one second a reading: the 20 s budget ends the fit long before its 60 steps.
    clock = iter(range(10**6))
    monkeypatch.setattr(fit_module, "time", types.SimpleNamespace(perf_counter=lambda: float(next(clock))))
    g, m = fit_scene(scene, dataclasses.replace(cfg, time_budget_s=20.0))
    assert 0 < m["steps"] < 20 and g.step == m["steps"], m
    with pytest.raises(SaafError, match="time-budget"):
        SplatConfig(time_budget_s=-1.0)
