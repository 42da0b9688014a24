"""Offline tracker on synthetic scenes with background as instances and as id 0, and on scenes with more,
smaller objects: the checks of issues 11 and 17 and timings.

Writes benchmarks/results/track_bench.json. Run: ``.venv/bin/python benchmarks/track_bench.py``
(``--scenes DIR`` keeps the synthesised scenes there and reuses them on the next run; ``--only NAME``
runs the named cases). ``--suite DIR`` instead tracks every scene folder in DIR (the scenes
``benchmarks/suite_bench.py`` made under ``WORK/scenes``) and writes
benchmarks/results/track_bench_suite.json, with background surfaces -> tracks per scene
(``saaf.tracks.metrics.surface_metrics``: the ground truth's background split into planes). The
tracker reads RGB, depth and cameras only; the ground-truth instance maps are read afterwards by
``saaf.tracks.metrics`` for the scores. Eligible objects cover >= 150 px at 320x240 in >= 3 tracked views
(``saaf.tracks.metrics.MIN_OBJECT_FRAC``); with background as id 0 a track on the background is spurious
unless the tracker marked it background.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from saaf.io import write_json
from saaf.scene.load import load_scene
from saaf.scene.synth import builtin_scene, synthesize
from saaf.tracks.config import TracksConfig
from saaf.tracks.metrics import format_table, surface_metrics, track_metrics
from saaf.tracks.stage import track_scene
from saaf.tracks.trackset import TrackSet

APPLES = ["red_apple", "green_apple", "red_mug", "blue_mug", "lemon", "bread", "duck"]
SIXTEEN = [
    "red_apple",
    "green_apple",
    "lemon",
    "bread",
    "red_mug",
    "blue_mug",
    "white_mug",
    "duck",
    "soccer_ball",
    "tennis_ball",
    "basketball",
    "red_ball",
    "water_bottle",
    "wine_bottle",
    "red_can",
    "blue_can",
]
# name -> synthesize() arguments (None: the built-in scene). Background "zero" writes table, floor and
# walls as id 0 with no instance entry, as scenes made by other tools are.
CASES: dict[str, dict[str, Any] | None] = {
    "builtin": None,
    "seed 1": {"seed": 1},
    "seed 2": {"seed": 2},
    "bg0 seed 0": {"seed": 0, "background": "zero"},
    "bg0 seed 1": {"seed": 1, "background": "zero"},
    "bg0 seed 3": {"seed": 3, "background": "zero"},
    "bg0 apples+mugs": {"seed": 5, "objects": APPLES, "background": "zero"},
    "bg0 16 objects": {"seed": 5, "objects": SIXTEEN, "background": "zero"},
    # Five of ten objects shrunk to a 6 cm largest face: ~150-300 px at 320x240, the small objects.
    "bg0 10 objects, 5 small": {
        "seed": 12,
        "count": 10,
        "small": 5,
        "small_size": 0.06,
        "extended": True,
        "background": "zero",
    },
    # Objects packed touching and hiding each other, other table/floor/wall textures and light.
    "bg0 12 objects clutter": {
        "seed": 21,
        "count": 12,
        "layout": "clutter",
        "style": "varied",
        "background": "zero",
    },
    # The 30-object room (issue 23) at the size it was made at before, and at the room's default now.
    "room seed 0 320x240": {"seed": 0, "layout": "room", "views": 96, "size": (320, 240)},
    "room seed 1 320x240": {"seed": 1, "layout": "room", "views": 96, "size": (320, 240)},
    "room seed 0 640x480": {"seed": 0, "layout": "room", "views": 96, "size": (640, 480)},
    "room seed 1 640x480": {"seed": 1, "layout": "room", "views": 96, "size": (640, 480)},
}
# Object size bins (median visible px over the views an object shows in, at the scene's own size).
SIZE_BINS = (0, 150, 300, 600, 1200, 2400, 4800, 10**9)


def _load() -> float | None:
    """The 1-minute load average (the machine is shared: timings depend on it)."""
    try:
        return os.getloadavg()[0]
    except OSError:
        return None


def _scene(name: str, scenes_dir: Path) -> Path:
    args = CASES[name]
    if args is None:
        return builtin_scene()
    root = scenes_dir / name.replace(" ", "_").replace(",", "").replace("+", "_")
    if not (root / "scene.json").is_file():
        synthesize(root, progress=False, **args)
    return root


def _case(name: str, root: Path) -> dict:
    scene = load_scene(root)
    load_before = _load()
    t0 = time.perf_counter()
    ts, summary = track_scene(scene, TracksConfig(), progress=False)
    seconds = time.perf_counter() - t0
    m = ts.metrics
    s = m["summary"]
    obj = s["object"]
    # The smallest eligible object: its median visible area (px) over the tracked views where it shows.
    hw = scene.frames[0].camera.width * scene.frames[0].camera.height
    sizes: dict[int, list[int]] = {}
    for f in ts.frames:
        ids, counts = np.unique(scene.load_instance(f), return_counts=True)
        for i, c in zip(ids, counts, strict=True):
            sizes.setdefault(int(i), []).append(int(c))
    rows = [r for r in m["instances"] if r["kind"] == "object" and r["eligible"]]
    smallest = min(rows, key=lambda r: np.median(sizes[r["gt_id"]])) if rows else None
    by_size = _by_size(m, rows, sizes)
    print(f"== {name}: {seconds:.1f} s for {len(ts.frames)} frames (load {load_before})")
    print(format_table(m))
    print(json.dumps({k: v for k, v in by_size.items() if k != "objects"}))
    return {
        "case": name,
        "synth": CASES[name] or "builtin_scene()",
        "frames": len(ts.frames),
        "size": [scene.frames[0].camera.width, scene.frames[0].camera.height],
        "seconds": round(seconds, 2),
        "seconds_per_frame": round(seconds / len(ts.frames), 3),
        "load_average_at_start": load_before,
        "checks": {
            "objects_with_exactly_one_track": f"{obj['exactly_one_track']}/{obj['eligible']}",
            "mean_object_iou": round(obj["mean_iou"], 4),
            "id_switches": obj["id_switches"],
            "spurious_tracks": s["spurious_tracks"],
            "background_tracks": s["background_tracks"],
            "background_tracks_on_objects": s["background_tracks_on_objects"],
            "object_tracks_on_background": s["object_tracks_on_background"],
            "tracks": s["tracks"],
            "smallest_eligible_object": None
            if smallest is None
            else {
                "label": smallest["label"],
                "median_px": int(np.median(sizes[smallest["gt_id"]])),
                "median_px_at_320x240": int(np.median(sizes[smallest["gt_id"]]) * 320 * 240 / hw),
                "own_track": smallest["tracks"] == 1,
                "iou": round(smallest["iou"], 4),
            },
        },
        "by_object_size": by_size,
        "summary": s,
        "instances": [
            {k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()} for r in m["instances"]
        ],
        "loop": {k: v for k, v in summary.items() if k != "seconds"},
    }


def _by_size(m: dict, rows: list[dict], sizes: dict[int, list[int]]) -> dict:
    """Eligible objects per size bin: with a track of their own, split (several tracks), merged into
    another object's track (the pairs listed), or lost to a background track / untracked; and the
    smallest object size (median px) from which on every object has a track of its own."""
    owner = m["track_major"]
    label = {r["gt_id"]: r["label"] for r in m["instances"]}
    per: list[dict] = []
    for r in rows:
        px = int(np.median(sizes[r["gt_id"]]))
        t = r["majority_track"]
        if r["tracks"] == 1 and t:
            state = "own"
        elif r["tracks"] > 1:
            state = "split"
        elif t and owner.get(t) in label and owner[t] != r["gt_id"]:
            other = [x for x in rows if x["gt_id"] == owner[t]]
            state = "merged" if other else "lost"
        else:
            state = "lost"
        per.append(
            {
                "label": r["label"],
                "gt_id": r["gt_id"],
                "median_px": px,
                "state": state,
                "with": label.get(owner.get(t)) if state == "merged" else None,
            }
        )
    bins = []
    for lo, hi in zip(SIZE_BINS[:-1], SIZE_BINS[1:], strict=True):
        sel = [p for p in per if lo <= p["median_px"] < hi]
        if sel:
            counts = {k: sum(p["state"] == k for p in sel) for k in ("own", "split", "merged", "lost")}
            bins.append({"px": f"{lo}-{hi}" if hi < 10**9 else f">={lo}", "objects": len(sel), **counts})
    failed = [p["median_px"] for p in per if p["state"] != "own"]
    resolved = [
        p["median_px"] for p in per if p["state"] == "own" and p["median_px"] > max(failed, default=-1)
    ]
    return {
        "bins": bins,
        "merged_pairs": sorted(
            {tuple(sorted((p["label"], p["with"]))) for p in per if p["state"] == "merged"}
        ),
        "split_objects": [p["label"] for p in per if p["state"] == "split"],
        "lost_objects": [p["label"] for p in per if p["state"] == "lost"],
        "all_resolved_from_px": min(resolved) if resolved else None,
        "objects": sorted(per, key=lambda p: p["median_px"]),
    }


def _suite_case(root: Path, run: Path | None = None) -> dict:
    """One suite scene: the object checks and background surfaces -> tracks, of tracks made now or of
    those a fitted ``run`` folder holds (``RUN/tracks``)."""
    scene = load_scene(root)
    load_before = _load()
    t0 = time.perf_counter()
    if run is None:
        ts, summary = track_scene(scene, TracksConfig(), progress=False)
    else:
        ts = TrackSet.load(run / "tracks")
        ts.metrics = track_metrics(ts, scene)
        summary = {}  # the loop counts of a past run are in its stage manifest, not needed here
    seconds = time.perf_counter() - t0
    s = ts.metrics["summary"]
    obj = s["object"]
    surf = surface_metrics(ts, scene)
    sizes = [r for r in ts.metrics["instances"] if r["kind"] == "object" and r["eligible"]]
    bad = [r["label"] for r in sizes if not (r["tracks"] == 1 and r["majority_track"])]
    out = {
        "scene": root.name,
        "background": "instances" if any(i.kind == "background" for i in scene.instances) else "id 0",
        "frames": len(ts.frames),
        "tracks_from": str(run / "tracks") if run is not None else "tracked now",
        "seconds": round(seconds, 2),
        "load_average_at_start": load_before,
        "objects_with_exactly_one_track": f"{obj['exactly_one_track']}/{obj['eligible']}",
        "objects_without_exactly_one_track": bad,
        "id_switches": obj["id_switches"],
        "spurious_tracks": s["spurious_tracks"],
        "duplicate_object_tracks": s["duplicate_tracks"]["object"],
        "object_tracks_on_background": s["object_tracks_on_background"],
        "background_tracks_on_objects": s["background_tracks_on_objects"],
        "background_tracks": s["background_tracks"],
        "tracks": s["tracks"],
        "surfaces_with_exactly_one_track": f"{surf['summary']['with_exactly_one_track']}"
        f"/{surf['summary']['surfaces']}",
        "tracks_on_surfaces": surf["summary"]["tracks_on_surfaces"],
        "surfaces": surf["surfaces"],
        "loop": {k: v for k, v in summary.items() if k != "seconds"},
    }
    print(
        f"== {root.name}: {seconds:.1f} s (load {load_before}); objects "
        f"{out['objects_with_exactly_one_track']} {bad}, switches {out['id_switches']}, "
        f"spurious {out['spurious_tracks']}, surfaces {out['surfaces_with_exactly_one_track']} "
        f"({out['tracks_on_surfaces']} tracks)"
    )
    return out


def suite(directory: Path, out_path: Path, runs: Path | None = None) -> None:
    roots = sorted(p for p in directory.iterdir() if (p / "scene.json").is_file())
    if not roots:
        raise SystemExit(f"error: no scene folders (with scene.json) in {directory}")
    if runs is None:
        results = [_suite_case(r) for r in roots]
    else:  # the tracks of fitted runs (suite_bench names them SCENE_fast / SCENE_full)
        pairs = [(r, runs / f"{r.name}_{runs_preset}") for r in roots for runs_preset in ("fast", "full")]
        results = [_suite_case(r, run) for r, run in pairs if (run / "tracks" / "tracks.json").is_file()]

    def frac(key: str) -> str:
        parts = [r[key].split("/") for r in results]
        return f"{sum(int(a) for a, _ in parts)}/{sum(int(b) for _, b in parts)}"

    out = {
        "benchmark": "track on the scene suite (offline backend, no weights, no ground truth)",
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs (shared), one torch thread",
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "config": "TracksConfig() defaults",
        "scenes_from": str(directory),
        "tracks": "tracked now" if runs is None else f"read from the runs in {runs}",
        "totals": {
            "scenes": len(results),
            "objects_with_exactly_one_track": frac("objects_with_exactly_one_track"),
            "id_switches": sum(r["id_switches"] for r in results),
            "spurious_tracks": sum(r["spurious_tracks"] for r in results),
            "duplicate_object_tracks": sum(r["duplicate_object_tracks"] for r in results),
            "surfaces_with_exactly_one_track": frac("surfaces_with_exactly_one_track"),
            "tracks_on_surfaces": sum(r["tracks_on_surfaces"] for r in results),
            "mean_seconds_per_scene": round(float(np.mean([r["seconds"] for r in results])), 2),
        },
        "results": results,
    }
    write_json(out_path, out)
    print(json.dumps(out["totals"], indent=2))
    print(f"wrote {out_path}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", type=Path, default=None, help="keep and reuse synthesised scenes here")
    ap.add_argument("--suite", type=Path, default=None, help="track the suite's scene folders in DIR")
    ap.add_argument(
        "--runs", type=Path, default=None, help="with --suite: score the tracks of the fitted runs in DIR"
    )
    ap.add_argument("--only", nargs="*", default=None, help="case names to run (default: all)")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "track_bench.json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.suite is not None:
        default = Path(__file__).parent / "results" / "track_bench.json"
        out = args.out if args.out != default else default.with_name("track_bench_suite.json")
        suite(args.suite, out, args.runs)
        return
    names = args.only or list(CASES)
    unknown = [n for n in names if n not in CASES]
    if unknown:
        raise SystemExit(f"error: unknown cases {unknown}; known: {list(CASES)}")
    with tempfile.TemporaryDirectory() as tmp:
        scenes_dir = args.scenes or Path(tmp)
        results = [_case(n, _scene(n, scenes_dir)) for n in names]
    bg0 = [r for r in results if r["case"].startswith("bg0")]
    objs = [r["summary"]["object"] for r in results]
    out = {
        "benchmark": "track (offline backend, no weights, no ground truth)",
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs (shared), one torch thread",
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "config": "TracksConfig() defaults",
        "totals": {
            "objects_with_exactly_one_track": f"{sum(o['exactly_one_track'] for o in objs)}"
            f"/{sum(o['eligible'] for o in objs)}",
            "mean_object_iou": round(float(np.mean([r["checks"]["mean_object_iou"] for r in results])), 4),
            "id_switches": sum(r["checks"]["id_switches"] for r in results),
            "spurious_tracks": sum(r["checks"]["spurious_tracks"] for r in results),
            "background_tracks_per_bg0_scene": [r["checks"]["background_tracks"] for r in bg0],
            "object_tracks_on_background": sum(r["checks"]["object_tracks_on_background"] for r in results),
            "background_tracks_on_objects": sum(r["checks"]["background_tracks_on_objects"] for r in results),
            "mean_seconds_per_scene": round(float(np.mean([r["seconds"] for r in results])), 2),
        },
        "results": results,
    }
    write_json(args.out, out)
    print(json.dumps(out["totals"], indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
