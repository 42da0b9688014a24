"""SAM2 tracking cost per frame on this CPU with the tiny random test model (``save_random_sam2``, 128 px).

Random weights make the masks meaningless, so two settings are timed: the defaults (``Sam2Config()``: a
random model's predicted IoU rarely reaches ``pred_iou_thresh``, so this is the cost of decoding the whole
prompt grid) and ``--loose`` (every mask accepted: the caps, ``max_proposals`` and the prompts decoded
before it is reached, bound the work, and propagation grows with the tracks started). One thread; the
first ``--frames`` train views of the scene (default: the built-in scene, 320x240, with depth).

Run: ``.venv/bin/python benchmarks/sam2_bench.py [--frames 4] [--loose] [--scene DIR]``. Prints one JSON
line and writes ``benchmarks/results/sam2_bench.json`` (one entry per setting, the load beside it).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path

OUT = Path(__file__).parent / "results" / "sam2_bench.json"


def measure(scene_dir: Path, n_frames: int, loose: bool) -> dict:
    import torch

    from saaf.errors import SaafError
    from saaf.scene.load import SceneSpec
    from saaf.tracks.base import FrameData
    from saaf.tracks.config import TracksConfig
    from saaf.tracks.geometry import camera_order
    from saaf.tracks.loop import merge_and_filter, track_frames
    from saaf.tracks.sam2 import Sam2Backend, Sam2Config, save_random_sam2

    torch.set_num_threads(1)
    scene = SceneSpec(scene_dir).load()
    train = scene.split()[0][:n_frames]
    frames = FrameData(scene, scene.load_depth if scene.has_depth else None)
    with tempfile.TemporaryDirectory() as tmp:
        s2 = Sam2Config(model=str(save_random_sam2(Path(tmp) / "sam2", seed=0)))
        if loose:
            s2 = replace(s2, pred_iou_thresh=-1e9)
        cfg = TracksConfig(backend="sam2", sam2=s2)
        backend = Sam2Backend.from_config(cfg.sam2, frames, None)
    seg, prop = backend.segmenter, backend.propagator
    seconds: dict[str, list[float]] = {"proposals": [], "propagation": []}
    decoded: list[int] = []
    propose, propagate = seg._propose, prop._propagate

    def timed(kind, fn):
        def run(*args, **kwargs):
            t = time.perf_counter()
            out = fn(*args, **kwargs)
            seconds[kind].append(time.perf_counter() - t)
            if kind == "proposals":
                decoded.append(seg.decoded)
            return out

        return run

    seg._propose, prop._propagate = timed("proposals", propose), timed("propagation", propagate)
    order = camera_order(frames, train)
    t0 = time.perf_counter()
    try:
        raw, summary = track_frames(order, frames, seg, prop, cfg, progress=False)
        _, post = merge_and_filter(raw, frames if scene.has_depth else None, order, cfg)
    except SaafError as e:  # no mask kept in any frame
        summary, post = {"new": 0, "note": str(e)}, {"tracks": 0}
    total = time.perf_counter() - t0

    def mean(xs: list[float]) -> float:
        return round(sum(xs) / len(xs), 2) if xs else 0.0

    return {
        "setting": "loose (pred_iou_thresh -1e9)" if loose else "defaults",
        "frames": len(order),
        "tracking_s_per_frame": round(total / len(order), 2),
        "proposals_s_per_frame": mean(seconds["proposals"]),
        "propagation_s_per_frame": mean(seconds["propagation"]),
        "prompts_decoded": decoded,
        "tracks_started": summary.get("new", 0),
        "tracks_after_merge": post["tracks"],
        **({"note": summary["note"]} if "note" in summary else {}),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--out", type=Path, default=OUT, help=f"results JSON, rows appended (default {OUT})")
    ap.add_argument("--loose", action="store_true")
    ap.add_argument("--scene", type=Path, default=None, help="scene folder (default: the built-in scene)")
    args = ap.parse_args()
    if args.scene is None:
        from saaf.scene.synth import builtin_scene

        args.scene = builtin_scene()
    before = os.getloadavg()[0]
    res = measure(args.scene, args.frames, args.loose)
    res["load_before_after"] = [round(before, 1), round(os.getloadavg()[0], 1)]
    res["date"] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    print(json.dumps(res))
    old = json.loads(args.out.read_text()) if args.out.is_file() else []
    key = (res["setting"], res["frames"])
    rows = [r for r in old if (r["setting"], r["frames"]) != key] + [res]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
