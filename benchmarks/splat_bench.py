"""Rasterizer speed (torch reference vs the C++ kernel), one training step per op, and a fit of the
built-in scene.

Run: ``.venv/bin/python benchmarks/splat_bench.py [--only raster|step|fit] [--fit-threads 1]
[--gaussians RUN/splat]``, or ``--stage fast|full SEED TAG`` for one splat stage with a preset's settings
(appended to the ``stage`` rows), or ``--determinism fast|full SEED [--scene PATH]`` for the same stage in
three fresh processes (1, 1 and 2 threads) with a digest of the fitted Gaussians (``determinism`` runs).
Writes ``benchmarks/results/splat_bench.json``.

``step`` times each part of one training step of the built-in scene at 1 thread (activations, projection,
SH, binning + compositing forward, loss, each backward, Adam, densification statistics and one refinement
amortised over ``refine_every`` steps) in CPU milliseconds, "before" (projection and SSIM as torch ops,
Adam's foreach kernels) and "after" (both in C++, fused Adam), on the same Gaussians in the same process.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import time
from pathlib import Path

import torch

from saaf.splat import rasterize

OUT = Path(__file__).parent / "results" / "splat_bench.json"
SIZES = [(128, 96), (256, 192)]
COUNTS = [5_000, 20_000, 50_000]
CHANNELS = [3, 8, 16]
# The torch reference keeps every (pixel, Gaussian) pair of a tile for autograd: at 50k Gaussians or
# with many channels it takes minutes and GBs per step, so only these combinations are timed.
TORCH_COMBOS = {
    ((128, 96), 5_000, 3),
    ((128, 96), 20_000, 3),
    ((128, 96), 20_000, 8),
    ((256, 192), 20_000, 3),
}


def scene(n: int, d: int, width: int, height: int, seed: int = 0):
    """N Gaussians in a 2 x 1.5 x 1 m box 3 m in front of a camera with a 60-degree-ish field of view:
    the same world content at every image size, so a larger image means more pixels per Gaussian."""
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=g) - 0.5) * torch.tensor([2.0, 1.5, 1.0])
    means[:, 2] += 3.0
    quats = torch.randn(n, 4, generator=g)
    scales = torch.exp(torch.randn(n, 3, generator=g) * 0.3) * 0.012
    opac = torch.rand(n, generator=g) * 0.6 + 0.2
    colors = torch.rand(n, d, generator=g)
    f = 0.9 * width
    viewmats = torch.eye(4)[None]
    Ks = torch.tensor([[[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]]])
    return (means, quats, scales, opac, colors), viewmats, Ks


def time_step(backend: str, params, viewmats, Ks, width, height, reps: int) -> float:
    """Median milliseconds of forward + backward."""
    leaves = [p.clone().requires_grad_(True) for p in params]
    times = []
    for _ in range(reps + 1):
        for p in leaves:
            p.grad = None
        t = time.perf_counter()
        out, alpha, _ = rasterize(*leaves, viewmats, Ks, width, height, backend=backend)
        (out.sum() + alpha.sum()).backward()
        times.append((time.perf_counter() - t) * 1000)
    return statistics.median(times[1:])  # the first call pays allocation (and the one-time build)


def bench_raster() -> list[dict]:
    torch.set_num_threads(1)
    rows = []
    for w, h in SIZES:
        for n in COUNTS:
            for d in CHANNELS:
                params, vm, K = scene(n, d, w, h)
                cpu = time_step("cpu", params, vm, K, w, h, reps=5)
                row = {"width": w, "height": h, "n": n, "d": d, "cpu_ms": round(cpu, 2)}
                if ((w, h), n, d) in TORCH_COMBOS:
                    ref = time_step("torch", params, vm, K, w, h, reps=2)
                    row.update(torch_ms=round(ref, 1), speedup=round(ref / cpu, 1))
                else:
                    row["torch_ms"] = None
                rows.append(row)
                print(json.dumps(row), flush=True)
    return rows


def _timed(fn, reps: int) -> tuple[float, object]:
    """Median CPU milliseconds of ``fn()`` over ``reps`` calls after one warm-up, and its last result.

    CPU time of this process (one thread), not wall time: on a shared machine the wall time of a short
    call mostly measures the other jobs."""
    out = fn()
    times = []
    for _ in range(reps):
        t = time.process_time()
        out = fn()
        times.append((time.process_time() - t) * 1000)
    return statistics.median(times), out


def bench_step(gaussians: str | None, reps: int = 15) -> dict:
    """Per-op milliseconds of one splat step on the built-in scene's Gaussians (1 thread)."""
    import dataclasses

    import torch.nn.functional as F

    from saaf.scene.load import SceneSpec
    from saaf.scene.synth import builtin_scene
    from saaf.splat import Gaussians
    from saaf.splat.cpu import composite_cpu, load_extension, project_cpu
    from saaf.splat.fit import (
        PARAM_KEYS,
        SplatConfig,
        fit_scene,
        load_views,
        make_optimizers,
        ssim,
        ssim_torch,
    )
    from saaf.splat.sh import eval_sh
    from saaf.splat.strategy import DefaultStrategy
    from saaf.splat.torch_ref import Cameras, Splats2D, project

    torch.set_num_threads(1)
    load_extension()
    sc = SceneSpec(builtin_scene()).load()
    if gaussians:
        g = Gaussians.load(gaussians)
    else:  # the full preset's Gaussians after its densification (cap 20000) from a short fit
        st = DefaultStrategy(
            refine_start_iter=20, refine_every=20, refine_stop_iter=140, max_gaussians=20_000
        )
        g, _ = fit_scene(sc, SplatConfig(steps=150, checkpoint_every=0, strategy=st))
    train_idx, _ = sc.split()
    views = load_views(sc, train_idx, sc.downscale)
    cfg = SplatConfig()
    params = {k: torch.nn.Parameter(getattr(g, k).clone()) for k in PARAM_KEYS}
    strategy = cfg.strategy
    bg = torch.tensor(sc.background_color, dtype=torch.float32)[None]
    view = views[0]
    W, H = view.camera.width, view.camera.height
    vm = torch.as_tensor(view.camera.w2c, dtype=torch.float32)[None]
    K = torch.as_tensor(view.camera.K, dtype=torch.float32)[None]
    target = view.image

    def activations():
        q = F.normalize(params["quats"], dim=-1)
        return params["means"], q, torch.exp(params["scales"]), torch.sigmoid(params["opacities"])

    def loss_of(img, ssim=ssim):
        l1 = (img - target).abs().mean()
        d = 1.0 - ssim(img.permute(2, 0, 1)[None], target.permute(2, 0, 1)[None])
        return (1.0 - cfg.ssim_lambda) * l1 + cfg.ssim_lambda * d

    def sh_colors(means):
        colors = torch.cat([params["sh0"], params["shN"]], dim=1)
        cam = torch.linalg.inv(vm)[:, :3, 3]
        return eval_sh(cfg.sh_degree, colors[None], means[None] - cam[:, None])

    def time_parts(proj, ssim_fn, fused: bool) -> dict[str, float]:
        optimizers = {k: torch.optim.Adam([p], lr=1e-4, eps=1e-15, fused=fused) for k, p in params.items()}
        ms = {}
        ms["activations_fwd"], act = _timed(activations, reps)
        leaves = [a.detach().requires_grad_(True) for a in act]
        cams = Cameras(vm, K, W, H)
        ms["projection_fwd"], pr = _timed(lambda: proj(*leaves, cams), reps)
        radii = pr[0]
        ms["sh_fwd"], col = _timed(lambda: sh_colors(act[0]), reps)
        p2 = [t.detach().requires_grad_(True) for t in (pr[1], pr[3], col)]
        opac = act[3].detach()[None].requires_grad_(True)

        def raster():
            return composite_cpu(Splats2D(p2[0], p2[1], p2[2], opac, radii, pr[2]), W, H, bg)

        ms["bin_raster_fwd"], (img, _) = _timed(raster, reps)
        img_l = img[0].detach().requires_grad_(True)
        ms["loss_fwd"], _ = _timed(lambda: loss_of(img_l, ssim_fn), reps)

        def loss_bwd():
            img_l.grad = None
            loss_of(img_l, ssim_fn).backward()

        ms["loss_bwd"] = _timed(loss_bwd, reps)[0] - ms["loss_fwd"]
        g_img = img_l.grad[None]

        def raster_bwd():
            im, al = raster()
            torch.autograd.backward([im, al], [g_img, torch.zeros_like(al)])

        ms["raster_bwd"] = _timed(raster_bwd, reps)[0] - ms["bin_raster_fwd"]
        grads = [p2[0].grad, p2[1].grad]

        def proj_bwd():
            out = proj(*leaves, cams)
            torch.autograd.backward([out[1], out[3]], grads)

        ms["projection_bwd"] = _timed(proj_bwd, reps)[0] - ms["projection_fwd"]

        def act_bwd():
            a = activations()
            torch.autograd.backward(list(a), [torch.ones_like(t) for t in a])

        ms["activations_bwd"] = _timed(act_bwd, reps)[0] - ms["activations_fwd"]

        def adam():
            for p in params.values():
                p.grad = torch.zeros_like(p) if p.grad is None else p.grad
            for opt in optimizers.values():
                opt.step()
                opt.zero_grad(set_to_none=False)

        ms["adam"], _ = _timed(adam, reps)
        info = {"means2d": p2[0], "radii": radii, "width": W, "height": H, "n_cameras": 1}
        state = strategy.initialize_state(scene_scale=1.0)
        ms["densify_stats"], _ = _timed(lambda: strategy._update_state(params, state, info, False), reps)
        snap = {k: p.detach().clone() for k, p in params.items()}

        def refine():
            # One grow + prune round on copies, so every repetition starts from the same Gaussians.
            st = dataclasses.replace(strategy, max_gaussians=len(g) + 2000)
            ps = {k: torch.nn.Parameter(v.clone()) for k, v in snap.items()}
            s2 = {"grad2d": state["grad2d"].clone(), "count": state["count"].clone(), "scene_scale": 1.0}
            opts = make_optimizers(ps, cfg, 1.0)
            st._grow(ps, opts, s2)
            st._prune(ps, opts, s2, 1000)

        ms["refine_round"], _ = _timed(refine, max(3, reps // 5))
        ms["densify_amortised"] = ms["densify_stats"] + ms["refine_round"] / strategy.refine_every
        parts = ("activations_fwd", "projection_fwd", "sh_fwd", "bin_raster_fwd", "loss_fwd")
        parts += ("loss_bwd", "raster_bwd", "projection_bwd", "activations_bwd", "adam", "densify_amortised")
        ms["step_sum"] = sum(ms[k] for k in parts)
        return {k: round(v, 2) for k, v in ms.items()}

    result = {"n_gaussians": len(g), "resolution": [W, H], "reps": reps}
    variants = {
        "before": (project, ssim_torch, False),  # torch projection and SSIM, Adam's foreach kernels
        "after": (project_cpu, ssim, True),  # C++ projection and SSIM, fused Adam
    }
    for name, args in variants.items():
        result[name] = time_parts(*args)
        print(name, json.dumps(result[name]), flush=True)
    result["load_avg"] = [round(x, 2) for x in os.getloadavg()]
    return result


def bench_stage(mode: str, seed: int) -> dict:
    """The splat stage of the built-in scene with a preset's splat settings (``fast`` or ``full``), one
    thread: held-out PSNR, wall and CPU seconds (the CPU time is what a shared machine cannot inflate)."""
    import dataclasses

    from saaf.app.presets import preset_config
    from saaf.scene.load import SceneSpec
    from saaf.scene.synth import builtin_scene
    from saaf.splat.cpu import load_extension
    from saaf.splat.fit import fit_scene

    torch.set_num_threads(1)
    load_extension()
    cfg = dataclasses.replace(preset_config("offline", mode == "fast").splat, seed=seed, checkpoint_every=0)
    sc = SceneSpec(builtin_scene()).load()
    load0, cpu0, t = os.getloadavg(), time.process_time(), time.perf_counter()
    _, m = fit_scene(sc, cfg)
    return {
        "mode": mode,
        "seed": seed,
        "steps": cfg.steps,
        "wall_s": round(time.perf_counter() - t, 1),
        "cpu_s": round(time.process_time() - cpu0, 1),
        "test_psnr": m["test_psnr"],
        "train_psnr": m["train_psnr"],
        "n": m["n_gaussians"],
        "load_before": [round(x, 2) for x in load0],
        "load_after": [round(x, 2) for x in os.getloadavg()],
    }


def fit_digest(mode: str, seed: int, threads: int, scene: str | None = None) -> dict:
    """One splat stage (a preset's settings) at ``threads``: held-out PSNR, CPU seconds and a SHA-1 of the
    fitted Gaussians' bytes, which two runs share exactly when they are bitwise equal."""
    import dataclasses
    import hashlib

    from saaf.app.presets import preset_config
    from saaf.scene.load import SceneSpec
    from saaf.scene.synth import builtin_scene
    from saaf.splat.cpu import load_extension
    from saaf.splat.fit import PARAM_KEYS, fit_scene

    torch.set_num_threads(threads)
    load_extension()
    cfg = dataclasses.replace(preset_config("offline", mode == "fast").splat, seed=seed, checkpoint_every=0)
    path = scene or str(builtin_scene())
    cpu0 = time.process_time()
    g, m = fit_scene(SceneSpec(path).load(), cfg)
    digest = hashlib.sha1(b"".join(getattr(g, k).numpy().tobytes() for k in PARAM_KEYS)).hexdigest()
    return {"mode": mode, "seed": seed, "threads": threads, "scene": path, "test_psnr": m["test_psnr"],
            "n": m["n_gaussians"], "cpu_s": round(time.process_time() - cpu0, 1), "sha1": digest[:16],
            "load": [round(x, 2) for x in os.getloadavg()]}  # fmt: skip


def bench_determinism(mode: str, seed: int, scene: str | None) -> dict:
    """The same fit in three fresh processes (1, 1 and 2 threads; another hash seed each): equal digests
    mean bitwise-equal Gaussians run to run and across thread counts."""
    import subprocess
    import sys

    code = (
        "import json, sys; sys.path.insert(0, sys.argv[1]); from splat_bench import fit_digest; "
        "print(json.dumps(fit_digest(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5] or None)))"
    )
    rows = []
    for i, threads in enumerate([1, 1, 2]):
        env = {**os.environ, "PYTHONHASHSEED": str(i), "OMP_NUM_THREADS": str(threads), "TQDM_DISABLE": "1"}
        args = [str(Path(__file__).parent), mode, str(seed), str(threads), scene or ""]
        out = subprocess.run(
            [sys.executable, "-c", code, *args], env=env, check=True, capture_output=True, text=True
        )
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
        print(json.dumps(rows[-1]), flush=True)
    return {"rows": rows, "bitwise_equal": len({r["sha1"] for r in rows}) == 1}


def bench_fit(threads: int) -> dict:
    from saaf.scene.load import SceneSpec
    from saaf.scene.synth import builtin_scene
    from saaf.splat.fit import SplatConfig, fit_scene

    torch.set_num_threads(threads)
    sc = SceneSpec(builtin_scene()).load()  # a run's default split and downscale
    cfg = SplatConfig()
    load_before = os.getloadavg()
    t = time.perf_counter()
    g, m = fit_scene(sc, cfg)
    wall = time.perf_counter() - t
    return {
        "scene": "built-in synthetic (24 views, 320x240), every 8th view held out",
        "config": {
            "steps": cfg.steps,
            "downscale": sc.downscale,
            "max_gaussians": cfg.strategy.max_gaussians,
            "sh_degree": cfg.sh_degree,
        },  # fmt: skip
        "threads": threads,
        "test_psnr": m["test_psnr"],
        "train_psnr": m["train_psnr"],
        "n_gaussians": m["n_gaussians"],
        "init": m["init"],
        "resolution": m["resolution"],
        "wall_s": round(wall, 1),
        "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "load_avg_before": [round(x, 2) for x in load_before],
        "load_avg_after": [round(x, 2) for x in os.getloadavg()],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument(
        "--only", choices=["raster", "step", "fit"], help="run one part only (the others are kept)"
    )
    ap.add_argument("--gaussians", help="step: Gaussians to time (RUN/splat; default: a short fit)")
    ap.add_argument(
        "--stage",
        nargs=3,
        metavar=("MODE", "SEED", "TAG"),
        help="time one splat stage (MODE fast|full) and append it to the stage rows",
    )
    ap.add_argument(
        "--fit-threads", type=int, default=1, help="torch threads for the fit (1: the CPU is shared)"
    )
    ap.add_argument(
        "--determinism",
        nargs=2,
        metavar=("MODE", "SEED"),
        help="fit MODE (fast|full) three times in fresh processes (1, 1, 2 threads) and compare the bytes",
    )
    ap.add_argument("--scene", help="--determinism: a scene folder (default: the built-in scene)")
    args = ap.parse_args()
    result = json.loads(OUT.read_text()) if OUT.is_file() else {}
    result["machine"] = {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                         "torch": torch.__version__, "date": time.strftime("%Y-%m-%d")}  # fmt: skip
    if args.determinism:
        mode, seed = args.determinism
        run = {
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            **bench_determinism(mode, int(seed), args.scene),
        }
        result.setdefault("determinism", {"what": bench_determinism.__doc__.split(":")[0], "runs": []})
        result["determinism"]["runs"].append(run)
        OUT.write_text(json.dumps(result, indent=2) + "\n")
        return
    if args.stage:
        mode, seed, tag = args.stage
        row = {"tag": tag, **bench_stage(mode, int(seed))}
        print(json.dumps(row), flush=True)
        result.setdefault("stage", {"rows": []})["rows"].append(row)
        OUT.write_text(json.dumps(result, indent=2) + "\n")
        return
    if args.only in (None, "raster"):
        result["raster"] = {
            "what": "forward+backward ms per step (median), one thread, one camera, random ~1 cm Gaussians",
            "torch_skipped": "combinations without torch_ms: the reference would take minutes per step",
            "rows": bench_raster(),
        }
    if args.only in (None, "step"):
        result["step"] = {
            "what": "CPU ms per op of one training step of the built-in scene (median), 1 thread",
            **bench_step(args.gaussians),
        }
    if args.only in (None, "fit"):
        result["fit"] = bench_fit(args.fit_threads)
        print(json.dumps(result["fit"]), flush=True)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
