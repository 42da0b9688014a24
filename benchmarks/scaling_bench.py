"""How the per-step costs grow with the number of Gaussians: a splat step (projection, C++ rasterizer
forward + backward, one camera) and a language-field step (its view's sparse rendering matrix: build once,
then product + transpose product per step), with each configuration's peak memory.

Every configuration runs in a fresh process (peak RSS is per process), one thread. The Gaussians are random,
~1 cm, in a 2 x 1.5 x 1 m box 3 m in front of the camera (``splat_bench.scene``), so more Gaussians means more
of them per pixel, as a denser splat of the same scene would.

Run: ``.venv/bin/python benchmarks/scaling_bench.py [--counts 10000 50000 200000]``.
Writes ``benchmarks/results/scaling_bench.json`` and ``scaling_bench.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).parent / "results"
SIZES = [(160, 120), (320, 240)]


def child(n: int, width: int, height: int, reps: int) -> dict:
    """One configuration, in this (fresh) process."""
    from saaf import threads

    threads.apply(1)
    import torch

    sys.path.insert(0, str(Path(__file__).parent))
    from saaf.splat import rasterize
    from saaf.splat.cpu import load_extension, render_weights
    from splat_bench import scene

    load_extension()
    (means, quats, scales, opac, colors), viewmats, Ks = scene(n, 3, width, height)
    leaves = [p.clone().requires_grad_(True) for p in (means, quats, scales, opac, colors)]
    splat = []
    for _ in range(reps + 1):
        for p in leaves:
            p.grad = None
        t = time.perf_counter()
        out, alpha, _ = rasterize(*leaves, viewmats, Ks, width, height)
        (out.sum() + alpha.sum()).backward()
        splat.append((time.perf_counter() - t) * 1000)
    pixels = torch.arange(width * height)
    t = time.perf_counter()
    matrix, transposed = render_weights(means, quats, scales, opac, viewmats[0], Ks[0], width, height, pixels)
    build_ms = (time.perf_counter() - t) * 1000
    feats = torch.zeros(n, 8)
    grad = torch.randn(width * height, 8, generator=torch.Generator().manual_seed(0))
    field = []
    for _ in range(reps + 1):
        t = time.perf_counter()
        matrix @ feats
        transposed @ grad
        field.append((time.perf_counter() - t) * 1000)
    nnz = matrix.values().numel()
    return {
        "gaussians": n,
        "width": width,
        "height": height,
        "splat_step_ms": round(statistics.median(splat[1:]), 2),
        "field_matrix_build_ms": round(build_ms, 1),
        "field_step_ms": round(statistics.median(field[1:]), 2),
        "field_matrix_nnz": nnz,
        "field_matrix_mib": round((24 * nnz + 8 * (width * height + n + 2)) / 2**20, 1),
        "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for w, h in SIZES:
        sub = sorted((r for r in rows if (r["width"], r["height"]) == (w, h)), key=lambda r: r["gaussians"])
        n = [r["gaussians"] for r in sub]
        axes[0].plot(n, [r["splat_step_ms"] for r in sub], "o-", label=f"{w}x{h}")
        axes[1].plot(n, [r["field_step_ms"] for r in sub], "o-", label=f"{w}x{h}")
        axes[2].plot(n, [r["peak_rss_mib"] for r in sub], "o-", label=f"{w}x{h}")
    titles = ("splat step (fwd+bwd, 1 camera)", "field step (sparse product + transpose)", "peak memory")
    for ax, title, unit in zip(axes, titles, ("ms", "ms", "MiB"), strict=True):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("Gaussians")
        ax.set_ylabel(unit)
        ax.set_title(title, fontsize=10)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--counts", type=int, nargs="+", default=[10_000, 50_000, 200_000])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--child", type=int, nargs=2, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child is not None:
        print(json.dumps(child(args.counts[0], *args.child, args.reps)), flush=True)
        return

    from saaf.io import write_json

    rows = []
    for w, h in SIZES:
        for n in args.counts:
            load = os.getloadavg()[0]
            cmd = [
                sys.executable,
                __file__,
                "--child",
                str(w),
                str(h),
                "--counts",
                str(n),
                "--reps",
                str(args.reps),
            ]
            done = subprocess.run(cmd, capture_output=True, text=True, check=True)
            row = json.loads(done.stdout.strip().splitlines()[-1])
            row["load_1min_before"] = round(load, 2)
            rows.append(row)
            print(json.dumps(row), flush=True)
    result = {
        "what": __doc__.split("\n\n")[0].replace("\n", " "),
        "rows": rows,
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "cores": os.cpu_count(),
            "threads": 1,
            "load_avg_at_end": [round(x, 2) for x in os.getloadavg()],
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        },
    }
    write_json(RESULTS / "scaling_bench.json", result)
    plot(rows, RESULTS / "scaling_bench.png")


if __name__ == "__main__":
    main()
