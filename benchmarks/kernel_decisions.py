"""Do the CPU's kernels change what saaf answers? One scene and seed, fitted under each kernel family, every
answer compared.

Run: .venv/bin/python benchmarks/kernel_decisions.py --seeds 0 1 2 --work /tmp/kernels
     [--kernels avx2 default] [--out benchmarks/results/kernel_decisions.json] [--compare-only]

Per seed: ``saaf synth --seed S`` (the built-in table top), then ``saaf fit --fast`` and ``saaf eval
--no-baselines`` in fresh processes under ``ATEN_CPU_CAPABILITY=k`` for each kernel family k, one thread.
The trained spaces differ between kernels (docs/DESIGN.md: training is chaotic); what is compared is what a
user sees: each query's ambiguity verdict, its candidate set and the track it answers with, and the
figures. ``--compare-only`` reads fitted runs already in WORK.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
from pathlib import Path

from saaf.io import read_json, write_json

ROOT = Path(__file__).resolve().parent
SAAF = str(Path(sys.executable).parent / "saaf")


def _saaf(args: list[str], log: Path, kernel: str | None = None) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    if kernel:
        env["ATEN_CPU_CAPABILITY"] = kernel
    with log.open("w") as out:
        rc = subprocess.run([SAAF, *args], stdout=out, stderr=subprocess.STDOUT, env=env).returncode
    if rc != 0:
        raise SystemExit(f"saaf {' '.join(args)} failed ({rc}); see {log}")


def _candidates(answer: dict) -> list[int]:
    return sorted(answer.get("candidate_ids") or [])


def _decision(answer: dict) -> list:
    """[ambiguous?, the track answered with]."""
    return [answer["flagged"], answer.get("track")]


def compare(runs: dict[str, Path]) -> dict:
    """Figures per kernel and the answers on which the kernels agree (the first kernel is the reference)."""
    metrics = {k: read_json(r / "eval" / "metrics.json") for k, r in runs.items()}
    saaf = {k: m["methods"]["saaf"] for k, m in metrics.items()}
    answers = {k: {a["text"]: a for a in s["answers"]} for k, s in saaf.items()}
    ref, *others = list(runs)
    out = {
        "figures": {
            k: {
                "miou": s["miou"],
                "auroc": s["ambiguity"]["auroc"],
                "clarification_recall": s["clarification_recall"],
                "centroid_error_m": s["centroid_error_m"],
                "box_iou": s["box_iou"],
            }
            for k, s in saaf.items()
        },
        "queries": len(answers[ref]),
        "same_tracks_to_ground_truth": all(
            metrics[k]["track_to_gt"] == metrics[ref]["track_to_gt"] for k in others
        ),
    }
    for k in others:
        a, b = answers[ref], answers[k]
        common = sorted(set(a) & set(b))
        out[f"{ref}_vs_{k}"] = {
            "same_verdict": sum(a[t]["flagged"] == b[t]["flagged"] for t in common),
            "same_candidates": sum(_candidates(a[t]) == _candidates(b[t]) for t in common),
            "same_track": sum(a[t].get("track") == b[t].get("track") for t in common),
            "differ": [
                {"text": t, ref: _decision(a[t]), k: _decision(b[t])}
                for t in common
                if a[t]["flagged"] != b[t]["flagged"] or a[t].get("track") != b[t].get("track")
            ],
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--kernels", nargs="+", default=["avx2", "default"])
    ap.add_argument("--work", type=Path, default=Path("/tmp/saaf-kernels"))
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "kernel_decisions.json")
    ap.add_argument("--compare-only", action="store_true", help="compare runs already fitted in --work")
    ap.add_argument("--note", default="", help="free text kept in the JSON (the code the fits ran, the load)")
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    per_seed = {}
    for seed in args.seeds:
        scene = args.work / f"scene{seed}"
        runs = {k: args.work / f"run{seed}_{k}" for k in args.kernels}
        if not args.compare_only:
            if not scene.is_dir():
                _saaf(["synth", str(scene), "--seed", str(seed)], args.work / f"synth{seed}.log")
            for k, run in runs.items():
                _saaf(["fit", str(scene), "--out", str(run), "--fast"], args.work / f"fit{seed}_{k}.log", k)
                _saaf(["eval", str(run), "--no-baselines"], args.work / f"eval{seed}_{k}.log", k)
        per_seed[str(seed)] = compare(runs)
        print(seed, {k: v for k, v in per_seed[str(seed)].items() if k != "figures"})
    write_json(
        args.out,
        {
            "benchmark": "kernel_decisions",
            "scene": "saaf synth --seed S (built-in table top), saaf fit --fast, saaf eval --no-baselines",
            "preset": "offline (SIMULATED image encoder) fast",
            "kernels": args.kernels,
            "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "threads": 1},
            "seeds": per_seed,
            "note": args.note,
        },
    )


if __name__ == "__main__":
    main()
