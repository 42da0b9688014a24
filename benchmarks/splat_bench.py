"""Rasterizer speed (torch reference vs the C++ kernel) and a fit of the built-in scene.

Run: ``.venv/bin/python benchmarks/splat_bench.py [--only raster|fit] [--fit-threads 1]``.
Writes ``benchmarks/results/splat_bench.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import time
from pathlib import Path

import torch

from saaf.splat import rasterize

OUT = Path(__file__).parent / "results" / "splat_bench.json"
SIZES = [(128, 96), (256, 192)]
COUNTS = [5_000, 20_000, 50_000]
CHANNELS = [3, 8, 16]
# The torch reference keeps every (pixel, Gaussian) pair of a tile for autograd: at 50k Gaussians or
# with many channels it takes minutes and GBs per step, so only these combinations are timed.
TORCH_COMBOS = {
    ((128, 96), 5_000, 3),
    ((128, 96), 20_000, 3),
    ((128, 96), 20_000, 8),
    ((256, 192), 20_000, 3),
}


def scene(n: int, d: int, width: int, height: int, seed: int = 0):
    """N Gaussians in a 2 x 1.5 x 1 m box 3 m in front of a camera with a 60-degree-ish field of view:
    the same world content at every image size, so a larger image means more pixels per Gaussian."""
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=g) - 0.5) * torch.tensor([2.0, 1.5, 1.0])
    means[:, 2] += 3.0
    quats = torch.randn(n, 4, generator=g)
    scales = torch.exp(torch.randn(n, 3, generator=g) * 0.3) * 0.012
    opac = torch.rand(n, generator=g) * 0.6 + 0.2
    colors = torch.rand(n, d, generator=g)
    f = 0.9 * width
    viewmats = torch.eye(4)[None]
    Ks = torch.tensor([[[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]]])
    return (means, quats, scales, opac, colors), viewmats, Ks


def time_step(backend: str, params, viewmats, Ks, width, height, reps: int) -> float:
    """Median milliseconds of forward + backward."""
    leaves = [p.clone().requires_grad_(True) for p in params]
    times = []
    for _ in range(reps + 1):
        for p in leaves:
            p.grad = None
        t = time.perf_counter()
        out, alpha, _ = rasterize(*leaves, viewmats, Ks, width, height, backend=backend)
        (out.sum() + alpha.sum()).backward()
        times.append((time.perf_counter() - t) * 1000)
    return statistics.median(times[1:])  # the first call pays allocation (and the one-time build)


def bench_raster() -> list[dict]:
    torch.set_num_threads(1)
    rows = []
    for w, h in SIZES:
        for n in COUNTS:
            for d in CHANNELS:
                params, vm, K = scene(n, d, w, h)
                cpu = time_step("cpu", params, vm, K, w, h, reps=5)
                row = {"width": w, "height": h, "n": n, "d": d, "cpu_ms": round(cpu, 2)}
                if ((w, h), n, d) in TORCH_COMBOS:
                    ref = time_step("torch", params, vm, K, w, h, reps=2)
                    row.update(torch_ms=round(ref, 1), speedup=round(ref / cpu, 1))
                else:
                    row["torch_ms"] = None
                rows.append(row)
                print(json.dumps(row), flush=True)
    return rows


def bench_fit(threads: int) -> dict:
    from saaf.scene.load import SceneSpec
    from saaf.scene.synth import builtin_scene
    from saaf.splat.fit import SplatConfig, fit_scene

    torch.set_num_threads(threads)
    sc = SceneSpec(builtin_scene()).load()  # a run's default split and downscale
    cfg = SplatConfig()
    load_before = os.getloadavg()
    t = time.perf_counter()
    g, m = fit_scene(sc, cfg)
    wall = time.perf_counter() - t
    return {
        "scene": "built-in synthetic (24 views, 320x240), every 8th view held out",
        "config": {
            "steps": cfg.steps,
            "downscale": sc.downscale,
            "max_gaussians": cfg.strategy.max_gaussians,
            "sh_degree": cfg.sh_degree,
        },  # fmt: skip
        "threads": threads,
        "test_psnr": m["test_psnr"],
        "train_psnr": m["train_psnr"],
        "n_gaussians": m["n_gaussians"],
        "init": m["init"],
        "resolution": m["resolution"],
        "wall_s": round(wall, 1),
        "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "load_avg_before": [round(x, 2) for x in load_before],
        "load_avg_after": [round(x, 2) for x in os.getloadavg()],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument(
        "--only", choices=["raster", "fit"], help="run one part only (the other is kept from the file)"
    )
    ap.add_argument(
        "--fit-threads", type=int, default=1, help="torch threads for the fit (1: the CPU is shared)"
    )
    args = ap.parse_args()
    result = json.loads(OUT.read_text()) if OUT.is_file() else {}
    result["machine"] = {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                         "torch": torch.__version__, "date": time.strftime("%Y-%m-%d")}  # fmt: skip
    if args.only in (None, "raster"):
        result["raster"] = {
            "what": "forward+backward ms per step (median), one thread, one camera, random ~1 cm Gaussians",
            "torch_skipped": "combinations without torch_ms: the reference would take minutes per step",
            "rows": bench_raster(),
        }
    if args.only in (None, "fit"):
        result["fit"] = bench_fit(args.fit_threads)
        print(json.dumps(result["fit"]), flush=True)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
