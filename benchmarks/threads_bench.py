"""Thread count vs a busy machine: a small fit alone and beside a CPU hog on every core, in one run.

Each measurement is a fresh process that applies the thread policy at its start (``saaf.threads.apply``,
as the CLI does) and then runs a small fit of the two stages DESIGN §8 saw suffer most from oversubscribed
pools: splat steps on the built-in scene (the C++ kernel's ``at::parallel_for`` plus torch ops) and
autoencoder epochs (small matmuls, one torch op after another) on seeded random features. The hog is one
spinning process per usable CPU, started before and stopped after each "beside a hog" measurement.
Conditions are interleaved (alone / hog per thread count, each repeat in turn) so that the other jobs of
a shared machine weigh on every condition alike. The slowdown ratio is hog / alone per thread count.

Run: ``.venv/bin/python benchmarks/threads_bench.py [--repeats 2] [--steps 40] [--epochs 8]``.
Writes ``benchmarks/results/threads_bench.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

OUT = Path(__file__).parent / "results" / "threads_bench.json"
HOG = "while True:\n    pass\n"


def child(threads: int, steps: int, epochs: int) -> dict:
    """The measured work, in this (fresh) process: returns seconds per part."""
    from saaf import threads as thread_policy

    policy = thread_policy.apply(threads)
    import numpy as np
    import torch

    from saaf.autoencoder.train import AutoencoderConfig, Samples, train_model
    from saaf.scene.load import load_scene
    from saaf.scene.synth import builtin_scene
    from saaf.splat.cpu import load_extension
    from saaf.splat.fit import SplatConfig, fit_scene
    from saaf.splat.strategy import DefaultStrategy

    load_extension()  # a build, if one is due, is not part of the measurement
    scene = load_scene(builtin_scene())
    cfg = SplatConfig(
        steps=steps,
        init_points=5000,
        strategy=DefaultStrategy(refine_start_iter=10_000, refine_stop_iter=0, max_gaussians=5000),
    )
    t, c = time.perf_counter(), time.process_time()
    _, m = fit_scene(scene, cfg)
    splat_s, splat_cpu = time.perf_counter() - t, time.process_time() - c

    rng = np.random.default_rng(0)
    n, d, k = 3000, 384, 20
    classes = rng.integers(k, size=n)
    centres = rng.normal(size=(k, d)).astype(np.float32)
    feats = centres[classes] + 0.5 * rng.normal(size=(n, d)).astype(np.float32)
    samples = Samples(
        feats=feats,
        classes=classes.astype(np.int64),
        is_text=np.zeros(n, bool),
        shared=rng.random(n) < 0.1,
        texts=[None] * n,
        frame_idx=np.zeros(n, np.int64),
    )
    t, c = time.perf_counter(), time.process_time()
    train_model(samples, AutoencoderConfig(epochs=epochs), progress=False)
    ae_s, ae_cpu = time.perf_counter() - t, time.process_time() - c
    return {
        "threads": policy.threads,
        "torch_threads": torch.get_num_threads(),
        "interop": torch.get_num_interop_threads(),
        "splat_s": round(splat_s, 2),
        "autoencoder_s": round(ae_s, 2),
        "total_s": round(splat_s + ae_s, 2),
        # CPU time of the process (all its threads): unchanged beside the hog means the slowdown is the
        # scheduler sharing the cores out, not extra work (spinning OpenMP barriers, oversubscription).
        "splat_cpu_s": round(splat_cpu, 2),
        "autoencoder_cpu_s": round(ae_cpu, 2),
        "total_cpu_s": round(splat_cpu + ae_cpu, 2),
        "splat_train_psnr": m["train_psnr"],
    }


def measure(threads: int, hog: int, steps: int, epochs: int, limit: float) -> dict:
    """One child process, beside ``hog`` spinning processes (0: alone). A child still running after
    ``limit`` seconds is stopped and recorded with ``timed_out`` and ``wall_s >= limit`` (a lower bound):
    oversubscribed pools can take tens of times longer than one thread, and the machine is shared."""
    hogs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(hog)]
    try:
        load = os.getloadavg()[0]
        cmd = [
            sys.executable,
            __file__,
            "--child",
            str(threads),
            "--steps",
            str(steps),
            "--epochs",
            str(epochs),
        ]
        env = dict(os.environ, HF_HUB_OFFLINE="1")
        env.pop("OMP_NUM_THREADS", None)  # the policy under test sizes the pools, not the caller's shell
        env.pop("SAAF_THREADS", None)
        t = time.perf_counter()
        try:
            done = subprocess.run(cmd, capture_output=True, text=True, env=env, check=True, timeout=limit)
            row = json.loads(done.stdout.strip().splitlines()[-1])
            row["timed_out"] = False
        except subprocess.TimeoutExpired:
            row = {"threads": threads, "timed_out": True}
        # The whole process (imports and the scene load too), the same measure for finished and stopped runs.
        row["wall_s"] = round(time.perf_counter() - t, 2)
    finally:
        for p in hogs:
            p.kill()
            p.wait()
    row.update(hog_processes=hog, load_1min_before=round(load, 2))
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--steps", type=int, default=40, help="splat steps per measurement")
    ap.add_argument("--epochs", type=int, default=8, help="autoencoder epochs per measurement")
    ap.add_argument("--limit", type=float, default=240.0, help="seconds before a measurement is stopped")
    ap.add_argument("--threads", type=int, nargs="+", default=None, help="thread counts (default 1 and all)")
    ap.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child is not None:
        print(json.dumps(child(args.child, args.steps, args.epochs)), flush=True)
        return

    from saaf.io import write_json
    from saaf.threads import usable_cpus

    cpus = usable_cpus()
    counts = sorted(set(args.threads or {1, cpus}))
    rows = []
    for rep in range(args.repeats):
        for threads in counts:
            for hog in (0, cpus):
                row = measure(threads, hog, args.steps, args.epochs, args.limit)
                row["repeat"] = rep
                rows.append(row)
                print(json.dumps(row), flush=True)
    summary = {}
    for threads in counts:
        alone = [r for r in rows if r["threads"] == threads and r["hog_processes"] == 0]
        busy = [r for r in rows if r["threads"] == threads and r["hog_processes"] > 0]
        entry = {}
        # Measured only by runs that finished.
        for part in ("splat_s", "autoencoder_s", "total_s", "total_cpu_s"):
            a = [r[part] for r in alone if part in r]
            b = [r[part] for r in busy if part in r]
            if a and b:
                ma, mb = statistics.median(a), statistics.median(b)
                entry[part] = {"alone": ma, "beside_hog": mb, "slowdown": round(mb / ma, 2)}
        # A timed-out run's wall time is a lower bound: the slowdown is one too when only hog runs timed
        # out, and unknown when the runs alone did.
        ma = statistics.median(r["wall_s"] for r in alone)
        mb = statistics.median(r["wall_s"] for r in busy)
        alone_out = any(r["timed_out"] for r in alone)
        busy_out = any(r["timed_out"] for r in busy)
        entry["wall_s"] = {
            "alone": ma,
            "beside_hog": mb,
            "slowdown": None if alone_out else round(mb / ma, 2),
            "slowdown_is_lower_bound": busy_out and not alone_out,
            "timed_out_runs": sum(r["timed_out"] for r in alone + busy),
        }
        summary[str(threads)] = entry
    result = {
        "what": "small fit (splat steps on the built-in scene at 160x120, 5k Gaussians; autoencoder epochs "
        "on 3000 random 384-d features) in a fresh process per measurement, alone and beside one spinning "
        "process per usable CPU; medians over repeats, conditions interleaved",
        "config": {
            "steps": args.steps,
            "epochs": args.epochs,
            "repeats": args.repeats,
            "limit_s": args.limit,
        },
        "summary_by_threads": summary,
        "rows": rows,
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "usable_cpus": cpus,
            "load_avg_at_end": [round(x, 2) for x in os.getloadavg()],
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "python": platform.python_version(),
        },
    }
    write_json(OUT, result)
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
