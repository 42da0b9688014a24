"""NeRF-synthetic-format scenes: held-out PSNR, fit time and peak memory of ``saaf splat``'s fit.

Runs any NeRF-synthetic folder (``transforms_train.json`` + ``transforms_test.json``, RGBA images composited
on white; lego, chair, ...) given with ``--scene``, and an object-centric scene in the same format made here
(``--synthetic``): catalogue objects of ``saaf.scene.synth`` in a cluster, rendered with alpha from a camera
sphere's upper half (Blender's layout: 100 train views, held-out test views from other directions). Each
(scene, size, steps) runs in a fresh process (peak RSS is per process), one thread, with SplatConfig's
defaults (SH degree 0, at most 20k Gaussians, the 3DGS-style random initialisation in the scene box) plus
``--set`` overrides.

Run: ``.venv/bin/python benchmarks/nerf_bench.py [--scene PATH ...] [--synthetic] [--sizes 200 400]
[--steps 1000 3000]``; writes ``benchmarks/results/nerf_bench.json`` (rows are merged by scene, size,
steps and label, so runs can be split). Lego's best 10-minute setting (README, ``results/nerf_lego.json``):
``--scene lego --sizes 200 --steps 30000 --probe-every 400 --set sh_degree=3 time_budget_s=595
strategy.max_gaussians=40000 --label rb0_sh3_40k_t595 --out benchmarks/results/nerf_lego.json``.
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


def parse_set(items: list[str]) -> dict[str, object]:
    """``KEY=VALUE`` overrides of SplatConfig fields (``strategy.KEY`` for the strategy's), values as JSON
    (``sh_degree=3``, ``strategy.max_gaussians=40000``, ``densify=mcmc``, ``mcmc.cap_max=40000``)."""
    out: dict[str, object] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set {item!r}: expected KEY=VALUE")
        try:
            out[key.replace("-", "_")] = json.loads(value)
        except json.JSONDecodeError:
            out[key.replace("-", "_")] = value
    return out


def make_config(steps: int, seed: int, overrides: dict[str, object]):
    """SplatConfig's defaults (what ``saaf splat`` runs) with ``overrides``, no checkpoints; ``NAME.KEY``
    sets a field of the nested dataclass ``NAME`` (``strategy.max_gaussians``, ``mcmc.cap_max``)."""
    import dataclasses

    from saaf.splat.fit import SplatConfig

    base = SplatConfig(steps=steps, checkpoint_every=0, seed=seed)
    top = {k: v for k, v in overrides.items() if "." not in k}
    nested: dict[str, dict[str, object]] = {}
    for k, v in overrides.items():
        if "." in k:
            name, field = k.split(".", 1)
            nested.setdefault(name, {})[field] = v
    for name, fields in nested.items():
        inner = getattr(base, name, None)
        if not dataclasses.is_dataclass(inner):
            raise SystemExit(f"--set {name}.…: SplatConfig has no nested settings '{name}'")
        top[name] = dataclasses.replace(inner, **fields)
    return dataclasses.replace(base, **top)


def child(scene: str, size: int, steps: int, seed: int, opts: dict) -> dict:
    """One fit, in this (fresh) process; ``opts``: ``set`` (config overrides), ``probe_every`` (steps
    between held-out PSNR probes, 0 = none), ``probe_views`` (how many held-out views a probe renders),
    ``budget_s`` (end the fit at the first probe past this many fit seconds, 0 = none)."""
    from saaf import threads

    threads.apply(1)
    import torch

    from saaf.scene.load import SceneSpec
    from saaf.splat.cpu import load_extension
    from saaf.splat.fit import load_views, psnr, render_rgb

    load_extension()
    probe_scene = SceneSpec(Path(scene), downscale=1).load()
    native = probe_scene.frames[0].camera.width
    if native % size:
        raise SystemExit(f"{scene}: {native}-pixel images do not scale to {size} by an integer factor")
    sc = SceneSpec(Path(scene), downscale=native // size, background=(1.0, 1.0, 1.0)).load()
    train, test = sc.split()
    cfg = make_config(steps, seed, opts.get("set", {}))
    every, budget = int(opts.get("probe_every", 0)), float(opts.get("budget_s", 0))
    # A fixed subset of the held-out views, spread over the split, for the curve.
    picked = test[:: max(1, len(test) // max(1, int(opts.get("probe_views", len(test)))))]
    probe_views = load_views(sc, picked, sc.downscale) if every else []
    bg = torch.ones(1, 3)
    curve: list[dict] = []

    def probe(step: int, seconds: float, params: dict) -> bool:
        scores = [
            psnr(render_rgb(params, v.camera, cfg.sh_degree, bg, cfg.backend), v.image) for v in probe_views
        ]
        curve.append(
            {
                "step": step,
                "fit_s": round(seconds, 1),
                "cpu_s": round(time.process_time() - cpu0, 1),
                "psnr": round(float(np.mean(scores)), 3),
                "n_gaussians": len(params["means"]),
            }
        )
        print(json.dumps(curve[-1]), file=sys.stderr, flush=True)
        return budget > 0 and seconds >= budget

    from saaf.splat.fit import fit_scene

    load0 = os.getloadavg()
    cpu0 = time.process_time()
    t = time.perf_counter()
    _, m = fit_scene(sc, cfg, probe_at=range(every, steps + 1, every) if every else (), probe=probe)
    wall = time.perf_counter() - t
    return {
        "scene": str(scene),
        "size": size,
        "steps": m["steps"],
        "steps_planned": steps,
        "seed": seed,
        "label": opts.get("label", ""),
        "set": opts.get("set", {}),
        "sh_degree": cfg.sh_degree,
        "max_gaussians": cfg.strategy.max_gaussians,
        "train_views": len(train),
        "test_views": len(test),
        "test_psnr": m["test_psnr"],
        "train_psnr": m["train_psnr"],
        "n_gaussians": m["n_gaussians"],
        "init": m["init"],
        "wall_s": round(wall - m["probe_seconds"], 1),
        "fit_s": m["fit_seconds"],
        "probe_s": m["probe_seconds"],
        "cpu_s": round(time.process_time() - cpu0, 1),
        "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "load_avg_before": [round(x, 2) for x in load0],
        "load_avg_after": [round(x, 2) for x in os.getloadavg()],
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "probe_views": picked if every else [],
        "curve": curve,
        "torch": torch.__version__,
        "commit": _commit(),
    }


def cpu_name() -> str:
    """The CPU's model name and whether it has AVX2 (/proc/cpuinfo), else what platform knows."""
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor() or platform.machine()
    names = [ln.split(":", 1)[1].strip() for ln in info.splitlines() if ln.startswith("model name")]
    flags = next((ln for ln in info.splitlines() if ln.startswith("flags")), "").split()
    return (names[0] if names else platform.machine()) + (" AVX2" if "avx2" in flags else "")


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
    ap.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="SplatConfig overrides (sh_degree=3 strategy.max_gaussians=40000 random_background=true)",
    )
    ap.add_argument(
        "--label", default="", help="names the row (rows are merged by scene, size, steps, label)"
    )
    ap.add_argument(
        "--probe-every", type=int, default=0, help="held-out PSNR every N steps into the row's curve"
    )
    ap.add_argument("--probe-views", type=int, default=13, help="held-out views a probe renders (spread)")
    ap.add_argument("--budget-s", type=float, default=0, help="end a fit at the first probe past this time")
    ap.add_argument("--out", type=Path, default=OUT, help=f"results JSON, rows merged (default {OUT})")
    ap.add_argument(
        "--child", nargs=5, metavar=("SCENE", "SIZE", "STEPS", "SEED", "OPTS"), help=argparse.SUPPRESS
    )
    args = ap.parse_args()
    if args.child:
        scene, size, steps, seed, opts = args.child
        print(json.dumps(child(scene, int(size), int(steps), int(seed), json.loads(opts))))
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
    overrides = parse_set(args.set)
    make_config(1, 0, overrides)  # a bad key or value stops here, before any fit
    opts = {
        "set": overrides,
        "label": args.label,
        "probe_every": args.probe_every,
        "probe_views": args.probe_views,
        "budget_s": args.budget_s,
    }
    out = args.out
    result = json.loads(out.read_text()) if out.is_file() else {"rows": []}
    for scene in scenes:
        for size in args.sizes:
            for steps in args.steps:
                cmd = [sys.executable, __file__, "--child", scene, str(size), str(steps), str(args.seed)]
                # No progress bar: the curve's probes (stderr) are what this log is for.
                env = {**os.environ, "TQDM_DISABLE": "1"}
                proc = subprocess.run([*cmd, json.dumps(opts)], stdout=subprocess.PIPE, text=True, env=env)
                if proc.returncode != 0:
                    raise SystemExit(f"{scene} {size} {steps}: the fit failed (its stderr is above)")
                row = json.loads(proc.stdout.strip().splitlines()[-1])
                row["scene_name"] = (
                    "synthetic objects (made here)" if scene == str(SYNTH_DIR) else Path(scene).name
                )

                def key(r: dict) -> tuple:
                    return (
                        r["scene_name"],
                        r["size"],
                        r.get("steps_planned", r["steps"]),
                        r["seed"],
                        r.get("label", ""),
                    )

                result["rows"] = [r for r in result["rows"] if key(r) != key(row)]
                result["rows"].append(row)
                print(json.dumps({k: v for k, v in row.items() if k != "curve"}), flush=True)
                result["machine"] = {
                    "cpu": cpu_name(),
                    "cores": os.cpu_count(),
                    "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                }
                result["what"] = (
                    "saaf splat fit of NeRF-synthetic-format scenes with SplatConfig's defaults plus each"
                    " row's 'set' overrides, white background, 1 thread (saaf's policy); PSNR over the"
                    " held-out views (the test split, or every 8th view where the scene has none: lego);"
                    " wall_s and the curve's fit_s exclude the curve's probes"
                )
                out.parent.mkdir(parents=True, exist_ok=True)
                out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
