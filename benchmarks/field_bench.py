"""Language-field benchmark: loss (L1 / 1-cos / both) x targets (best-frame / per-frame) on the built-in
scene, offline preset, scored on held-out views with the query checks (mask IoU per specific query, 3D
centroid error, ambiguity flags and candidate recall), plus the scripted dialogue and query latency.

    .venv/bin/python benchmarks/field_bench.py [--run DIR] [--steps N] [--fast]

Writes benchmarks/results/field_bench.json. The upstream stages (splat ... autoencoder) are fitted once into
the run folder and reused when it already holds them.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from saaf.app.fit import fit
from saaf.eval.checks import query_checks, scripted_dialogue
from saaf.field import FieldConfig, run_field
from saaf.field.train import LOSSES, TARGETS
from saaf.io import write_json
from saaf.pipeline import Run
from saaf.query import LanguageField, QueryConfig
from saaf.scene.synth import builtin_scene
from saaf.tracks import TrackSet

OUT = Path(__file__).parent / "results" / "field_bench.json"


def summarise(checks: dict, objects: set[int]) -> dict:
    """Headline figures over queries of objects; background structure (table, floor, walls) is listed apart
    in per_query, since its boxes are cut by the room and several tracks may share it."""
    spec = [s for s in checks["specific"] if set(s["ids"]) <= objects]
    amb = checks["ambiguous"]
    ious = [s["mean_iou"] for s in spec]
    cerr = [s["centroid_error_m"] for s in spec if "centroid_error_m" in s]
    return {
        "specific_queries": len(spec),
        "specific_mean_iou": float(np.mean(ious)),
        "specific_min_iou": float(np.min(ious)),
        "specific_all_iou_ge_0.8": bool(all(i >= 0.8 for i in ious)),
        "specific_flagged_ambiguous": int(sum(s["flagged"] for s in spec)),
        "centroid_error_mean_m": float(np.mean(cerr)) if cerr else None,
        "centroid_error_max_m": float(np.max(cerr)) if cerr else None,
        "centroids_within_3cm": int(sum(e <= 0.03 for e in cerr)),
        "centroids_missing": len(spec) - len(cerr),
        "ambiguous_flagged": int(sum(a["flagged"] for a in amb)),
        "ambiguous_total": len(amb),
        "ambiguous_recall_mean": float(np.mean([a["recall"] for a in amb])) if amb else None,
        "timings_ms": checks["timings_ms"],
    }


def view_latency(lf: LanguageField, texts: list[str], view: int) -> dict:
    """Median ms per part of ``query(text, view)``: once with the feature map rendered afresh (cache
    cleared before each query) and once from the cache. Text features come from the encoder's cache."""
    fresh, cached = {}, {}
    for t in texts:
        lf.render._cache.clear()
        for k, v in lf.query(t, view=view).timings.items():
            fresh.setdefault(k, []).append(v)
        for k, v in lf.query(t, view=view).timings.items():
            cached.setdefault(k, []).append(v)
    return {
        "fresh_render": {k: float(np.median(v)) for k, v in fresh.items()},
        "cached_render": {k: float(np.median(v)) for k, v in cached.items()},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, default=None, help="run folder (default: a temporary one)")
    ap.add_argument("--steps", type=int, default=FieldConfig.steps, help="field steps per variant")
    ap.add_argument("--fast", action="store_true", help="fast preset for the upstream stages")
    ap.add_argument("--out", type=Path, default=OUT, help=f"results JSON (default {OUT})")
    args = ap.parse_args()
    torch.set_num_threads(1)

    tmp = None
    if args.run is None:
        tmp = tempfile.TemporaryDirectory(prefix="saaf_field_bench_")
        args.run = Path(tmp.name) / "run"
    t0 = time.perf_counter()
    scene_root = builtin_scene()
    upstream = ["splat", "tracks", "labels", "features", "autoencoder"]
    fit(scene_root, args.run, preset="offline", fast=args.fast, only=upstream)
    upstream_s = time.perf_counter() - t0
    run = Run.open(args.run)
    scene = run.scene()
    test_views = scene.split()[1]
    trackset = TrackSet.load(run.stage_dir("tracks"))

    variants = {}
    for loss in LOSSES:
        for targets in TARGETS:
            name = f"field_{loss.replace('+', '_')}_{targets.replace('-', '_')}"
            run_field(run, FieldConfig(loss=loss, targets=targets, steps=args.steps, out_name=name))
            lf = QueryConfig(field=name).setup(run)
            checks = query_checks(lf, trackset, test_views)
            dialogue = scripted_dialogue(lf, trackset, test_views[0])
            latency = view_latency(lf, [q.text for q in scene.queries], test_views[0])
            variants[name] = {
                "loss": loss,
                "targets": targets,
                "train_seconds": round(run.manifest(name)["seconds"], 1),  # also when skipped
                "train_cosine": run.manifest(name)["summary"].get("train_cosine"),
                **summarise(checks, {i.id for i in scene.objects}),
                "latency_ms_with_view": latency,
                "dialogue": dialogue,
                "per_query": checks["specific"] + checks["ambiguous"],
            }
            print(json.dumps({k: v for k, v in variants[name].items() if k not in ("per_query", "dialogue")}))

    write_json(
        args.out,
        {
            "machine": f"{platform.machine()} {platform.system()}, torch {torch.__version__}, 1 thread",
            "date": time.strftime("%Y-%m-%d"),
            "scene": "built-in synthetic scene, offline preset (simulated image encoder)",
            "upstream_preset": "offline fast" if args.fast else "offline",
            "upstream_seconds": round(upstream_s, 1),
            "steps": args.steps,
            "held_out_views": test_views,
            "variants": variants,
        },
    )
    print(f"wrote {args.out}")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
