"""NeRF-synthetic-format scenes: held-out PSNR, fit time and peak memory of ``saaf splat``'s fit.

Runs any NeRF-synthetic folder (``transforms_train.json`` + ``transforms_test.json``, RGBA images composited
on white; lego, chair, ...) given with ``--scene``, and an object-centric scene in the same format made here
(``--synthetic``): catalogue objects of ``saaf.scene.synth`` in a cluster, rendered with alpha from a camera
sphere's upper half (Blender's layout: 100 train views, held-out test views from other directions). Each
(scene, size, steps) runs in a fresh process (peak RSS is per process), one thread, SH degree 0 and at most
20k Gaussians, from the 3DGS-style random initialisation in the scene box (``SplatConfig.random_init``).

Run: ``.venv/bin/python benchmarks/nerf_bench.py [--scene PATH ...] [--synthetic] [--sizes 200 400]
[--steps 1000 3000]``; writes ``benchmarks/results/nerf_bench.json`` (rows are merged by scene, size and
steps, so runs can be split).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

OUT = Path(__file__).parent / "results" / "nerf_bench.json"
SYNTH_DIR = Path(os.environ.get("SAAF_CACHE", Path.home() / ".cache" / "saaf")) / "nerf_synthetic_objects"
SYNTH_OBJECTS = ["red_mug", "duck", "lemon", "bread", "green_apple", "soccer_ball", "blue_mug"]
SYNTH_SIZE = 400  # native width and height of the synthetic scene (like lego's 800 at half)
ANGLE_X = 0.6911112  # lego's camera_angle_x


def fibonacci_hemisphere(n: int, offset: float) -> np.ndarray:
    """``n`` unit directions spread over the upper half sphere (z >= 0.1), shifted by ``offset`` turns."""
    k = np.arange(n) + 0.5
    z = 0.1 + 0.85 * k / n
    phi = 2 * math.pi * (k * 0.6180339887 + offset)
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def make_synthetic(root: Path, n_train: int = 100, n_test: int = 20, seed: int = 0) -> Path:
    """Write the object-centric NeRF-synthetic-format scene (once; kept in the cache)."""
    from saaf.io import write_png
    from saaf.scene.camera import Camera, look_at_gl
    from saaf.scene.synth.catalogue import build_shapes, resolve
    from saaf.scene.synth.render import Light, World

    if (root / "transforms_test.json").is_file():
        return root
    tmp = root.with_name(root.name + ".tmp")
    rng = np.random.default_rng(seed)
    shapes = build_shapes(resolve(SYNTH_OBJECTS, rng), rng)
    s = SYNTH_SIZE
    f = 0.5 * s / math.tan(0.5 * ANGLE_X)
    K = Camera.intrinsics(f, f, s / 2, s / 2)
    target = np.array([0.0, 0.0, 0.06])
    radius = 0.75
    with World() as world:
        # A compact cluster on a ring around one object, like one composite model at the origin.
        for i, shape in enumerate(shapes):
            a = 2 * math.pi * i / (len(shapes) - 1)
            pos = (0.0, 0.0, 0.0) if i == 0 else (0.13 * math.cos(a), 0.13 * math.sin(a), 0.0)
            world.add(shape, pos, yaw=float(rng.uniform(0, 2 * math.pi)))
        light = Light(direction=(0.4, -0.5, 1.0), shadow=False)
        for split, n, offset in (("train", n_train, 0.0), ("test", n_test, 0.37)):
            (tmp / split).mkdir(parents=True, exist_ok=True)
            frames = []
            for i, d in enumerate(fibonacci_hemisphere(n, offset)):
                c2w = look_at_gl(target + radius * d, target)
                cam = Camera.from_c2w_gl(c2w, K, s, s)
                # Alpha is the covered fraction of 3x3 samples per pixel; colour their average over the hits.
                k = 3
                rgb, _, body = world._render(cam.scaled(k), light)
                hit = (body >= 0).reshape(s, k, s, k).astype(np.float64)
                cov = hit.mean(axis=(1, 3))
                col = (rgb.reshape(s, k, s, k, 3) * hit[..., None]).sum(axis=(1, 3)) / np.maximum(
                    hit.sum(axis=(1, 3)), 1
                )[..., None]
                rgba = np.concatenate([col, 255 * cov[..., None]], axis=-1)
                write_png(tmp / split / f"r_{i}.png", np.clip(np.round(rgba), 0, 255).astype(np.uint8))
                frames.append({"file_path": f"./{split}/r_{i}", "transform_matrix": c2w.tolist()})
            (tmp / f"transforms_{split}.json").write_text(
                json.dumps({"camera_angle_x": ANGLE_X, "frames": frames}, indent=1)
            )
    if root.exists():
        import shutil

        shutil.rmtree(root)
    tmp.rename(root)
    return root


def child(scene: str, size: int, steps: int, seed: int) -> dict:
    """One fit, in this (fresh) process."""
    from saaf import threads

    threads.apply(1)
    import torch

    from saaf.scene.load import SceneSpec
    from saaf.splat.cpu import load_extension
    from saaf.splat.fit import SplatConfig, fit_scene
    from saaf.splat.strategy import DefaultStrategy

    load_extension()
    probe = SceneSpec(Path(scene), downscale=1).load()
    native = probe.frames[0].camera.width
    if native % size:
        raise SystemExit(f"{scene}: {native}-pixel images do not scale to {size} by an integer factor")
    sc = SceneSpec(Path(scene), downscale=native // size, background=(1.0, 1.0, 1.0)).load()
    train, test = sc.split()
    cfg = SplatConfig(
        steps=steps,
        init_points=15_000,
        sh_degree=0,
        checkpoint_every=0,
        seed=seed,
        strategy=DefaultStrategy(refine_start_iter=300, refine_stop_iter=0, max_gaussians=20_000),
    )
    load0 = os.getloadavg()
    cpu0 = time.process_time()
    t = time.perf_counter()
    _, m = fit_scene(sc, cfg)
    return {
        "scene": str(scene),
        "size": size,
        "steps": steps,
        "seed": seed,
        "train_views": len(train),
        "test_views": len(test),
        "test_psnr": m["test_psnr"],
        "train_psnr": m["train_psnr"],
        "n_gaussians": m["n_gaussians"],
        "init": m["init"],
        "wall_s": round(time.perf_counter() - t, 1),
        "cpu_s": round(time.process_time() - cpu0, 1),
        "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "load_avg_before": [round(x, 2) for x in load0],
        "load_avg_after": [round(x, 2) for x in os.getloadavg()],
        "torch": torch.__version__,
        "commit": _commit(),
    }


def _commit() -> str:
    """The checkout's commit ("+dirty" when src/saaf/splat differs from it): which code a row measured."""
    root = Path(__file__).resolve().parents[1]
    git = ["git", "-C", str(root)]
    head = subprocess.run([*git, "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    dirty = subprocess.run([*git, "diff", "--quiet", "HEAD", "--", "src/saaf/splat"]).returncode != 0
    head = head.stdout.strip()
    return (head or "unknown") + ("+dirty" if dirty else "")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument(
        "--scene", nargs="*", default=[], help="NeRF-synthetic folders (e.g. nerf_synthetic/lego)"
    )
    ap.add_argument("--synthetic", action="store_true", help="also the object-centric scene made here")
    ap.add_argument("--sizes", nargs="+", type=int, default=[200])
    ap.add_argument("--steps", nargs="+", type=int, default=[1000])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=OUT, help=f"results JSON, rows merged (default {OUT})")
    ap.add_argument("--child", nargs=4, metavar=("SCENE", "SIZE", "STEPS", "SEED"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        scene, size, steps, seed = args.child
        print(json.dumps(child(scene, int(size), int(steps), int(seed))))
        return
    scenes = [str(Path(s).resolve()) for s in args.scene]
    for s in scenes:
        if not (Path(s) / "transforms_train.json").is_file():
            raise SystemExit(f"{s}: not a NeRF-synthetic folder (no transforms_train.json)")
    if args.synthetic:
        print(f"writing the synthetic object scene into {SYNTH_DIR} (once)", file=sys.stderr, flush=True)
        scenes.append(str(make_synthetic(SYNTH_DIR)))
    if not scenes:
        raise SystemExit("nothing to run: give --scene PATH (a NeRF-synthetic folder) and/or --synthetic")
    out = args.out
    result = json.loads(out.read_text()) if out.is_file() else {"rows": []}
    for scene in scenes:
        for size in args.sizes:
            for steps in args.steps:
                cmd = [sys.executable, __file__, "--child", scene, str(size), str(steps), str(args.seed)]
                proc = subprocess.run(cmd, capture_output=True, text=True)
                if proc.returncode != 0:
                    raise SystemExit(f"{scene} {size} {steps}: {proc.stderr.strip()[-2000:]}")
                row = json.loads(proc.stdout.strip().splitlines()[-1])
                row["scene_name"] = (
                    "synthetic objects (made here)" if scene == str(SYNTH_DIR) else Path(scene).name
                )
                key = (row["scene_name"], size, steps, args.seed)
                result["rows"] = [
                    r for r in result["rows"] if (r["scene_name"], r["size"], r["steps"], r["seed"]) != key
                ]
                result["rows"].append(row)
                print(json.dumps(row), flush=True)
                result["machine"] = {
                    "cpu": platform.processor() or platform.machine(),
                    "cores": os.cpu_count(),
                    "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                }
                result["what"] = (
                    "saaf splat fit of NeRF-synthetic-format scenes: SH 0, <= 20k Gaussians, random init in "
                    "the scene box, white background, 1 thread; PSNR over the held-out (test split) views"
                )
                out.parent.mkdir(parents=True, exist_ok=True)
                out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
