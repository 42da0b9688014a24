"""The scene suite: fit + eval on scene families the defaults were never tuned on (results/suite_bench_*).

Run: .venv/bin/python benchmarks/suite_bench.py [--full] [--families F ...] [--seeds 11 12] [--force]

Each family is a fixed set of catalogue objects and synth options (background as id 0 as other tools write
it, or as instances; 15-object clutter; small objects; look-alike groups of three; other surfaces and
light). Per scene (family x seed) it synthesises the scene, runs ``saaf fit --preset offline`` (``--fast``
by default, ``--full`` for the full preset) and ``saaf eval --views test`` twice: with the scene's own
queries.json and with the family's held-out paraphrases (benchmarks/suite/*.json), resolved from catalogue
names to the scene's ids here, at bench time. A paraphrase equal to one of the run's training labels is
dropped (and counted), so no stage and no threshold ever sees a scored wording.

Results are written after every scene; a scene already in the results file is skipped unless --force
(resumable). The offline preset SIMULATES the image encoder: these figures measure everything around it.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from saaf.app.fit import fit
from saaf.errors import SaafError
from saaf.eval.evaluate import EvalConfig, run_eval
from saaf.eval.metrics import mean
from saaf.io import read_json, write_json
from saaf.pipeline import Run
from saaf.scene.synth import CATALOGUE, synthesize
from saaf.scene.synth.generate import BACKGROUND
from saaf.scene.synth.stats import scene_stats

ROOT = Path(__file__).resolve().parent
SUITE = ROOT / "suite"

# family -> synth options and the query files (benchmarks/suite/) it is scored with.
FAMILIES: dict[str, dict[str, Any]] = {
    "apples_mugs": {
        "synth": {
            "objects": ["red_apple", "green_apple", "red_mug", "blue_mug", "lemon", "bread", "duck"],
            "background": "zero",
        },
        "queries": ["apples_mugs"],
    },
    "cans_bottles": {
        "synth": {
            "objects": ["red_can", "blue_can", "water_bottle", "wine_bottle", "cereal", "milk", "lemon"],
            "background": "zero",
        },
        "queries": ["cans_bottles"],
    },
    "balls_mugs": {
        "synth": {
            "objects": [
                "soccer_ball",
                "tennis_ball",
                "basketball",
                "red_ball",
                "red_mug",
                "white_mug",
                "duck",
            ],
            "background": "zero",
        },
        "queries": ["balls_mugs"],
    },
    "clutter15": {
        "synth": {
            "objects": [
                *("red_apple", "green_apple", "yellow_apple", "red_can", "blue_can", "green_can"),
                *("tennis_ball", "red_ball", "blue_ball", "lemon", "lime", "bread", "red_mug", "blue_mug"),
                "duck",
            ],
            "layout": "clutter",
            "background": "zero",
        },
        "queries": ["clutter"],
    },
    "small": {
        "synth": {
            "objects": ["red_apple", "green_apple", "lime", "plum", "golf_ball", "lemon", "red_mug"],
            "small": 3,
            "background": "zero",
        },
        "queries": ["small"],
    },
    "lookalikes3": {
        "synth": {
            "objects": [
                *("red_apple", "green_apple", "yellow_apple", "red_can", "blue_can", "green_can"),
                *("red_mug", "blue_mug", "white_mug"),
            ],
            "background": "zero",
        },
        "queries": ["lookalikes"],
    },
    "apples_mugs_inst": {
        "synth": {
            "objects": ["red_apple", "green_apple", "red_mug", "blue_mug", "lemon", "bread", "duck"],
            "background": "instances",
        },
        "queries": ["apples_mugs", "surfaces"],
    },
    "bottles_styled": {
        "synth": {
            "objects": [
                *("water_bottle", "wine_bottle", "beer_bottle", "cereal", "milk", "bread", "red_apple"),
                "soccer_ball",
            ],
            "style": "varied",
            "background": "instances",
        },
        "queries": ["bottles_breakfast", "surfaces"],
    },
    "kitchen_clutter_styled": {
        "synth": {
            "objects": [
                *("cereal", "milk", "bread", "red_can", "blue_can", "white_mug", "blue_mug", "lemon"),
                *("green_apple", "water_bottle"),
            ],
            "layout": "clutter",
            "style": "varied",
            "background": "instances",
        },
        "queries": ["kitchen", "surfaces"],
    },
}
SEEDS = [11, 12]

# Per query set: (column, metrics key) of the table and the suite mean.
COLUMNS = [
    ("SaaF mIoU", "saaf_miou"),
    ("raw mIoU", "raw_miou"),
    ("LangSplat mIoU", "langsplat_miou"),
    ("AUROC", "auroc"),
    ("amb. acc.", "ambiguity_accuracy"),
    ("clar. recall", "clarification_recall"),
    ("specific at IoU 0", "specific_at_iou0"),
]


def load_query_sets(names: list[str]) -> list[dict[str, Any]]:
    """The family's paraphrases, with every object name checked against the catalogue."""
    known = set(CATALOGUE) | set(BACKGROUND)
    out = []
    for name in names:
        path = SUITE / f"{name}.json"
        data = read_json(path)
        for q in data["queries"]:
            bad = [o for o in q["objects"] if o not in known]
            if bad:
                raise SaafError(path, f"query {q['text']!r} names unknown object(s) {', '.join(bad)}")
            out.append(q)
    return out


def resolve_queries(
    queries: list[dict[str, Any]], scene_json: dict, training_labels: set[str]
) -> tuple[list[dict[str, Any]], dict[str, list[str]]]:
    """Catalogue names -> the scene's ids (SCENE_FORMAT queries); ambiguous = 2+ present objects fit.

    Returns the queries and what was dropped: queries none of whose objects is in the scene, and
    wordings equal to a training label of the run (they would not be held out).
    """
    ids = {i["name"]: i["id"] for i in scene_json["instances"] if "name" in i}
    out, absent, seen = [], [], []
    for q in queries:
        present = sorted({ids[o] for o in q["objects"] if o in ids})
        if not present:
            absent.append(q["text"])
        elif q["text"].casefold() in training_labels:
            seen.append(q["text"])
        else:
            out.append({"text": q["text"], "ids": present, "ambiguous": len(present) > 1})
    return out, {"absent_objects": absent, "training_label": seen}


def training_labels(run: Run) -> set[str]:
    """Every label text the labeller gave any track (casefolded)."""
    labels = read_json(run.require("labels") / "labels.json")
    return {lab["text"].casefold() for inst in labels["instances"] for lab in inst["labels"]}


def split_objects(run: Run, merged: bool = False) -> dict[str, list[int]]:
    """Object tracks sharing their first label (an object split in two, or two named alike): label -> ids.
    ``merged``: instances instead of tracks, a fragment (labels.json ``part_of``) counted as its root."""
    labels = read_json(run.require("labels") / "labels.json")
    by_label: dict[str, list[int]] = {}
    for inst in labels["instances"]:
        if merged and inst.get("part_of") is not None:
            continue
        if inst.get("kind", "object") == "object" and inst["labels"]:
            by_label.setdefault(inst["labels"][0]["text"].casefold(), []).append(inst["track_id"])
    return {t: ids for t, ids in sorted(by_label.items()) if len(ids) > 1}


def merged_parts(run: Run) -> dict[str, int]:
    """Fragment track -> its root track, as the labels stage wrote them (labels.json ``part_of``)."""
    labels = read_json(run.require("labels") / "labels.json")
    return {
        str(i["track_id"]): int(i["part_of"]) for i in labels["instances"] if i.get("part_of") is not None
    }


def code_commit() -> str:
    """HEAD's short hash, '+dirty' when src/ differs from it (the code a row was fitted with)."""
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(["git", "diff", "--quiet", "HEAD", "--", "src"], cwd=ROOT.parent).returncode
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+dirty" if dirty else "")


# The code the rows are fitted with: taken once, when the bench starts (a later commit is not loaded).
COMMIT = {"code": "unknown"}


def track_kinds(run: Run) -> dict[int, str]:
    """Track id -> its kind in tracks.json ("object" or "background")."""
    tracks = read_json(run.require("tracks") / "tracks.json")["tracks"]
    return {int(t["id"]): str(t.get("kind", "object")) for t in tracks}


def iou0_cause(answer: dict[str, Any], kinds: dict[int, str], to_gt: dict[str, int]) -> str:
    """Why a specific query scored IoU 0: flagged (no mask), or the track its mask came from."""
    if answer.get("flagged"):
        return "flagged ambiguous"
    track = answer.get("track")
    if track is None:
        return "no track"
    kind = kinds.get(int(track), "unknown")
    return f"wrong region: {kind} track {track} (ground-truth id {to_gt.get(str(track), 'none')})"


def query_set_metrics(metrics: dict[str, Any], kinds: dict[int, str] | None = None) -> dict[str, Any]:
    """The suite's figures from one eval's metrics.json (kinds: track id -> kind, from tracks.json)."""
    m = metrics["methods"]
    s = m["saaf"]
    per_query = s["per_query_iou"]
    at_zero = sorted(t for t, v in per_query.items() if v is not None and v <= 1e-6)
    answers = {a["text"]: a for a in s.get("answers", [])}
    to_gt = {str(k): v for k, v in (metrics.get("track_to_gt") or {}).items()}
    queries = metrics["queries"]
    return {
        "queries": len(queries),
        "specific": len(metrics["specific"]),
        "ambiguous": sum(bool(q["ambiguous"]) for q in queries),
        "saaf_miou": s["miou"],
        "saaf_miou_objects": s.get("miou_objects"),
        "raw_miou": m["raw"]["miou"] if "raw" in m else None,
        "langsplat_miou": m["langsplat"]["miou"] if "langsplat" in m else None,
        "auroc": s["ambiguity"]["auroc"],
        "ambiguity_accuracy": s["ambiguity"]["accuracy"],
        "raw_auroc": (m.get("raw", {}).get("ambiguity") or {}).get("auroc"),
        "clarification_recall": s["clarification_recall"],
        "specific_at_iou0": len(at_zero),
        # Why each such query got nothing: flagged as ambiguous (no mask) or a mask on the wrong region,
        # and which track (object or background surface) that mask came from.
        "iou0_queries": {t: iou0_cause(answers.get(t, {}), kinds or {}, to_gt) for t in at_zero},
        "iou0_background_track": sum(
            (kinds or {}).get(int(answers.get(t, {}).get("track") or 0)) == "background"
            and not answers.get(t, {}).get("flagged")
            for t in at_zero
        ),
        # Why each answer's verdict is what it is (QueryResult.reason: scorer, one candidate, surfaces).
        "reasons": {
            r: sum(a.get("reason") == r for a in answers.values())
            for r in sorted({str(a.get("reason")) for a in answers.values() if a.get("reason")})
        },
        "per_query_iou": per_query,
    }


def bench_scene(family: str, seed: int, work: Path, fast: bool) -> dict[str, Any]:
    spec = FAMILIES[family]
    key = f"{family}_s{seed}"
    scene = work / "scenes" / key
    synth_args = {"seed": seed, **spec["synth"]}
    t0 = time.perf_counter()
    # The options a scene was made with sit beside it: a family whose definition changed is remade.
    made_with = work / "scenes" / f".{key}.synth.json"
    if not made_with.is_file() or read_json(made_with) != synth_args or not (scene / "scene.json").is_file():
        synthesize(scene, progress=False, **synth_args)
        write_json(made_with, synth_args)
    synth_s = time.perf_counter() - t0
    scene_json = read_json(scene / "scene.json")
    stats = scene_stats(scene)

    run_dir = work / "runs" / f"{key}_{'fast' if fast else 'full'}"
    load_before = [round(x, 2) for x in os.getloadavg()]
    t0 = time.perf_counter()
    results = fit(scene, run_dir, preset="offline", fast=fast)
    fit_s = time.perf_counter() - t0
    load_after = [round(x, 2) for x in os.getloadavg()]
    run = Run.open(run_dir)

    sets: dict[str, Any] = {}
    queries, dropped = resolve_queries(load_query_sets(spec["queries"]), scene_json, training_labels(run))
    qfile = work / "queries" / f"{key}.json"
    write_json(qfile, queries)
    eval_s = {}
    for name, qpath in (("own", None), ("paraphrases", qfile)):
        t0 = time.perf_counter()
        res = run_eval(run, EvalConfig(views="test", queries=str(qpath) if qpath else None))
        eval_s[name] = time.perf_counter() - t0
        metrics = read_json(res.dir / "metrics.json")
        # RUN/eval holds the last evaluation only: keep each query set's metrics beside the run.
        shutil.copyfile(res.dir / "metrics.json", run_dir / f"metrics_{name}.json")
        sets[name] = query_set_metrics(metrics, track_kinds(run))
    sets["paraphrases"]["dropped"] = dropped
    return {
        "family": family,
        "seed": seed,
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "commit": COMMIT["code"],
        "load_1min": {"fit_start": load_before[0], "fit_end": load_after[0]},
        "split_objects": split_objects(run),
        "merged_parts": merged_parts(run),
        "split_instances": split_objects(run, merged=True),
        "synth": {k: v for k, v in scene_json["synth"].items() if k not in ("light",)},
        "background": spec["synth"]["background"],
        "scene_stats": {k: v for k, v in stats.items() if k != "per_object"},
        "object_best_view_px": {k: v["best_view_px"] for k, v in stats["per_object"].items()},
        "own": sets["own"],
        "paraphrases": sets["paraphrases"],
        "stage_seconds": {r.name: round(r.seconds, 1) for r in results},
        "stages_skipped": [r.name for r in results if r.skipped],
        "synth_seconds": round(synth_s, 1),
        "fit_seconds": round(fit_s, 1),
        "eval_seconds": {k: round(v, 1) for k, v in eval_s.items()},
    }


def rescore(row: dict[str, Any], run_dir: Path) -> dict[str, Any]:
    """A row's query-set figures again from the metrics its run kept (no fit, no eval): new bookkeeping."""
    run = Run.open(run_dir)
    kinds = track_kinds(run)
    out = {
        **row,
        "split_objects": split_objects(run),
        "merged_parts": merged_parts(run),
        "split_instances": split_objects(run, merged=True),
    }
    for name in ("own", "paraphrases"):
        sets = query_set_metrics(read_json(run_dir / f"metrics_{name}.json"), kinds)
        if "dropped" in row[name]:
            sets["dropped"] = row[name]["dropped"]
        out[name] = sets
    return out


def suite_mean(scenes: dict[str, dict]) -> dict[str, dict[str, float]]:
    """Mean over scenes of every table figure, per query set (a scene without a figure is left out)."""
    out: dict[str, dict[str, float]] = {}
    for qs in ("own", "paraphrases"):
        out[qs] = {}
        for _, k in COLUMNS:
            vals = [r[qs][k] for r in scenes.values() if r[qs].get(k) is not None]
            out[qs][k] = mean(float(v) for v in vals) if vals else float("nan")
        out[qs]["saaf_minus_raw_miou"] = out[qs]["saaf_miou"] - out[qs]["raw_miou"]
    out["fit_seconds"] = {"mean": mean(r["fit_seconds"] for r in scenes.values())}
    return out


def markdown(scenes: dict[str, dict], means: dict) -> str:
    head = "| scene | bg | " + " | ".join(f"own {c}" for c, _ in COLUMNS[:4])
    head += " | " + " | ".join(f"para {c}" for c, _ in COLUMNS) + " | fit s |"
    lines = [head, "|" + "---|" * (3 + 4 + len(COLUMNS))]

    def cell(v) -> str:
        return "n/a" if v is None or (isinstance(v, float) and np.isnan(v)) else (
            f"{v:.3f}" if isinstance(v, float) else str(v))  # fmt: skip

    for key, r in [*scenes.items(), ("**mean**", {**means, "background": "", "fit_seconds": None})]:
        own = [cell(r["own"][k]) for _, k in COLUMNS[:4]]
        para = [cell(r["paraphrases"][k]) for _, k in COLUMNS]
        fit_s = cell(r["fit_seconds"]) if r["fit_seconds"] is not None else cell(means["fit_seconds"]["mean"])
        lines.append(f"| {key} | {r['background']} | " + " | ".join(own + para) + f" | {fit_s} |")
    return "\n".join(lines)


def write_results(path: Path, scenes: dict[str, dict], fast: bool, load_start: tuple) -> dict:
    means = suite_mean(scenes) if scenes else {}
    out = {
        "benchmark": "suite_bench",
        "preset": "offline (SIMULATED image encoder)" + (" fast" if fast else " full"),
        "views": "held-out (every 8th)",
        "machine": {
            "platform": platform.platform(),
            "nproc": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "torch": torch.__version__,
            "load_at_start": list(load_start),
            "load_now": list(os.getloadavg()),
        },
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "families": {f: FAMILIES[f] for f in sorted({r["family"] for r in scenes.values()})},
        "scenes": scenes,
        "mean": means,
        # The suite mean per seed (a seed's scenes only), beside the mean over every scene above.
        "mean_per_seed": {
            str(seed): suite_mean({k: r for k, r in scenes.items() if r["seed"] == seed})
            for seed in sorted({r["seed"] for r in scenes.values()})
        },
    }
    if means:
        p, own = means["paraphrases"], means["own"]
        out["checks"] = {
            "paraphrase_saaf_miou_ge_0.85": p["saaf_miou"] >= 0.85,
            "paraphrase_saaf_ge_raw_plus_0.05": p["saaf_minus_raw_miou"] >= 0.05,
            "paraphrase_auroc_ge_0.93": p["auroc"] >= 0.93,
            "paraphrase_accuracy_ge_0.88": p["ambiguity_accuracy"] >= 0.88,
            "paraphrase_clarification_recall_ge_0.95": p["clarification_recall"] >= 0.95,
            "own_saaf_ge_raw_plus_0.05": own["saaf_minus_raw_miou"] >= 0.05,
        }
    other = path.with_name(
        path.name.replace("_fast", "_full") if fast else path.name.replace("_full", "_fast")
    )
    if means and other != path and other.is_file():
        # The check that --fast stays within 0.05 of the full preset, on the scenes both ran.
        theirs = read_json(other)["scenes"]
        common = sorted(set(theirs) & set(scenes))
        if common:
            sign = 1.0 if fast else -1.0  # always fast minus full, whichever file this is
            diffs = {
                f"{qs}_{k}": mean(sign * (scenes[s][qs][k] - theirs[s][qs][k]) for s in common)
                for qs, k in (("paraphrases", "saaf_miou"), ("paraphrases", "auroc"), ("own", "saaf_miou"))
            }
            out["fast_minus_full"] = {"scenes": common, **diffs}
            out["checks"]["fast_within_0.05_of_full"] = all(abs(v) <= 0.05 for v in diffs.values())
    write_json(path, out)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    preset = ap.add_mutually_exclusive_group()
    preset.add_argument("--fast", action="store_true", default=True, help="the fast offline preset (default)")
    preset.add_argument("--full", action="store_true", help="the full offline preset (slow on a CPU)")
    ap.add_argument("--families", nargs="+", default=list(FAMILIES), choices=list(FAMILIES), metavar="F")
    ap.add_argument("--seeds", type=int, nargs="+", default=SEEDS, help="scene seeds per family")
    ap.add_argument("--force", action="store_true", help="rerun scenes already in the results file")
    ap.add_argument(
        "--rescore",
        action="store_true",
        help="recompute the results file's rows from the metrics their runs kept in --work (no fit, no eval)",
    )
    ap.add_argument(
        "--work", type=Path, default=ROOT / "results" / "tmp" / "suite", help="scenes and runs go here"
    )
    ap.add_argument(
        "--out", type=Path, default=None, help="results file (default results/suite_bench_<preset>.json)"
    )
    args = ap.parse_args()
    fast = not args.full
    path = args.out or ROOT / "results" / f"suite_bench_{'fast' if fast else 'full'}.json"
    scenes: dict[str, dict] = read_json(path)["scenes"] if path.is_file() else {}
    load_start = os.getloadavg()
    COMMIT["code"] = code_commit()
    if args.rescore:
        for key, row in list(scenes.items()):
            if row["family"] in args.families and row["seed"] in args.seeds:
                run_dir = args.work / "runs" / f"{key}_{'fast' if fast else 'full'}"
                if (run_dir / "metrics_paraphrases.json").is_file():
                    scenes[key] = rescore(row, run_dir)
                else:
                    print(f"{key}: no {run_dir}/metrics_paraphrases.json: row left as it was")
        args.families = []  # nothing to fit
    for family in args.families:
        for seed in args.seeds:
            key = f"{family}_s{seed}"
            if key in scenes and not args.force:
                print(f"{key}: in {path.name} already (--force reruns it)")
                continue
            t0 = time.perf_counter()
            try:
                scenes[key] = bench_scene(family, seed, args.work, fast)
            except SaafError as e:  # e.g. an object fell off the table for this seed: say so, go on
                print(f"{key}: skipped: {e}", flush=True)
                continue
            out = write_results(path, scenes, fast, load_start)  # after every scene: resumable
            p = scenes[key]["paraphrases"]
            print(
                f"{key}: {time.perf_counter() - t0:.0f} s, paraphrases SaaF {p['saaf_miou']:.3f} raw "
                f"{p['raw_miou']:.3f} AUROC {p['auroc']:.3f}, {p['specific_at_iou0']} specific at IoU 0",
                flush=True,
            )
    if scenes:
        out = write_results(path, scenes, fast, load_start)
        print(markdown(scenes, out["mean"]))
        print(json.dumps(out.get("checks", {})))


if __name__ == "__main__":
    main()
