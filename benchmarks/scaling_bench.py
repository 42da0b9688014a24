"""Scaling curves: what the fit and a query cost as scenes grow.

Parts (``--parts``, each in fresh processes, one thread; peak memory is each process's peak RSS):

- ``steps``: per-step costs vs Gaussians (10k/50k/200k at 160x120 and 320x240): a splat step (projection,
  C++ rasterizer forward + backward, one camera) and a language-field step (its view's sparse rendering
  matrix: build once, then product + transpose product). The Gaussians are random, ~1 cm, in a
  2 x 1.5 x 1 m box 3 m in front of the camera (``splat_bench.scene``), so more Gaussians means more of them
  per pixel, as a denser splat of the same scene would.
- ``views``: ``saaf fit --fast`` (offline preset; the fast preset, so the splat's step count is fixed) of
  the built-in scene's synthesis (seed 0, 320x240) with 12/24/48/96 views: time per stage, peak memory.
- ``objects``: the same fit of scenes with 10/25 objects (``synth --count N --extended``; 25 is that
  layout's catalogue limit) and of the room layout (``--layout room --count 30 --views 96``, if asked
  for), then the query latency on each (median over its label texts, view 0, the view re-rendered).
- ``tiled``: query latency vs objects beyond the catalogue (``--tiled-objects``, default 10/30/100): the
  built-in 7-object fit tiled into one bigger field. ``ceil(N / 7)`` copies of the whole fit (Gaussians
  with their features, every copy 10 m further along x, so view 0 still sees only the original), each
  copy's object tracks under new ids with the original's prototype codes and labels; object tracks past
  ``N`` keep their Gaussians but lose their track. Copies look and are labelled alike, so every object
  query names several identical objects (the clarification path), as a room of repeated objects would.
- ``gaussians``: query latency vs Gaussians on the 24-view fit: its Gaussians tiled (copies jittered by
  1 mm, features copied) to 10k/50k/200k, the real query path on the bigger field.
- ``text``: text encoding (MiniLM, ``saaf.features.text_cache``) cold in a fresh process (model load + one
  text), warm but uncached, and cached (from the disk cache in a fresh process; from memory).

Run: ``.venv/bin/python benchmarks/scaling_bench.py [--parts steps views objects gaussians text]``.
Writes ``benchmarks/results/scaling_bench.json`` (each part keeps its last run) and ``docs/scaling_*.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent
RESULTS = ROOT / "results"
DOCS = ROOT.parent / "docs"
SIZES = [(160, 120), (320, 240)]
PARTS = ("steps", "views", "objects", "tiled", "gaussians", "text")


def child_steps(n: int, width: int, height: int, reps: int) -> dict:
    """One configuration, in this (fresh) process."""
    from saaf import threads

    threads.apply(1)
    import torch

    sys.path.insert(0, str(Path(__file__).parent))
    from saaf.splat import rasterize
    from saaf.splat.cpu import load_extension, render_weights
    from splat_bench import scene

    load_extension()
    (means, quats, scales, opac, colors), viewmats, Ks = scene(n, 3, width, height)
    leaves = [p.clone().requires_grad_(True) for p in (means, quats, scales, opac, colors)]
    splat = []
    for _ in range(reps + 1):
        for p in leaves:
            p.grad = None
        t = time.perf_counter()
        out, alpha, _ = rasterize(*leaves, viewmats, Ks, width, height)
        (out.sum() + alpha.sum()).backward()
        splat.append((time.perf_counter() - t) * 1000)
    pixels = torch.arange(width * height)
    t = time.perf_counter()
    matrix, transposed = render_weights(means, quats, scales, opac, viewmats[0], Ks[0], width, height, pixels)
    build_ms = (time.perf_counter() - t) * 1000
    feats = torch.zeros(n, 8)
    grad = torch.randn(width * height, 8, generator=torch.Generator().manual_seed(0))
    field = []
    for _ in range(reps + 1):
        t = time.perf_counter()
        matrix @ feats
        transposed @ grad
        field.append((time.perf_counter() - t) * 1000)
    nnz = matrix.values().numel()
    return {
        "gaussians": n,
        "width": width,
        "height": height,
        "splat_step_ms": round(statistics.median(splat[1:]), 2),
        "field_matrix_build_ms": round(build_ms, 1),
        "field_step_ms": round(statistics.median(field[1:]), 2),
        "field_matrix_nnz": nnz,
        "field_matrix_mib": round((24 * nnz + 8 * (width * height + n + 2)) / 2**20, 1),
        "peak_rss_mib": _peak_mib(),
    }


def _peak_mib() -> float:
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)


def child_fit(scene: str, out: str) -> dict:
    """``fit --fast`` (offline preset) of ``scene`` into ``out``, in this (fresh) process."""
    from saaf import threads

    threads.apply(1)
    from saaf.app.fit import fit
    from saaf.app.stages import NAMES
    from saaf.io import read_json, read_torch
    from saaf.pipeline import Run

    # Stage by stage, for each one's CPU time beside its wall time: on a shared machine the wall time
    # mostly measures the other jobs, the CPU time what an idle machine would take (one thread).
    results, cpu = [], {}
    t = time.perf_counter()
    for stage in NAMES:
        c = time.process_time()
        results += fit(scene, out, preset="offline", fast=True, only=[stage])
        cpu[stage] = round(time.process_time() - c, 1)
    total = time.perf_counter() - t
    run = Run.open(out)
    tracks = read_json(run.stage_dir("tracks") / "tracks.json")
    return {
        "fit_s": round(total, 1),
        "cpu_s": round(sum(cpu.values()), 1),
        "stage_s": {r.name: round(r.seconds, 1) for r in results},
        "stage_cpu_s": cpu,
        "peak_rss_mib": _peak_mib(),
        "gaussians": int(read_torch(run.stage_dir("splat") / "checkpoint.pt")["means"].shape[0]),
        "tracks": len(tracks["tracks"]) if isinstance(tracks, dict) and "tracks" in tracks else None,
    }


def _texts(run: Any) -> list[str]:
    from saaf.io import read_json

    labels = read_json(run.stage_dir("labels") / "labels.json")
    texts = sorted({lab["text"] for inst in labels["instances"] for lab in inst["labels"]})
    return texts[:: max(1, len(texts) // 12)][:12]


def _latency(field: Any, texts: list[str]) -> dict:
    """Median ms per part over ``texts`` (view 0), once re-rendering the view and once from its cache."""
    field.query(texts[0], view=0)  # warm-up: first calls allocate
    out = {}
    for mode in ("render", "cached"):
        parts: dict[str, list[float]] = {}
        for t in texts:
            if mode == "render":
                field.render._cache.clear()
            c = time.process_time()
            r = field.query(t, view=0)
            # CPU ms of the whole call beside its wall parts: on a shared machine the wall time mostly
            # measures the other jobs (one thread, so CPU time is what an idle machine would take).
            parts.setdefault("cpu_total", []).append((time.process_time() - c) * 1e3)
            for k, v in r.timings.items():
                parts.setdefault(k, []).append(v)
            parts.setdefault("total", []).append(sum(r.timings.values()))
        out[mode] = {k: round(statistics.median(v), 2) for k, v in parts.items()}
    return out


def child_query(run_dir: str, gaussians: int) -> dict:
    """Query latency on the field of ``run_dir``; ``gaussians`` > 0 tiles its Gaussians to that count."""
    from saaf import threads

    threads.apply(1)
    import torch

    from saaf.pipeline import Run
    from saaf.query import LanguageField

    run = Run.open(run_dir)
    field = LanguageField.load(run)
    n0 = len(field.features)
    if gaussians > 0:
        # A denser splat of the same surfaces: jittered copies of the fitted Gaussians, features copied.
        # The render and locate parts are rebuilt on them, the decide part kept.
        from saaf.query.locate import Locator
        from saaf.query.render import FieldRender

        reps = -(-gaussians // n0)
        g = torch.Generator().manual_seed(0)
        gs = {k: v.repeat(reps, *([1] * (v.dim() - 1)))[:gaussians] for k, v in field.gaussians.items()}
        gs["means"] = gs["means"] + 1e-3 * torch.randn(gs["means"].shape, generator=g)
        feats = field.features.repeat(reps, 1)[:gaussians]
        field = LanguageField(
            FieldRender(field.scene, gs, feats, field.render._rgb_renderer, field.config.cache_size),
            field.decide,
            Locator.of(gs, feats, field.tau),
            field.run_path,
        )
    texts = _texts(run)
    return {
        "gaussians": len(field.features),
        "fitted_gaussians": n0,
        "objects": int(sum(1 for t in field.track_ids if int(t) not in field.background_tracks)),
        "tracks": len(field.track_ids),
        "queries": len(texts),
        "latency_ms": _latency(field, texts),
        "peak_rss_mib": _peak_mib(),
    }


def child_tiled(run_dir: str, objects: int) -> dict:
    """Query latency on the field of ``run_dir`` tiled to ``objects`` object tracks (see ``tiled`` above)."""
    from saaf import threads

    threads.apply(1)
    import numpy as np
    import torch

    from saaf.autoencoder.space import Prototypes
    from saaf.pipeline import Run
    from saaf.query import LanguageField

    run = Run.open(run_dir)
    base = LanguageField.load(run)
    ids = np.asarray(base.track_ids, np.int64)
    obj = [int(t) for t in ids if int(t) not in base.background_tracks]
    copies = -(-objects // len(obj))
    step = 10_000  # new id = copy * step + old id
    keep_ids, codes, means, labels = list(ids), [], [], dict(base.labels)
    p = base.space.prototypes
    row_of = {int(t): i for i, t in enumerate(p.track_ids)}
    for t in ids:
        codes.append(p.codes[row_of[int(t)]])
        means.append(p.mean_codes[row_of[int(t)]])
    n_obj = len(obj)
    for c in range(1, copies):
        for t in obj:
            if n_obj >= objects:
                break
            new = c * step + t
            keep_ids.append(new)
            codes.append(p.codes[row_of[t]])
            means.append(p.mean_codes[row_of[t]])
            labels[new] = base.labels.get(t, [])
            n_obj += 1
    space = base.space
    space.prototypes = Prototypes(np.asarray(keep_ids, np.int32), np.stack(codes), np.stack(means))
    space._scorers = {}  # rebuilt on first use from the new reference codes
    gs = {k: v.repeat(copies, *([1] * (v.dim() - 1))) for k, v in base.gaussians.items()}
    shift = torch.zeros(copies * len(base.features), 3)
    shift[:, 0] = 10.0 * torch.arange(copies).repeat_interleave(len(base.features))
    gs["means"] = gs["means"] + shift
    field = LanguageField(
        scene=base.scene,
        gaussians=gs,
        features=base.features.repeat(copies, 1),
        space=space,
        encoder=base.encoder,
        labels=labels,
        run_path=base.run_path,
        text_bank=base._text_bank,
        background_tracks=base.background_tracks,
    )
    texts = _texts(run)
    return {
        "objects": int(sum(1 for t in field.track_ids if int(t) not in field.background_tracks)),
        "tracks": len(field.track_ids),
        "copies": copies,
        "gaussians": len(field.features),
        "fitted_gaussians": len(base.features),
        "queries": len(texts),
        "latency_ms": _latency(field, texts),
        "peak_rss_mib": _peak_mib(),
    }


def child_text(cache: str, texts: list[str]) -> dict:
    """Embed ``texts`` with the MiniLM cache ``cache``: the first call (cold: model load if any text is
    missing from the cache) and a second call on the same texts (from memory)."""
    from saaf import threads

    threads.apply(1)
    from saaf.features.text_cache import TextEmbedder

    emb = TextEmbedder(cache)
    t = time.perf_counter()
    emb.embed(texts[:1])
    first = (time.perf_counter() - t) * 1000
    t = time.perf_counter()
    emb.embed(texts[1:])
    rest = (time.perf_counter() - t) * 1000 / max(1, len(texts) - 1)
    t = time.perf_counter()
    emb.embed(texts)
    memory = (time.perf_counter() - t) * 1000 / len(texts)
    return {
        "first_ms": round(first, 1),
        "next_ms_per_text": round(rest, 2),
        "memory_ms_per_text": round(memory, 3),
    }


def _spawn(*args: str) -> dict:
    cmd = [sys.executable, __file__, "--child", *args]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"child {args} failed:\n{done.stderr[-3000:]}")
    row = json.loads(done.stdout.strip().splitlines()[-1])
    return row


def _synth(path: Path, **kw: Any) -> Path:
    from saaf.scene.synth import synthesize

    if not (path / "transforms.json").is_file():
        synthesize(path, progress=False, **kw)
    return path


def part_steps(args: argparse.Namespace) -> dict:
    rows = []
    for w, h in SIZES:
        for n in args.counts:
            load = os.getloadavg()[0]
            row = _spawn("steps", str(n), str(w), str(h), str(args.reps))
            row["load_1min_before"] = round(load, 2)
            rows.append(row)
            print(json.dumps(row), flush=True)
    return {"rows": rows}


def part_views(args: argparse.Namespace) -> dict:
    rows = []
    for v in args.views:
        scene = _synth(args.work / f"views_{v}", seed=0, views=v)
        load = os.getloadavg()[0]
        row = {"views": v, **_spawn("fit", str(scene), str(args.work / f"run_views_{v}"))}
        row["load_1min_before"] = round(load, 2)
        rows.append(row)
        print(json.dumps(row), flush=True)
    return {"rows": rows, "preset": "offline, fast (500 splat steps, 150 field steps)"}


def part_objects(args: argparse.Namespace) -> dict:
    specs = [(n, {"count": n, "extended": True}, f"objects_{n}") for n in args.objects]
    specs += [(n, {"count": n, "layout": "room", "views": 96}, f"room_{n}") for n in args.room_objects]
    rows = []
    for n, kw, name in specs:
        scene = _synth(args.work / name, seed=0, **kw)
        run = args.work / f"run_{name}"
        load = os.getloadavg()[0]
        fit_row = _spawn("fit", str(scene), str(run))
        q = _spawn("query", str(run), "0")
        row = {"objects_drawn": n, "scene": kw, "fit": fit_row, **q, "load_1min_before": round(load, 2)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    return {"rows": rows, "preset": "offline, fast"}


def part_tiled(args: argparse.Namespace) -> dict:
    run = args.work / "run_views_24"
    if not (run / "field").is_dir():
        _spawn("fit", str(_synth(args.work / "views_24", seed=0, views=24)), str(run))
    rows = []
    for n in args.tiled_objects:
        load = os.getloadavg()[0]
        row = {**_spawn("tiled", str(run), str(n)), "load_1min_before": round(load, 2)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    return {"rows": rows, "run": "built-in scene (7 objects), 24 views, fast preset; tiled (see 'what')"}


def part_gaussians(args: argparse.Namespace) -> dict:
    run = args.work / "run_views_24"
    if not (run / "field").is_dir():
        _spawn("fit", str(_synth(args.work / "views_24", seed=0, views=24)), str(run))
    rows = []
    for n in [0, *args.counts]:
        load = os.getloadavg()[0]
        row = {**_spawn("query", str(run), str(n)), "load_1min_before": round(load, 2)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    return {"rows": rows, "run": "built-in scene, 24 views, fast preset; Gaussians tiled"}


def part_text(args: argparse.Namespace) -> dict:
    import tempfile

    texts = [
        f"a {c} {o} on the table" for c in ("red", "green", "blue") for o in ("mug", "ball", "can", "box")
    ]
    with tempfile.TemporaryDirectory() as tmp:
        cache = str(Path(tmp) / "minilm_text.npz")
        cold = _spawn("text", cache, *texts)  # empty cache: model load + encoding
        cached = _spawn("text", cache, *texts)  # every text on disk: no model
    row = {
        "texts": len(texts),
        "cold_first_ms": cold["first_ms"],
        "uncached_ms_per_text": cold["next_ms_per_text"],
        "disk_cached_first_ms": cached["first_ms"],
        "disk_cached_ms_per_text": cached["next_ms_per_text"],
        "memory_cached_ms_per_text": cached["memory_ms_per_text"],
        "load_1min": round(os.getloadavg()[0], 2),
    }
    print(json.dumps(row), flush=True)
    return {"rows": [row]}


def _axes(ax: Any, title: str, xlabel: str, ylabel: str, log: bool = True) -> None:
    if log:
        ax.set_xscale("log")
        ax.set_yscale("log")
    ax.set_title(title, fontsize=10)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=8)


def plot(result: dict) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    if "steps" in result:
        rows = result["steps"]["rows"]
        fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
        for w, h in SIZES:
            sub = sorted(
                (r for r in rows if (r["width"], r["height"]) == (w, h)), key=lambda r: r["gaussians"]
            )
            n = [r["gaussians"] for r in sub]
            for ax, key in zip(axes, ("splat_step_ms", "field_step_ms", "peak_rss_mib"), strict=True):
                ax.plot(n, [r[key] for r in sub], "o-", label=f"{w}x{h}")
        titles = ("splat step (fwd+bwd, 1 camera)", "field step (sparse product + transpose)", "peak memory")
        for ax, title, unit in zip(axes, titles, ("ms", "ms", "MiB"), strict=True):
            _axes(ax, title, "Gaussians", unit)
        fig.tight_layout()
        written.append(DOCS / "scaling_steps.png")
        fig.savefig(written[-1], dpi=110)
    if "views" in result:
        rows = sorted(result["views"]["rows"], key=lambda r: r["views"])
        v = [r["views"] for r in rows]
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
        axes[0].plot(v, [r["cpu_s"] for r in rows], "ko-", label="whole fit")
        for stage in rows[0]["stage_cpu_s"]:
            axes[0].plot(v, [max(r["stage_cpu_s"].get(stage, 0), 0.05) for r in rows], ".--", label=stage)
        axes[1].plot(v, [r["peak_rss_mib"] for r in rows], "o-", label="peak RSS")
        _axes(axes[0], "fit --fast CPU time vs views (1 thread)", "views", "CPU s")
        _axes(axes[1], "fit --fast peak memory vs views", "views", "MiB")
        fig.tight_layout()
        written.append(DOCS / "scaling_views.png")
        fig.savefig(written[-1], dpi=110)
    if "gaussians" in result or "objects" in result or "tiled" in result:
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
        for key, ax, x in (("gaussians", axes[0], "gaussians"), ("objects", axes[1], "objects")):
            if key not in result and not (key == "objects" and "tiled" in result):
                continue
            rows = sorted(result.get(key, {"rows": []})["rows"], key=lambda r: r[x])
            for mode, style in (("render", "o-"), ("cached", "s--")):
                ax.plot([r[x] for r in rows], [r["latency_ms"][mode]["cpu_total"] for r in rows], style,
                        label=f"query, view {'re-rendered' if mode == 'render' else 'cached'}")  # fmt: skip
            if key == "objects" and "tiled" in result:  # the same axes: objects past the catalogue
                rows = sorted(result["tiled"]["rows"], key=lambda r: r["objects"])
                n = [r["objects"] for r in rows]
                for mode, style in (("render", "^:"), ("cached", "v:")):
                    name = "re-rendered" if mode == "render" else "cached"
                    y = [r["latency_ms"][mode]["cpu_total"] for r in rows]
                    ax.plot(n, y, style, label=f"tiled, {name}")
            _axes(ax, f"query CPU time vs {x}", x if x == "gaussians" else "objects in the scene", "CPU ms")
        fig.tight_layout()
        written.append(DOCS / "scaling_query.png")
        fig.savefig(written[-1], dpi=110)
    return written


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--parts", nargs="*", choices=PARTS, default=list(PARTS))
    ap.add_argument("--out", type=Path, default=RESULTS / "scaling_bench.json", help="results JSON")
    ap.add_argument("--counts", type=int, nargs="+", default=[10_000, 50_000, 200_000], help="Gaussians")
    ap.add_argument("--views", type=int, nargs="+", default=[12, 24, 48, 96])
    ap.add_argument("--objects", type=int, nargs="+", default=[10, 25])
    ap.add_argument("--tiled-objects", type=int, nargs="+", default=[10, 30, 100], help="tiled fields")
    ap.add_argument("--room-objects", type=int, nargs="*", default=[], help="room layouts (96 views each)")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--work", type=Path, default=Path("/tmp/saaf_scaling"), help="scenes and runs")
    ap.add_argument("--merge", type=Path, nargs="*", default=[], help="results of other runs to fold in")
    ap.add_argument("--child", nargs="+", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child is not None:
        kind, rest = args.child[0], args.child[1:]
        if kind == "steps":
            row = child_steps(int(rest[0]), int(rest[1]), int(rest[2]), int(rest[3]))
        elif kind == "fit":
            row = child_fit(rest[0], rest[1])
        elif kind == "query":
            row = child_query(rest[0], int(rest[1]))
        elif kind == "tiled":
            row = child_tiled(rest[0], int(rest[1]))
        else:
            row = child_text(rest[0], rest[1:])
        print(json.dumps(row), flush=True)
        return

    from saaf.io import read_json, write_json

    args.work.mkdir(parents=True, exist_ok=True)
    path = args.out
    result = read_json(path) if path.is_file() else {}
    if "rows" in result:  # the first version held only the steps part
        result = {"steps": {"rows": result["rows"], "machine": result.get("machine")}}
    for other in args.merge:  # parts measured by another run (e.g. in parallel, into another --out)
        result.update({k: v for k, v in read_json(other).items() if k in PARTS})
    for part in args.parts:
        result[part] = globals()[f"part_{part}"](args)
        result[part]["machine"] = {
            "cpu": platform.processor() or platform.machine(),
            "cores": os.cpu_count(),
            "threads": 1,
            "load_avg_at_end": [round(x, 2) for x in os.getloadavg()],
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        }
        write_json(path, result)  # after every part, so an interrupted run keeps what it measured
    result["what"] = __doc__.split("\n\n")[0]
    write_json(path, result)
    for p in plot(result):
        print("wrote", p)


if __name__ == "__main__":
    main()
