"""Time the synthesis of the built-in scene and of larger variants, and check their consistency.

Writes benchmarks/results/synth_bench.json. Run: ``.venv/bin/python benchmarks/synth_bench.py``.
Each case is synthesised into a temporary folder (never the cache), then validated with
``saaf.scene.check.check_scene`` (reprojection consistency of depth + instance ids between neighbours).
"""

from __future__ import annotations

import json
import os
import platform
import tempfile
import time
from pathlib import Path

from saaf.scene.check import check_scene
from saaf.scene.load import load_scene
from saaf.scene.synth import BUILTIN_OBJECTS, synthesize
from saaf.scene.synth.assets import robosuite_assets

CASES = [
    {"name": "builtin (7 objects, 24 views, 320x240, 2x)", "seed": 0, "objects": BUILTIN_OBJECTS},
    {"name": "seed 7 (drawn objects, 24 views, 320x240, 2x)", "seed": 7, "objects": None},
    {"name": "builtin at 640x480, 2x", "seed": 0, "objects": BUILTIN_OBJECTS, "size": (640, 480)},
]


def main() -> None:
    results = []
    for case in CASES:
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "scene"
            t0 = time.perf_counter()
            synthesize(
                out,
                seed=case["seed"],
                objects=case["objects"],
                size=case.get("size", (320, 240)),
                progress=False,
            )
            seconds = time.perf_counter() - t0
            report = check_scene(load_scene(out))
            meta = json.loads((out / "scene.json").read_text())
            results.append(
                {
                    "case": case["name"],
                    "seconds": round(seconds, 2),
                    "seconds_per_view": round(seconds / 24, 3),
                    "objects": meta["synth"]["objects"],
                    "reprojection_consistency": round(report.consistency, 4),
                    "checked_pixels": report.checked_pixels,
                }
            )
            print(f"{case['name']}: {seconds:.1f} s, consistency {report.consistency:.4f}")
    out = {
        "benchmark": "synth",
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs (shared)",
        "date": time.strftime("%Y-%m-%d"),
        "assets": "robosuite" if robosuite_assets() is not None else "procedural stand-ins",
        "results": results,
    }
    path = Path(__file__).parent / "results" / "synth_bench.json"
    path.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
