"""Held-out PSNR against fit seconds of ``benchmarks/nerf_bench.py`` rows (their ``curve``), one line
per row (solid 200², dashed 400², dotted 800²), with the published 3DGS figure for lego (~35.8 dB at
800x800, 30k steps on a GPU) as a horizontal line.

Run: ``.venv/bin/python benchmarks/nerf_plot.py [--json benchmarks/results/nerf_lego.json]
[--labels LABEL ...] [--out benchmarks/results/nerf_lego_curve.png]`` (default: every row with a curve).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

RESULTS = Path(__file__).parent / "results"
PUBLISHED_3DGS = 35.8  # Kerbl et al. 2023, lego, 800x800, 30k steps, GPU
STYLES = {200: "-", 400: "--", 800: ":"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json", type=Path, default=RESULTS / "nerf_lego.json")
    ap.add_argument("--labels", nargs="*", default=None, help="rows to draw (default: all with a curve)")
    ap.add_argument("--out", type=Path, default=RESULTS / "nerf_lego_curve.png")
    args = ap.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = json.loads(args.json.read_text())
    rows = [r for r in data["rows"] if r.get("curve")]
    if args.labels is not None:
        rows = [r for r in rows if r.get("label") in args.labels]
    if not rows:
        raise SystemExit(f"{args.json}: no rows with a curve to draw")
    fig, ax = plt.subplots(figsize=(7.5, 4.5), dpi=120)
    for i, r in enumerate(sorted(rows, key=lambda r: (r["size"], r.get("label", "")))):
        xs = [p["fit_s"] for p in r["curve"]]
        ys = [p["psnr"] for p in r["curve"]]
        if r["curve"][-1]["step"] < r["steps"] and r.get("test_psnr") is not None:
            xs.append(r["fit_s"])  # a time budget ended the fit between probes: its final figure
            ys.append(r["test_psnr"])
        name = f"{r['size']}² {r.get('label', '')}".strip()
        style = STYLES.get(r["size"], "-.")
        ax.plot(xs, ys, style, marker=".", color=f"C{i % 10}", label=f"{name} ({ys[-1]:.2f} dB)")
    ax.axhline(PUBLISHED_3DGS, color="k", ls="--", lw=1)
    ax.text(5, PUBLISHED_3DGS - 0.6, "3DGS published: ~35.8 dB at 800², 30k steps on a GPU", fontsize=8)
    ax.axvline(600, color="grey", ls=":", lw=1)
    ax.set_xlabel("fit seconds, wall (1 CPU thread; images loaded included, held-out probes excluded)")
    ax.set_ylabel("held-out PSNR, dB (every 8th view, 13)")
    machine = data.get("machine", {})
    ax.set_title(f"saaf splat on lego, {machine.get('cores', '?')}-core CPU, 1 thread", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out)
    print(args.out)


if __name__ == "__main__":
    main()
