"""gsplat (CUDA) vs saaf's C++ CPU rasterizer: images and gradients on random scenes, and the CUDA fit
time of the built-in scene and of a NeRF-synthetic scene such as lego. One prepared script for a CUDA
machine with ``pip install 'saaf[cuda]'``.

Run: ``.venv/bin/python benchmarks/gsplat_parity.py [--no-fit] [--cpu-fit] [--nerf LEGO [--nerf-size 800]]``.

It always runs its CPU half first: saaf's C++ kernel against the PyTorch reference (``backend="torch"``) on
the same scenes the CUDA half uses (images, alphas, depths and every gradient) and the C++ kernel's
forward + backward times, written to ``benchmarks/results/gsplat_parity_cpu.json`` (with ``--cpu-fit``
also the CPU fit of the built-in scene). Then, only where ``torch.cuda.is_available()`` and gsplat imports,
the CUDA half: gsplat against the C++ kernel, gsplat's times and the CUDA fit of the built-in scene (the
full preset's splat settings) into ``benchmarks/results/gsplat_parity.json``; with ``--nerf FOLDER`` also
the CUDA fit of that NeRF-synthetic scene (white background, every 8th view held out) at each
``--nerf-size``, with its held-out PSNR against fit seconds (3DGS publishes ~35.8 dB on lego at 800^2).
Without CUDA or gsplat it exits with status 1 and says which is missing, after the CPU half is written.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import time
from pathlib import Path

import torch

from saaf.splat import rasterize

OUT = Path(__file__).parent / "results" / "gsplat_parity.json"
OUT_CPU = Path(__file__).parent / "results" / "gsplat_parity_cpu.json"
NAMES = ["means", "quats", "scales", "opacities", "colors"]
# (width, height, Gaussians, channels): odd sizes (partial tiles), one to sixteen channels.
CASES = [(37, 29, 500, 1), (64, 48, 2000, 3), (128, 96, 20000, 8), (129, 97, 5000, 16)]
# The torch reference keeps every (pixel, Gaussian) pair of a tile for autograd: 20k at 128x96 with 8
# channels takes minutes and GBs, so the CPU half compares it on the smaller cases only.
TORCH_CASES = CASES[:2] + CASES[3:]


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


def compare(a, b) -> dict:
    """Largest differences of images, depths (relative), alphas and relative gradient errors, a vs b."""
    image, depth = (a[0][..., :-1], b[0][..., :-1]), (a[0][..., -1], b[0][..., -1])
    return {
        "image_max_abs": float((image[0] - image[1]).abs().max()),
        "depth_max_rel": float(((depth[0] - depth[1]).abs() / depth[1].abs().clamp_min(1e-3)).max()),
        "alpha_max_abs": float((a[1] - b[1]).abs().max()),
        "grad_rel": {
            k: float((x - y).norm() / y.norm().clamp_min(1e-12))
            for k, x, y in zip(NAMES, a[2], b[2], strict=True)
        },
    }


def parity(against: str, cases: list[tuple[int, int, int, int]]) -> list[dict]:
    """The C++ kernel against ``against`` ("torch": the PyTorch reference on the CPU; "gsplat": CUDA)."""
    rows = []
    for width, height, n, d in cases:
        params, vm, K = random_scene(n, d, width, height, seed=n + d)
        c = render("cpu", "cpu", params, vm, K, width, height)
        o = render(against, "cuda" if against == "gsplat" else "cpu", params, vm, K, width, height)
        row = {"size": [width, height], "n": n, "d": d, "against": against, **compare(c, o)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def timing(backends: list[tuple[str, str]]) -> dict:
    """Median wall ms (CPU: also CPU ms) of forward + backward, one camera, 20k Gaussians (5 runs after a
    warm-up)."""
    out = {}
    for width, height, n in [(128, 96, 20000), (256, 192, 20000)]:
        params, vm, K = random_scene(n, 3, width, height, seed=0)
        for backend, device in backends:
            leaves = [p.to(device).clone().requires_grad_(True) for p in params]
            vmd, Kd = vm.to(device), K.to(device)
            ts, cs = [], []
            for _ in range(6):
                if device == "cuda":
                    torch.cuda.synchronize()
                t, c = time.perf_counter(), time.process_time()
                o, a, _ = rasterize(*leaves, vmd, Kd, width, height, backend=backend)
                (o.sum() + a.sum()).backward()
                if device == "cuda":
                    torch.cuda.synchronize()
                ts.append((time.perf_counter() - t) * 1000)
                cs.append((time.process_time() - c) * 1000)
            out[f"{backend}_{width}x{height}_{n}_ms"] = round(sorted(ts[1:])[len(ts[1:]) // 2], 2)
            if device == "cpu":  # CPU time too: on a shared machine the wall time measures the other jobs
                out[f"{backend}_{width}x{height}_{n}_cpu_ms"] = round(sorted(cs[1:])[len(cs[1:]) // 2], 2)
    return out


def fit_builtin(device: str) -> dict:
    """The splat stage of the built-in scene with the full preset's settings (a run's split and size)."""
    from saaf.app.presets import preset_config
    from saaf.scene.load import SceneSpec
    from saaf.scene.synth import builtin_scene
    from saaf.splat.fit import fit_scene

    sc = SceneSpec(builtin_scene()).load()
    cfg = preset_config("offline").splat
    cfg = dataclasses.replace(cfg, device=device, checkpoint_every=0)
    t, cpu = time.perf_counter(), time.process_time()
    _, m = fit_scene(sc, cfg)
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    return {
        "device": device,
        "backend": "gsplat" if device.startswith("cuda") else "cpu",
        "steps": cfg.steps,
        "resolution": m["resolution"],
        "wall_s": round(time.perf_counter() - t, 1),
        "process_cpu_s": round(time.process_time() - cpu, 1),
        "test_psnr": m["test_psnr"],
        "train_psnr": m["train_psnr"],
        "n_gaussians": m["n_gaussians"],
    }


def fit_nerf(folder: Path, size: int, steps: int, device: str, probe_every: int = 1000) -> dict:
    """The splat of a NeRF-synthetic-format ``folder`` at ``size`` x ``size`` (its native size divided by
    an integer), on a white background, with SplatConfig's defaults raised toward 3DGS's (SH degree 3,
    random background, up to 1M Gaussians) for ``steps`` steps; held-out PSNR every ``probe_every``
    steps against the fit's seconds (probes excluded)."""
    from saaf.scene.load import SceneSpec
    from saaf.splat.fit import SplatConfig, load_views, psnr, render_rgb

    native = SceneSpec(folder, downscale=1).load().frames[0].camera.width
    if native % size:
        raise SystemExit(f"{folder}: {native}-pixel images do not scale to {size} by an integer factor")
    sc = SceneSpec(folder, downscale=native // size, background=(1.0, 1.0, 1.0)).load()
    base = SplatConfig()
    cfg = dataclasses.replace(
        base,
        steps=steps,
        device=device,
        checkpoint_every=0,
        sh_degree=3,
        random_background=True,
        strategy=dataclasses.replace(base.strategy, max_gaussians=1_000_000),
    )
    _, test = sc.split()
    held_out = load_views(sc, test, sc.downscale, device)
    bg = torch.ones(1, 3, device=device)
    curve: list[dict] = []

    def probe(step: int, seconds: float, params: dict) -> None:
        scores = [
            psnr(render_rgb(params, v.camera, cfg.sh_degree, bg, cfg.backend), v.image) for v in held_out
        ]
        curve.append({"step": step, "fit_s": round(seconds, 1), "psnr": round(sum(scores) / len(scores), 3)})
        print(json.dumps({"size": size, **curve[-1]}), flush=True)

    from saaf.splat.fit import fit_scene

    t = time.perf_counter()
    _, m = fit_scene(sc, cfg, probe_at=range(probe_every, steps + 1, probe_every), probe=probe)
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    return {
        "scene": folder.name,
        "size": size,
        "device": device,
        "steps": m["steps"],
        "sh_degree": cfg.sh_degree,
        "fit_s": m["fit_seconds"],
        "wall_s": round(time.perf_counter() - t, 1),
        "test_psnr": m["test_psnr"],
        "train_psnr": m["train_psnr"],
        "n_gaussians": m["n_gaussians"],
        "curve": curve,
    }


def machine() -> dict:
    return {
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "torch": torch.__version__,
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "load_avg": [round(x, 2) for x in os.getloadavg()],
    }


def cuda_missing() -> str | None:
    """Why the CUDA half cannot run here, or None."""
    if not torch.cuda.is_available():
        return "no CUDA device (torch.cuda.is_available() is False; torch " + torch.__version__ + ")"
    try:
        import gsplat  # noqa: F401
    except ImportError as e:
        return f"gsplat does not import ({e}); pip install 'saaf[cuda]'"
    return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--no-fit", action="store_true", help="skip the CUDA fit of the built-in scene")
    ap.add_argument("--cpu-fit", action="store_true", help="also fit the built-in scene on the CPU")
    ap.add_argument("--nerf", type=Path, default=None, help="a NeRF-synthetic scene (lego) to fit on CUDA")
    ap.add_argument("--nerf-size", type=int, nargs="+", default=[800], help="its fit sizes (800 400 200)")
    ap.add_argument("--nerf-steps", type=int, default=30_000, help="its steps (3DGS's 30k)")
    ap.add_argument(
        "--out", type=Path, default=OUT.parent, help=f"folder for the results JSON (default {OUT.parent})"
    )
    args = ap.parse_args()
    if args.nerf is not None and not (args.nerf / "transforms_train.json").is_file():
        raise SystemExit(f"{args.nerf}: no transforms_train.json (give a NeRF-synthetic scene folder)")
    out, out_cpu = args.out / OUT.name, args.out / OUT_CPU.name
    from saaf import threads

    threads.apply(int(os.environ.get("SAAF_THREADS", "1")))
    cpu = {"machine": machine(), "threads": torch.get_num_threads()}
    cpu["parity_vs_torch"] = parity("torch", TORCH_CASES)
    cpu["timing_ms"] = timing([("cpu", "cpu")])
    print(json.dumps(cpu["timing_ms"]), flush=True)
    if args.cpu_fit:
        cpu["cpu_fit"] = fit_builtin("cpu")
        print(json.dumps(cpu["cpu_fit"]), flush=True)
    out_cpu.parent.mkdir(parents=True, exist_ok=True)
    out_cpu.write_text(json.dumps(cpu, indent=2) + "\n")
    missing = cuda_missing()
    if missing:
        raise SystemExit(
            f"gsplat_parity: CPU half written to {out_cpu}; the CUDA half needs CUDA and gsplat: {missing}"
        )
    result = {
        "device": torch.cuda.get_device_name(0),
        "machine": machine(),
        "parity": parity("gsplat", CASES),
    }
    result["timing_ms"] = timing([("gsplat", "cuda"), ("cpu", "cpu")])
    print(json.dumps(result["timing_ms"]), flush=True)
    if not args.no_fit:
        result["cuda_fit"] = fit_builtin("cuda")
        print(json.dumps(result["cuda_fit"]), flush=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    if args.nerf is not None:
        result["nerf_fits"] = []
        for size in args.nerf_size:  # the file is rewritten after each fit: a run cut short keeps the rest
            result["nerf_fits"].append(fit_nerf(args.nerf, size, args.nerf_steps, "cuda"))
            out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
