"""Rooms of 10 / 30 (/ 60) objects: fit + eval cost per stage and quality, and a code-dimension sweep.

Run: .venv/bin/python benchmarks/room_bench.py --counts 10 30 --dims 3 8 16 32 --work /tmp/room/bench
     [--fast] [--views 96] [--seed 0] [--out benchmarks/results/room_bench_fast.json]
     .venv/bin/python benchmarks/room_bench.py --counts 60 --views 180 --dims 3 8 16 --fast \
     --max-rss-gib 12 --out benchmarks/results/room_bench_60.json   (the large room, issue 23)

Per object count: ``saaf synth --layout room`` (skipped when the scene is there), ``saaf fit`` and ``saaf
eval`` in fresh processes, each sampled once a second for its resident memory, so that every stage's
seconds (from RUN/run.json) come with the peak memory seen while it ran, and a process past
``--max-rss-gib`` is stopped (the benchmark then fails, naming the stage's log). The sweep copies the
fitted run's splat, tracks, labels and features and reruns only the autoencoder, the calibration and the
field with ``saaf autoencoder --code-dim d``, then evaluates. A run or sweep point already fitted is reused
(its first fit's samples are read back from WORK/<name>.rss). The offline preset SIMULATES the image
encoder: the figures measure everything around the models, never recognition.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

import psutil

from saaf.io import read_json, write_json

ROOT = Path(__file__).resolve().parent
SAAF = [str(Path(sys.executable).parent / "saaf")]
REUSED = ("splat", "tracks", "labels", "features")


# Resident memory (GiB) past which a stage is stopped; None: no limit (--max-rss-gib).
MAX_RSS_GIB: float | None = None


def _run_sampled(cmd: list[str], log: Path, rss: Path) -> float:
    """Run ``cmd`` (stdout+stderr to ``log``), appending "epoch rss_kB" of it and its children to ``rss``
    once a second; returns the wall seconds. Past MAX_RSS_GIB the process tree is killed: on a shared
    machine a runaway stage must not take the others' memory."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    t0 = time.time()
    over = False
    with log.open("w") as out, rss.open("a") as samples:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env)
        ps = psutil.Process(proc.pid)
        while proc.poll() is None:
            try:
                tree = [ps, *ps.children(recursive=True)]
                kb = sum(p.memory_info().rss for p in tree) // 1024
                samples.write(f"{time.time():.2f} {kb}\n")
                samples.flush()
                if MAX_RSS_GIB is not None and kb > MAX_RSS_GIB * 1024**2:
                    over = True
                    for p in reversed(tree):
                        p.kill()
            except psutil.Error:
                pass
            time.sleep(1.0)
    if over:
        raise SystemExit(f"{' '.join(cmd)} passed {MAX_RSS_GIB} GiB resident and was stopped; see {log}")
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}); see {log}")
    return time.time() - t0


def _samples(rss: Path) -> list[tuple[float, int]]:
    if not rss.is_file():
        return []
    out = []
    for line in rss.read_text().splitlines():
        parts = line.split()
        if len(parts) == 2 and parts[1].isdigit():
            out.append((float(parts[0]), int(parts[1])))
    return out


def _stage_costs(run: Path, samples: list[tuple[float, int]]) -> dict[str, dict]:
    """Seconds of every stage (run.json) and the peak MiB sampled while it ran ("finished" is local time)."""
    manifest = read_json(run / "run.json")["stages"]
    out = {}
    for name, st in manifest.items():
        end = time.mktime(time.strptime(st["finished"], "%Y-%m-%dT%H:%M:%S")) + 1.0
        start = end - float(st.get("seconds", 0.0)) - 2.0
        peak = max((kb for t, kb in samples if start <= t <= end), default=None)
        out[name] = {
            "seconds": round(float(st.get("seconds", 0.0)), 1),
            "peak_mib": None if peak is None else round(peak / 1024, 1),
        }
        if "summary" in st and "n_gaussians" in st["summary"]:
            out[name]["n_gaussians"] = st["summary"]["n_gaussians"]
    return out


def _quality(run: Path) -> dict:
    m = read_json(run / "eval" / "metrics.json")
    s = m["methods"]["saaf"]
    return {
        "queries": len(m["queries"]),
        "views": len(m["view_indices"]),
        "saaf_miou": s["miou"],
        "saaf_miou_closed": s["miou_closed"],
        "auroc": s["ambiguity"]["auroc"],
        "ambiguity_accuracy": s["ambiguity"]["accuracy"],
        "clarification_recall": s["clarification_recall"],
        "centroid_error_cm": None if s.get("centroid_error_m") is None else 100.0 * s["centroid_error_m"],
        "box_iou": s.get("box_iou"),
        "saaf_ms": m.get("latency_ms", {}).get("saaf", {}).get("total"),
    }


SPATIAL_REPLIES = {
    "the one on the left": ("x", False),
    "the one on the right": ("x", True),
    "the one nearest to me": ("depth", False),
    "the biggest one": ("volume", True),
    "the smallest one": ("volume", False),
}


def spatial_check(run: Path, view: int = 0) -> dict:
    """The look-alike dialogues of a fitted room against ground truth.

    Every ambiguous scene query the field asks about (>= 3 candidates that map to distinct objects) is
    answered with each of SPATIAL_REPLIES and with "the <colour> one" / "the one on the <surface>" where
    that colour / surface is one candidate's alone in scene.json; the expected object is computed from
    the ground-truth boxes (scene.json aabb_world) in the camera of ``view``, independently of saaf.query.
    Returns per reply kind how many dialogues ended on the expected object.
    """
    import numpy as np

    from saaf.eval.protocol import track_to_gt
    from saaf.query import Dialogue, LanguageField
    from saaf.tracks.trackset import TrackSet

    lf = LanguageField.load(run)
    mapping = track_to_gt(lf.scene, TrackSet.load(run / "tracks"))
    meta = {i["id"]: i for i in read_json(lf.scene.root / "scene.json")["instances"]}
    w2c = lf.scene.frames[view].camera.w2c
    tally: dict[str, list[int]] = {}
    questions = []
    for q in lf.scene.queries:
        if not q.ambiguous:
            continue
        d = Dialogue(lf, view=view)
        first = d.say(q.text)
        if first.kind != "question":
            continue
        gts = [mapping.get(c.track_id, 0) for c in first.candidates]
        if len(gts) < 3 or 0 in gts or len(set(gts)) != len(gts):
            continue
        questions.append(first.text)
        box = {g: np.asarray(meta[g]["aabb_world"], np.float64) for g in gts}
        centre = {g: b.mean(0) for g, b in box.items()}
        cam = {g: c @ w2c[:3, :3].T + w2c[:3, 3] for g, c in centre.items()}
        value = {
            "x": {g: cam[g][0] for g in gts},
            "depth": {g: float(np.linalg.norm(cam[g])) for g in gts},
            "volume": {g: float(np.prod(box[g][1] - box[g][0])) for g in gts},
        }
        replies = {r: (max if hi else min)(gts, key=value[k].get) for r, (k, hi) in SPATIAL_REPLIES.items()}
        for field_name, template in (("color", "the {} one"), ("surface", "the one on the {}")):
            vals = [meta[g].get(field_name) for g in gts]
            for g, v in zip(gts, vals, strict=True):
                if v and vals.count(v) == 1 and " " not in v:
                    replies[template.format(v)] = g
        for reply, expected in replies.items():
            d = Dialogue(lf, view=view)
            d.say(q.text)
            turn = d.say(reply)
            got = mapping.get(turn.result.track_id, 0) if turn.kind == "answer" and turn.result else None
            kind = reply if reply in SPATIAL_REPLIES else template_kind(reply)
            tally.setdefault(kind, []).append(int(got == expected))
    return {
        "view": view,
        "questions": len(questions),
        "example_questions": questions[:3],
        "correct": {k: f"{sum(v)}/{len(v)}" for k, v in tally.items()},
        "accuracy": {k: round(sum(v) / len(v), 3) for k, v in tally.items()},
    }


def template_kind(reply: str) -> str:
    return "the one on the <surface>" if reply.startswith("the one on the") else "the <colour> one"


def fit_and_eval(
    scene: Path, run: Path, work: Path, fast: bool, stage_cmds: list[list[str]] | None = None
) -> dict:
    """Fit ``run`` (``saaf fit``, or the given stage commands for a sweep point) and evaluate it, each in a
    fresh process under the memory sampler. A run that already has its field is not fitted again: saaf
    fit would redo every stage whose config gained a field since (another change's new setting), and the
    costs are those of its first fit, sampled into WORK/<name>.rss then."""
    name = run.name
    rss = work / f"{name}.rss"
    fit_s = None
    if not (run / "field" / "language.pt").is_file():
        cmds = stage_cmds or [[*SAAF, "fit", str(scene), "--out", str(run), *(["--fast"] if fast else [])]]
        fit_s = sum(_run_sampled(c, work / f"{name}.fit{k}.log", rss) for k, c in enumerate(cmds))
    eval_s = None
    if not (run / "eval" / "metrics.json").is_file():
        # SaaF only: the baselines' own training would dominate the cost this benchmark reports.
        eval_cmd = [*SAAF, "eval", str(run), "--no-baselines", "--examples", "1"]
        eval_s = _run_sampled(eval_cmd, work / f"{name}.eval.log", rss)
    samples = _samples(rss)
    return {
        "stages": _stage_costs(run, samples),
        "fit_wall_s_this_call": None if fit_s is None else round(fit_s, 1),
        "eval_seconds": None if eval_s is None else round(eval_s, 1),
        "peak_mib": round(max((kb for _, kb in samples), default=0) / 1024, 1),
        **_quality(run),
    }


def _commit() -> str:
    """The commit whose code the fit runs. saaf imported from a snapshot outside this checkout (PYTHONPATH
    to a ``git archive`` of one commit, so that others' edits to a shared checkout cannot reach a fit
    that runs for an hour) names it in a COMMIT file beside its src/; else the checkout's commit (short),
    "+dirty" when tracked files differ from it."""
    import saaf

    pkg = Path(saaf.__file__).resolve().parent
    if not pkg.is_relative_to(ROOT.parent):
        mark = pkg.parent.parent / "COMMIT"
        return mark.read_text().strip() if mark.is_file() else f"unknown (saaf from {pkg})"

    def git(*a: str) -> str:
        return subprocess.run(["git", *a], cwd=ROOT, capture_output=True, text=True).stdout.strip()

    return git("rev-parse", "--short", "HEAD") + ("+dirty" if git("status", "--porcelain", "-uno") else "")


def sweep_run(base: Path, d: int) -> Path:
    """A copy of ``base`` holding only the stages the sweep reuses (the autoencoder and field are redone)."""
    out = base.with_name(f"{base.name}_d{d}")
    if not out.exists():
        out.mkdir()
        for stage in REUSED:
            shutil.copytree(base / stage, out / stage)
        manifest = read_json(base / "run.json")
        manifest["stages"] = {k: v for k, v in manifest["stages"].items() if k in REUSED}
        write_json(out / "run.json", manifest)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--counts", type=int, nargs="+", default=[10, 30])
    ap.add_argument("--dims", type=int, nargs="*", default=[3, 8, 16, 32])
    ap.add_argument(
        "--views",
        type=int,
        nargs="+",
        default=[96],
        help="views of each room (one for all, or one per count)",
    )
    ap.add_argument("--max-rss-gib", type=float, default=None, help="stop a stage past this resident memory")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fast", action="store_true", help="the fast preset (saaf fit --fast)")
    ap.add_argument(
        "--sweep-only", action="store_true", help="only the sweep (the fitted run evaluated by another call)"
    )
    ap.add_argument("--spatial", action="store_true", help="also score the look-alike dialogues")
    ap.add_argument("--work", type=Path, default=Path("/tmp/saaf-room-bench"))
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "room_bench_fast.json")
    args = ap.parse_args()
    global MAX_RSS_GIB
    MAX_RSS_GIB = args.max_rss_gib
    if len(args.views) not in (1, len(args.counts)):
        ap.error("--views: one number, or one per --counts")
    views = args.views * len(args.counts) if len(args.views) == 1 else args.views
    views_of = dict(zip(args.counts, views, strict=True))
    args.work.mkdir(parents=True, exist_ok=True)
    result: dict = {
        "benchmark": "room_bench",
        "preset": "offline (SIMULATED image encoder)" + (" fast" if args.fast else ""),
        "scene": f"saaf synth --layout room --seed {args.seed} (views and size per room)",
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "threads": 1},
        "date": time.strftime("%Y-%m-%d"),
        "rooms": {},
    }
    if args.out.is_file():
        result["rooms"] = read_json(args.out).get("rooms", {})
    for n in args.counts:
        scene = args.work / f"room{n}"
        if not (scene / "scene.json").is_file():
            t0 = time.time()
            synth = ["synth", str(scene), "--layout", "room", "--count", str(n), "--views", str(views_of[n])]
            subprocess.run(
                [*SAAF, *synth, "--seed", str(args.seed)],
                check=True,
                env={**os.environ, "OMP_NUM_THREADS": "1"},
            )
            synth_s = time.time() - t0
        else:
            synth_s = read_json(scene / "scene.json")["synth"]["seconds"]
        meta = read_json(scene / "scene.json")
        room = result["rooms"].setdefault(str(n), {})
        room["objects"] = sum(i.get("kind") == "object" for i in meta["instances"])
        room["synth_seconds"] = synth_s
        from saaf.scene.load import SceneSpec

        camera = SceneSpec(scene).load().frames[0].camera
        room["image_size"] = [camera.width, camera.height]
        room["views"] = meta["synth"]["views"]
        run = args.work / f"run{n}"
        if "load" not in room or not (run / "field" / "language.pt").is_file():
            room["load"] = os.getloadavg()  # at the fit's start: a later call reusing the fit keeps it
        if not args.sweep_only:
            if not (run / "field" / "language.pt").is_file():
                room["commit"] = _commit()
            room["fit"] = fit_and_eval(scene, run, args.work, args.fast)
            room["load_after_fit_eval"] = os.getloadavg()
            write_json(args.out, result)
        if args.spatial:
            room["spatial_dialogue"] = spatial_check(run)
            write_json(args.out, result)
        room.setdefault("sweep", {})
        manifest = read_json(run / "run.json")["stages"]
        base_dim = manifest["autoencoder"]["summary"]["code_dim"]
        steps = manifest["field"]["config"]["steps"]
        if "fit" in room:
            room["fit"]["code_dim"] = base_dim
        for d in args.dims:
            if d == base_dim and "fit" in room:  # the fit itself is this point of the sweep
                room["sweep"][str(d)] = {**room["fit"], "reused": "the fit"}
                continue
            sr = sweep_run(run, d)
            # Calibration is a stage of its own (since ad99795): eval reads its thresholds.
            cmds = [
                [*SAAF, "autoencoder", str(sr), "--code-dim", str(d)],
                [*SAAF, "calibration", str(sr)],
                [*SAAF, "field", str(sr), "--steps", str(steps)],
            ]
            room["sweep"][str(d)] = fit_and_eval(scene, sr, args.work, args.fast, cmds)
            room["sweep"][str(d)]["load"] = os.getloadavg()
            write_json(args.out, result)
            print(f"room {n}, d={d}: {room['sweep'][str(d)]['saaf_miou']:.3f} mIoU", flush=True)


if __name__ == "__main__":
    main()
