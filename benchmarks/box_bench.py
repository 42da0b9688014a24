"""3D boxes, old vs new, per object size (issue 23): results/box_bench.json.

Run: .venv/bin/python benchmarks/box_bench.py RUN [RUN ...] [--out benchmarks/results/box_bench.json]

For each fitted run it loads the query model once and answers the scene's specific object queries (the
eval's ``answer_queries``, no view) under ``QueryConfig.box`` "gaussians" (the selected Gaussians' centres
+- box_sigmas std, the box before) and "track" (the target track's pixels back-projected with the scene's
depth, saaf.query.boxes.track_boxes), and with ``--rendered`` also "track" on depth rendered from the splat
(what a scene without depth maps gets). Per query: box IoU against the scene's ``aabb_world``, centroid
error, the size class (saaf.eval.metrics.size_class) and whether the answer's track is the queried object
(the eval's track-to-ground-truth vote); per mode, as the eval counts them (box IoU over the answered
queries, ``box_answered`` the share answered with a box): the figures overall, by size and on the right-track
answers, and the milliseconds per query (median of the answers' locate timings and of whole
``query_code`` calls). Every thread count is 1. Nothing is written into a run folder.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from saaf.arrays import box_iou
from saaf.eval.metrics import SIZES, box_center, by_size, mean, size_class
from saaf.eval.protocol import answer_queries, instance_kind, track_to_gt
from saaf.io import write_json
from saaf.pipeline import Run
from saaf.query import LanguageField
from saaf.query.boxes import track_boxes
from saaf.query.config import QueryConfig

ROOT = Path(__file__).resolve().parent


def rendered_boxes(run: Run, lf: LanguageField) -> dict[int, np.ndarray]:
    """The tracks' geometry boxes on depth rendered from the splat, as for a scene without depth maps
    (saaf.tracks.stage.depth_source's rendering), whatever depth the scene has."""
    from saaf.splat import Gaussians
    from saaf.tracks import TrackSet

    gaussians = Gaussians.load(run.stage_dir("splat"))
    scene = lf.scene

    def depth(i: int) -> np.ndarray:
        with torch.no_grad():
            out = gaussians.render(scene.frames[i].camera)
        d, a = out["depth"].numpy(), out["alpha"].numpy()
        return np.where(a > 0.5, d, 0.0).astype(np.float32)

    tracks = TrackSet.load(run.stage_dir("tracks"))
    maps = {f: tracks.id_map(f) for f in tracks.frames}
    cams = {f: scene.frames[f].camera for f in tracks.frames}
    return track_boxes(maps, cams, depth, tracks.object_ids, voxel=lf.locate.voxel, support=False)


def score(lf: LanguageField, run: Run, gt_of: dict[int, int]) -> dict[str, Any]:
    """Box figures of ``lf``'s answers to the scene's specific object queries."""
    scene = lf.scene
    queries = [q for q in scene.queries if q.specific and instance_kind(scene, q.ids[0]) == "object"]
    answers, feats, codes = answer_queries(lf, queries)
    rows = []
    for q, a in zip(queries, answers, strict=True):
        gt = np.asarray(scene.instance(q.ids[0]).aabb_world, np.float64)
        row: dict[str, Any] = {"text": q.text, "size": size_class(gt), "track": a.track_id}
        row["right_track"] = a.track_id is not None and gt_of.get(int(a.track_id)) == q.ids[0]
        row["gt_sides_cm"] = np.round((gt[1] - gt[0]) * 100, 1).tolist()
        if a.box is not None:
            b = np.asarray(a.box)
            row["box_iou"] = box_iou(b, gt)
            row["centroid_error_m"] = float(np.linalg.norm(np.asarray(a.centroid) - box_center(gt)))
            row["sides_cm"] = np.round((b[1] - b[0]) * 100, 1).tolist()
        row["locate_ms"] = a.timings.get("locate", float("nan"))
        rows.append(row)
    # Whole answers, timed again (the first round warmed the caches).
    ms = []
    for k, q in enumerate(queries):
        t0 = time.perf_counter()
        lf.query_code(codes[k], None, text=q.text, feature=feats[k])
        ms.append((time.perf_counter() - t0) * 1e3)
    return {
        **figures(rows),
        "locate_ms_median": float(np.median([r["locate_ms"] for r in rows])) if rows else float("nan"),
        "query_ms_median": float(np.median(ms)) if ms else float("nan"),
        "answers": rows,
    }


def bench(path: str, rendered: bool) -> dict[str, Any]:
    """Every mode on one run."""
    from saaf.tracks import TrackSet

    run = Run.open(path)
    t0 = time.perf_counter()
    lf = QueryConfig(box="gaussians").setup(run)
    load_old = time.perf_counter() - t0
    t0 = time.perf_counter()
    lf_new = QueryConfig(box="track").setup(run)
    load_new = time.perf_counter() - t0
    scene = lf.scene
    gt_of = track_to_gt(scene, TrackSet.load(run.require("tracks")))
    h, w = scene.frames[0].camera.height, scene.frames[0].camera.width
    out: dict[str, Any] = {
        "run": str(run.path),
        "scene": str(run.scene_root),
        "image_size": f"{w}x{h}",
        "views": len(scene.frames),
        "gaussians": int(lf.gaussians["means"].shape[0]),
        "scene_depth": bool(scene.has_depth),
        "load_s": {"gaussians": load_old, "track": load_new},
        "modes": {"gaussians": score(lf, run, gt_of), "track": score(lf_new, run, gt_of)},
    }
    if rendered:
        t0 = time.perf_counter()
        boxes = rendered_boxes(run, lf_new)
        out["load_s"]["track_rendered_depth_boxes"] = time.perf_counter() - t0
        loc = dataclasses.replace(lf_new.locate, track_boxes=boxes)
        lf_r = LanguageField(lf_new.render, lf_new.decide, loc, lf_new.run_path)
        out["modes"]["track_rendered_depth"] = score(lf_r, run, gt_of)
    return out


def figures(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Box IoU (over the answered queries, as the eval counts it), the share answered, centroid error,
    overall, by size and on the answers whose track is the queried object."""
    answered = [r for r in rows if "box_iou" in r]
    right = [r for r in answered if r["right_track"]]
    cerr = [r["centroid_error_m"] for r in answered]
    return {
        "n": len(rows),
        "box_answered": mean("box_iou" in r for r in rows),
        "box_iou": mean(r["box_iou"] for r in answered),
        "n_right_track": len(right),
        "box_iou_right_track": mean(r["box_iou"] for r in right),
        "centroid_error_m": mean(cerr),
        "centroid_error_m_median": float(np.median(cerr)) if cerr else float("nan"),
        "box_iou_by_size": by_size((r["size"], r["box_iou"]) for r in answered),
        "box_iou_by_size_right_track": by_size((r["size"], r["box_iou"]) for r in right),
    }


def summary(scenes: list[dict[str, Any]]) -> dict[str, Any]:
    """Per mode over every scene's answers (:func:`figures`)."""
    modes = sorted({m for s in scenes for m in s["modes"]})
    rows = {m: [r for s in scenes if m in s["modes"] for r in s["modes"][m]["answers"]] for m in modes}
    return {m: figures(rows[m]) for m in modes}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--out", default=str(ROOT / "results" / "box_bench.json"))
    ap.add_argument("--rendered", action="store_true", help="also boxes on depth rendered from the splat")
    args = ap.parse_args()
    torch.set_num_threads(1)
    scenes = []
    for path in args.runs:
        s = bench(path, args.rendered)
        s["uptime_load"] = os.getloadavg()
        scenes.append(s)
        for m, fig in s["modes"].items():
            sizes = " ".join(
                f"{k} {fig['box_iou_by_size'][k]['mean']:.2f} (n {fig['box_iou_by_size'][k]['n']})"
                for k in SIZES
            )
            print(
                f"{Path(path).name} {m:22s} box IoU {fig['box_iou']:.3f} right-track "
                f"{fig['box_iou_right_track']:.3f} centroid {fig['centroid_error_m']:.3f} m | {sizes} | "
                f"locate {fig['locate_ms_median']:.2f} ms, query {fig['query_ms_median']:.1f} ms"
            )
    write_json(
        Path(args.out),
        {
            "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
            "host": platform.node(),
            "threads": 1,
            "scenes": scenes,
            "summary": summary(scenes),
        },
    )
    print("wrote", args.out)


if __name__ == "__main__":
    main()
