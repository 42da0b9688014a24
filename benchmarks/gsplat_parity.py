"""gsplat (CUDA) vs saaf's C++ CPU rasterizer: images and gradients on random scenes, and the CUDA fit
time of the built-in scene. Needs a CUDA GPU and ``pip install 'saaf[cuda]'``.

Run: ``.venv/bin/python benchmarks/gsplat_parity.py [--no-fit]``; writes
``benchmarks/results/gsplat_parity.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from saaf.splat import rasterize

OUT = Path(__file__).parent / "results" / "gsplat_parity.json"
NAMES = ["means", "quats", "scales", "opacities", "colors"]


def random_scene(n: int, d: int, width: int, height: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=g) - 0.5) * torch.tensor([2.0, 1.5, 1.0])
    means[:, 2] += 3.0
    params = [
        means,
        torch.randn(n, 4, generator=g),
        torch.exp(torch.randn(n, 3, generator=g) * 0.3) * 0.03,
        torch.rand(n, generator=g) * 0.9 + 0.05,
        torch.rand(n, d, generator=g),
    ]
    f = 0.9 * width
    Ks = torch.tensor([[[f, 0, width / 2 + 0.25], [0, f, height / 2 - 0.25], [0, 0, 1.0]]])
    return params, torch.eye(4)[None], Ks


def render(backend: str, device: str, params, viewmats, Ks, width, height):
    leaves = [p.to(device).clone().requires_grad_(True) for p in params]
    out, alpha, _ = rasterize(
        *leaves, viewmats.to(device), Ks.to(device), width, height, render_mode="RGB+ED", backend=backend
    )
    g = torch.Generator().manual_seed(1)
    w = torch.rand(out.shape, generator=g).to(device)
    (out * w).sum().add(alpha.sum()).backward()
    return out.detach().cpu(), alpha.detach().cpu(), [p.grad.cpu() for p in leaves]


def parity() -> list[dict]:
    rows = []
    for width, height, n, d in [
        (37, 29, 500, 1),
        (64, 48, 2000, 3),
        (128, 96, 20000, 8),
        (129, 97, 5000, 16),
    ]:
        params, vm, K = random_scene(n, d, width, height, seed=n + d)
        c = render("cpu", "cpu", params, vm, K, width, height)
        g = render("gsplat", "cuda", params, vm, K, width, height)
        image, depth = (c[0][..., :-1], g[0][..., :-1]), (c[0][..., -1], g[0][..., -1])
        row = {
            "size": [width, height],
            "n": n,
            "d": d,
            "image_max_abs": float((image[0] - image[1]).abs().max()),
            "depth_max_rel": float(((depth[0] - depth[1]).abs() / depth[1].abs().clamp_min(1e-3)).max()),
            "alpha_max_abs": float((c[1] - g[1]).abs().max()),
            "grad_rel": {
                k: float((a - b).norm() / b.norm().clamp_min(1e-12))
                for k, a, b in zip(NAMES, c[2], g[2], strict=True)
            },
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def timing() -> dict:
    out = {}
    for width, height, n in [(128, 96, 20000), (256, 192, 20000)]:
        params, vm, K = random_scene(n, 3, width, height, seed=0)
        for backend, device in [("gsplat", "cuda"), ("cpu", "cpu")]:
            leaves = [p.to(device).clone().requires_grad_(True) for p in params]
            vmd, Kd = vm.to(device), K.to(device)
            ts = []
            for _ in range(6):
                if device == "cuda":
                    torch.cuda.synchronize()
                t = time.perf_counter()
                o, a, _ = rasterize(*leaves, vmd, Kd, width, height, backend=backend)
                (o.sum() + a.sum()).backward()
                if device == "cuda":
                    torch.cuda.synchronize()
                ts.append((time.perf_counter() - t) * 1000)
            out[f"{backend}_{width}x{height}_{n}_ms"] = round(sorted(ts[1:])[len(ts[1:]) // 2], 2)
    return out


def cuda_fit() -> dict:
    from saaf.scene.load import load_scene
    from saaf.scene.synth import builtin_scene
    from saaf.splat.fit import SplatConfig, fit_scene

    sc = load_scene(builtin_scene())
    t = time.perf_counter()
    _, m = fit_scene(sc, SplatConfig(device="cuda"))
    return {
        "wall_s": round(time.perf_counter() - t, 1),
        "test_psnr": m["test_psnr"],
        "n_gaussians": m["n_gaussians"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--no-fit", action="store_true", help="skip the CUDA fit of the built-in scene")
    args = ap.parse_args()
    if not torch.cuda.is_available():
        raise SystemExit("needs a CUDA GPU")
    result = {"device": torch.cuda.get_device_name(0), "parity": parity(), "timing_ms": timing()}
    print(json.dumps(result["timing_ms"]), flush=True)
    if not args.no_fit:
        result["cuda_fit"] = cuda_fit()
        print(json.dumps(result["cuda_fit"]), flush=True)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
