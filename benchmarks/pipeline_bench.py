"""Fit + eval on three synthetic seeds (offline preset, held-out views) -> results/pipeline_bench.json.

Run: .venv/bin/python benchmarks/pipeline_bench.py [--fast] [--seeds 0 1 2] [--work DIR] [--out FILE]
[--ae-epochs N] (an autoencoder epoch count other than the preset's, for A/B runs in the same work folder:
only the autoencoder, the field and eval rerun).
Prints a markdown table (per seed and mean) for the README, including the LangSplat-style / SaaF latency
ratio. The offline preset SIMULATES the image encoder: these figures measure everything around the models.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from saaf.app.fit import fit
from saaf.app.presets import preset_config
from saaf.eval.evaluate import EvalConfig, run_eval
from saaf.io import read_json, write_json
from saaf.pipeline import Run
from saaf.scene.synth import synthesize

ROOT = Path(__file__).resolve().parent
COLUMNS = [
    ("SaaF mIoU", "saaf_miou"),
    ("LangSplat-style mIoU", "langsplat_miou"),
    ("raw mIoU", "raw_miou"),
    ("SaaF closed mIoU", "saaf_miou_closed"),
    ("ambiguity AUROC", "auroc"),
    ("ambiguity acc.", "ambiguity_accuracy"),
    ("clarification recall", "clarification_recall"),
    ("centroid err (cm)", "centroid_error_cm"),
    ("box IoU", "box_iou"),
    ("SaaF ms/query", "saaf_ms"),
    ("LangSplat ms/query", "langsplat_ms"),
    ("latency ratio", "latency_ratio"),
    ("fit s", "fit_seconds"),
    ("eval s", "eval_seconds"),
]


def bench_seed(seed: int, work: Path, fast: bool, ae_epochs: int | None = None) -> dict:
    scene = work / f"scene_{seed}"
    if not (scene / "transforms.json").is_file():
        synthesize(scene, seed=seed)
    cfg = preset_config("offline", fast)
    if ae_epochs is not None:
        cfg = replace(cfg, autoencoder=replace(cfg.autoencoder, epochs=ae_epochs))
    t0 = time.perf_counter()
    results = fit(scene, work / f"run_{seed}", config=cfg)
    fit_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = run_eval(Run.open(work / f"run_{seed}"), EvalConfig())
    eval_s = time.perf_counter() - t0
    m = read_json(res.dir / "metrics.json")
    s, ls, raw = (m["methods"][k] for k in ("saaf", "langsplat", "raw"))
    lat = m["latency_ms"]
    return {
        "seed": seed,
        "views": len(m["view_indices"]),
        "queries": len(m["queries"]),
        "saaf_miou": s["miou"],
        "langsplat_miou": ls["miou"],
        "raw_miou": raw["miou"],
        "saaf_miou_closed": s["miou_closed"],
        "langsplat_miou_closed": ls["miou_closed"],
        "raw_miou_closed": raw["miou_closed"],
        "auroc": s["ambiguity"]["auroc"],
        "auroc_norm": s["ambiguity"]["auroc_norm"],
        "ambiguity_accuracy": s["ambiguity"]["accuracy"],
        "raw_auroc": raw["ambiguity"]["auroc"],
        "clarification_recall": s["clarification_recall"],
        "centroid_error_cm": 100.0 * s["centroid_error_m"],
        "box_iou": s["box_iou"],
        "saaf_ms": lat["saaf"]["total"],
        "langsplat_ms": lat["langsplat"]["total"],
        "latency_ratio": lat["ratio_langsplat_over_saaf"],
        "latency_ratio_without_text": lat["ratio_without_text"],
        "latency_ms": lat,
        "stage_seconds": {r.name: round(r.seconds, 1) for r in results},
        "stage_skipped": [r.name for r in results if r.skipped],
        "fit_seconds": fit_s,
        "eval_seconds": eval_s,
    }


def markdown(rows: list[dict], mean: dict) -> str:
    head = "| seed | " + " | ".join(c for c, _ in COLUMNS) + " |"
    sep = "|" + "---|" * (len(COLUMNS) + 1)
    lines = [head, sep]
    for r in [*rows, mean]:
        cells = [f"{r[k]:.3f}" if isinstance(r[k], float) else str(r[k]) for _, k in COLUMNS]
        lines.append(f"| {r['seed']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="synthetic scene seeds")
    ap.add_argument(
        "--fast", action="store_true", help="the fast preset (tests' budget) instead of the full one"
    )
    ap.add_argument(
        "--work", type=Path, default=ROOT / "results" / "tmp" / "pipeline", help="scenes and runs go here"
    )
    ap.add_argument(
        "--out", type=Path, default=ROOT / "results" / "pipeline_bench.json", help="results JSON to write"
    )
    ap.add_argument("--ae-epochs", type=int, default=None, help="autoencoder epochs (default: the preset's)")
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    rows = []
    for s in args.seeds:
        rows.append(bench_seed(s, args.work, args.fast, args.ae_epochs))
        # after every seed, so that an interrupted run keeps what it measured
        write_results(rows, args.fast, args.out, args.ae_epochs)


def write_results(rows: list[dict], fast: bool, path: Path, ae_epochs: int | None = None) -> None:
    mean = {"seed": "mean"}
    for _, k in COLUMNS:
        mean[k] = float(np.nanmean([r[k] for r in rows]))
    out = {
        "benchmark": "pipeline_bench",
        "preset": "offline (SIMULATED image encoder)" + (" fast" if fast else ""),
        "autoencoder_epochs": ae_epochs if ae_epochs is not None else "preset",
        "load_avg_at_end": [round(x, 2) for x in os.getloadavg()],
        "views": "held-out (every 8th)",
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "torch": torch.__version__,
        },
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "seeds": rows,
        "mean": mean,
        "checks": {
            "saaf_ge_langsplat_every_seed": all(r["saaf_miou"] >= r["langsplat_miou"] for r in rows),
            "saaf_miou_ge_0.8_every_seed": all(r["saaf_miou"] >= 0.8 for r in rows),
            "auroc_ge_0.9_every_seed": all(r["auroc"] >= 0.9 for r in rows),
        },
    }
    write_json(path, out)
    print(markdown(rows, mean))
    print(json.dumps(out["checks"]))


if __name__ == "__main__":
    main()
