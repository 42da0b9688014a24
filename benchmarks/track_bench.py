"""Offline tracker on the built-in synthetic scene and two other seeds: the issue's checks and timings.

Writes benchmarks/results/track_bench.json. Run: ``.venv/bin/python benchmarks/track_bench.py``.
The seeded scenes are synthesised into a temporary folder; the tracker reads RGB, depth and cameras only,
the ground-truth instance maps are read afterwards by ``saaf.track.metrics`` for the scores.
"""

from __future__ import annotations

import json
import os
import platform
import tempfile
import time
from pathlib import Path

import torch

from saaf.scene.load import load_scene
from saaf.scene.synth import builtin_scene, synthesize
from saaf.track.metrics import format_table
from saaf.track.tracker import TrackConfig, track_scene

SEEDS = [1, 2]
# new_track_iou is the paper's threshold; swept on the same scenes to choose the default.
SWEEP = [0.1, 0.2, 0.3, 0.5]


def _case(name: str, root: Path) -> dict:
    scene = load_scene(root)
    cfg = TrackConfig()
    t0 = time.perf_counter()
    ts, summary = track_scene(scene, cfg, progress=False)
    seconds = time.perf_counter() - t0
    m = ts.metrics
    obj = m["summary"]["object"]
    print(f"== {name}: {seconds:.1f} s for {len(ts.frames)} frames")
    print(format_table(m))
    return {
        "case": name,
        "frames": len(ts.frames),
        "size": [scene.frames[0].camera.width, scene.frames[0].camera.height],
        "seconds": round(seconds, 2),
        "seconds_per_frame": round(seconds / len(ts.frames), 3),
        "tracks": len(ts.tracks),
        "checks": {
            "objects_with_exactly_one_track": f"{obj['exactly_one_track']}/{obj['eligible']}",
            "mean_object_iou": round(obj["mean_iou"], 4),
            "mean_object_iou_ge_0.85": obj["mean_iou"] >= 0.85,
            "spurious_tracks": m["summary"]["spurious_tracks"],
        },
        "summary": m["summary"],
        "instances": [
            {k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()} for r in m["instances"]
        ],
        "loop": {k: v for k, v in summary.items() if k != "seconds"},
    }


def _sweep(scenes: dict[str, Path]) -> list[dict]:
    rows = []
    for thr in SWEEP:
        per = {}
        for name, root in scenes.items():
            ts, _ = track_scene(load_scene(root), TrackConfig(new_track_iou=thr), progress=False)
            s = ts.metrics["summary"]
            per[name] = {
                "objects_exactly_one": f"{s['object']['exactly_one_track']}/{s['object']['eligible']}",
                "mean_object_iou": round(s["object"]["mean_iou"], 4),
                "tracks": s["tracks"],
                "duplicates": s["duplicate_tracks"],
            }
        print(f"new_track_iou {thr}: {per}")
        rows.append({"new_track_iou": thr, "scenes": per})
    return rows


def main() -> None:
    torch.set_num_threads(1)
    results = [_case("builtin (seed 0, 7 objects)", builtin_scene())]
    with tempfile.TemporaryDirectory() as tmp:
        scenes = {"builtin": builtin_scene()}
        for seed in SEEDS:
            scenes[f"seed {seed}"] = synthesize(Path(tmp) / f"seed{seed}", seed=seed, progress=False)
            results.append(_case(f"seed {seed}", scenes[f"seed {seed}"]))
        sweep = _sweep(scenes)
    out = {
        "benchmark": "track (offline backend)",
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs (shared)",
        "date": time.strftime("%Y-%m-%d"),
        "config": "TrackConfig() defaults",
        "results": results,
        "new_track_iou_sweep": sweep,
    }
    path = Path(__file__).parent / "results" / "track_bench.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
