"""Relations, plurals, negation, counts and absence (issue 24): queries generated from a scene's own 3D boxes,
answered by the query model (saaf.query.compose), scored per kind (saaf.eval.kinds); and the plain
noun-phrase figures of the same runs with and without the model (the absence test must not move them).

Run: .venv/bin/python benchmarks/relations_bench.py RUN [RUN ...] --out results.json [--queries-dir DIR]
     .venv/bin/python benchmarks/relations_bench.py --suite apples_mugs_s11 cans_bottles_s11 --work DIR ...

A RUN is a fitted run folder; its scene must be in the docs/SCENE_FORMAT.md layout with ``aabb_world`` per
instance (any tool's, not only ``saaf synth``'s). ``--suite KEY``: a scene family of
benchmarks/suite_bench.py at a seed (``family_sSEED``), synthesised and fitted (fast preset) under
``--work`` unless already there; its held-out paraphrases are then scored as the plain queries.

The generator (:func:`generate`) reads only scene.json (labels, categories, colours, ``kind``, boxes) and the
cameras of the held-out views; a query is kept only when the geometry answers it clearly (the nearest
candidate at most 0.7x as far as the next, a superlative 1.3x the runner-up, a leftmost candidate 0.08 of
the image width from the next), so that a wrong relation cannot score by chance. No threshold of saaf is
set from these queries.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from saaf.errors import SaafError
from saaf.eval.kinds import KindQuery, kind_figures, score_kinds
from saaf.eval.metrics import mask_iou, mean
from saaf.io import read_json, write_json
from saaf.pipeline import Run
from saaf.query.relations import box_gap, view_coords

ROOT = Path(__file__).resolve().parent
# Everyday things; a name is asked for only when none of its words is a word of the scene's names.
ABSENT = [
    "a banana", "a wine bottle", "a toothbrush", "a teddy bear", "the television remote", "a laptop",
    "a pair of scissors", "a pineapple", "a potted plant", "a stapler", "a candle", "a book", "a frying pan",
    "a baseball cap",
]  # fmt: skip
CLEAR = 0.7  # the nearest candidate at most this x as far as the next
BIGGER = 1.3  # a superlative's winner at least this x the runner-up
SIDE = 0.08  # normalised image x between a view-relative winner and the next


def _plural(noun: str) -> str:
    if noun.endswith(("s", "x", "ch", "sh")):
        return noun + "es"
    if noun.endswith("y") and noun[-2:-1] not in "aeiou":
        return noun[:-1] + "ies"
    return noun + "s"


def _words(*texts: str) -> set[str]:
    return {w for t in texts for w in str(t).lower().replace("_", " ").split()}


def _clear_min(values: list[float]) -> int | None:
    """Index of the smallest value when it is clearly the smallest (<= CLEAR x the next), else None."""
    order = np.argsort(values)
    if len(values) < 2 or values[order[1]] <= 0:
        return None
    return int(order[0]) if values[order[0]] <= CLEAR * values[order[1]] else None


def generate(scene_json: dict[str, Any], w2c: np.ndarray, view: int) -> list[KindQuery]:
    """Queries of every kind the boxes of ``scene_json`` answer clearly; view-relative ones in the camera
    ``w2c`` of ``view``."""
    inst = [i for i in scene_json["instances"] if i.get("aabb_world") is not None]
    objects = [i for i in inst if i.get("kind", "object") == "object"]
    surfaces = [
        i for i in inst if i.get("kind") == "background" and i.get("category") not in ("wall", "floor")
    ]
    box = {int(i["id"]): np.asarray(i["aabb_world"], np.float64) for i in inst}
    groups: dict[str, list[dict]] = {}
    for o in objects:
        groups.setdefault(o.get("category") or o["label"], []).append(o)
    unique = [g[0] for g in groups.values() if len(g) == 1]
    out: list[KindQuery] = []
    prox = ["the {c} closest to the {a}", "the {c} next to the {a}", "which {c} is nearest to the {a}"]
    n = 0
    for cat, members in sorted(groups.items()):
        ids = [int(m["id"]) for m in members]
        if len(members) < 2:
            out.append(KindQuery(f"how many {_plural(cat)} are there", ids, "count", count=1))
            continue
        # Plurals and counts.
        out.append(KindQuery(f"all the {_plural(cat)}", ids, "plural"))
        out.append(KindQuery(f"both {_plural(cat)}" if len(ids) == 2 else f"every {cat}", ids, "plural"))
        out.append(KindQuery(f"how many {_plural(cat)} are there", ids, "count", count=len(ids)))
        # Proximity to each anything-but-a-look-alike anchor, when one member is clearly nearest / farthest.
        for a in unique:
            gaps = [box_gap(box[t], box[int(a["id"])]) + 1e-3 for t in ids]
            k = _clear_min(gaps)
            if k is not None:
                text = prox[n % len(prox)].format(c=cat, a=a["label"])
                n += 1
                out.append(KindQuery(text, [ids[k]], "relational", anchor_ids=[int(a["id"])]))
            far = _clear_min([1.0 / g for g in gaps])
            if far is not None and len(ids) > 1:
                text = f"the {cat} farthest from the {a['label']}"
                out.append(KindQuery(text, [ids[far]], "relational", anchor_ids=[int(a["id"])]))
            # Left of / right of the anchor in the view: exactly one member on that side and every other
            # one on the other side, each clear of the anchor.
            x, _ = view_coords(w2c, np.stack([box[t] for t in ids]))
            ax, _ = view_coords(w2c, box[int(a["id"])][None])
            left, right = x < ax[0] - SIDE, x > ax[0] + SIDE
            for word, side, rest in (("left of", left, right), ("right of", right, left)):
                if side.sum() == 1 and rest.sum() == len(ids) - 1:
                    k = int(np.flatnonzero(side)[0])
                    text = f"the {cat} {word} the {a['label']}"
                    out.append(KindQuery(text, [ids[k]], "relational", anchor_ids=[int(a["id"])], view=view))
        # Support: members on a surface (by box) when the group stands on several surfaces.
        for s in surfaces:
            sb = box[int(s["id"])]
            on = [t for t in ids if abs(box[t][0, 2] - sb[1, 2]) < 0.03 and _over(box[t], sb)]
            if len(on) == 1 and len(ids) > 1:
                out.append(
                    KindQuery(f"the {cat} on the {s['label']}", on, "relational", anchor_ids=[int(s["id"])])
                )
        # View-relative superlatives.
        x, _ = view_coords(w2c, np.stack([box[t] for t in ids]))
        for word, sign in (("leftmost", 1.0), ("rightmost", -1.0)):
            v = sign * x
            order = np.argsort(v)
            if v[order[1]] - v[order[0]] >= SIDE:
                out.append(KindQuery(f"the {word} {cat}", [ids[int(order[0])]], "superlative", view=view))
        # Size superlatives.
        vol = [float(np.prod(box[t][1] - box[t][0])) for t in ids]
        height = [float(box[t][1, 2] - box[t][0, 2]) for t in ids]
        for word, values in (("biggest", vol), ("smallest", [1.0 / v for v in vol]), ("tallest", height)):
            order = np.argsort(values)[::-1]
            if values[order[0]] >= BIGGER * values[order[1]]:
                out.append(KindQuery(f"the {word} {cat}", [ids[int(order[0])]], "superlative"))
        # Negation: of two look-alikes of different colours, the one that is not the other's colour.
        colours = [str(m.get("color") or "") for m in members]
        if len(members) == 2 and all(colours) and colours[0] != colours[1]:
            for k in range(2):
                out.append(KindQuery(f"the {cat} that is not {colours[k]}", [ids[1 - k]], "negation"))
    seen = _words(*(f"{i['label']} {i.get('category', '')} {i.get('name', '')}" for i in inst))
    seen |= _words(*(s for i in inst for s in i.get("supercategories", [])))
    for text in ABSENT:
        if not (_words(text) - {"a", "an", "the", "of", "pair"}) & seen:
            out.append(KindQuery(text, [], "absent"))
    return out


def _over(b: np.ndarray, surface: np.ndarray) -> bool:
    c = (b[0, :2] + b[1, :2]) / 2.0
    return bool(np.all(c >= surface[0, :2]) and np.all(c <= surface[1, :2]))


def _codes(ans: Any) -> np.ndarray | None:
    """The codes an answer's mask is cut with, as the eval protocol reads them: its instances', else (a
    question) the asked query's own, else none (absent, or nothing satisfies)."""
    codes = ans.retrieval_codes()
    if codes is None and ans.kind == "question" and ans.result is not None:
        codes = np.atleast_2d(ans.result.retrieval_codes)
    return codes


def plain_figures(model: Any, scene: Any, queries: list[dict[str, Any]], views: list[int], gt_of) -> dict:
    """The plain queries' figures answered as before (LanguageField.query) and through the model: specific
    mIoU, ambiguity accuracy (a question iff ambiguous) and the present things the model calls absent."""
    from saaf.eval.protocol import saaf_view

    lf = model.field
    old, new = [], []
    for q in queries:
        res = lf.query(q["text"])
        ans = model.answer(q["text"])
        old.append(res)
        new.append(ans)
    spec = [k for k, q in enumerate(queries) if not q["ambiguous"] and len(q["ids"]) == 1]
    miou = {}
    for name, codes in (
        ("before", [np.atleast_2d(old[k].retrieval_codes) for k in spec]),
        ("model", [_codes(new[k]) for k in spec]),
    ):
        per_view = []
        for v in views:
            gt = scene.load_instance(v)
            have = [j for j, c in enumerate(codes) if c is not None]
            masks = (
                dict(zip(have, saaf_view(lf, [codes[j] for j in have], v)[0], strict=True)) if have else {}
            )
            vals = []
            for j, k in enumerate(spec):
                g = np.isin(gt, queries[k]["ids"])
                if g.sum() >= 20:
                    vals.append(mask_iou(masks[j], g) if j in masks else 0.0)
            per_view.append(mean(vals))
        miou[name] = mean(per_view)
    truth = [bool(q["ambiguous"]) for q in queries]
    return {
        "n": len(queries),
        "n_specific": len(spec),
        "miou_before": miou["before"],
        "miou_model": miou["model"],
        "accuracy_before": mean(float(r.ambiguous == t) for r, t in zip(old, truth, strict=True)),
        "accuracy_model": mean(float((a.kind == "question") == t) for a, t in zip(new, truth, strict=True)),
        "false_absent": [q["text"] for q, a in zip(queries, new, strict=True) if a.kind == "absent"],
        "set_answers": [q["text"] for q, a in zip(queries, new, strict=True) if a.kind == "set"],
    }


def bench_run(run_dir: Path, paraphrases: list[dict[str, Any]] | None, qdir: Path | None) -> dict[str, Any]:
    from saaf.eval.protocol import select_views, track_to_gt
    from saaf.query import LanguageField
    from saaf.query.compose import QueryModel
    from saaf.tracks import TrackSet

    run = Run.open(run_dir)
    scene = run.scene()
    scene_json = read_json(Path(run.scene_root) / "scene.json")
    views = select_views(scene, "test")
    lf = LanguageField.load(run)
    model = QueryModel(lf)
    t0 = time.perf_counter()
    queries = generate(scene_json, scene.frames[views[0]].camera.w2c, views[0])
    if qdir is not None:
        write_json(qdir / f"{run_dir.name}.json", [q.to_dict() for q in queries])
    gt_of = track_to_gt(scene, TrackSet.load(run.require("tracks")))
    kinds = score_kinds(model, scene, queries, views, gt_of)
    kinds_s = time.perf_counter() - t0
    own = [{"text": q.text, "ids": q.ids, "ambiguous": q.ambiguous} for q in scene.queries]
    out: dict[str, Any] = {
        "run": str(run_dir),
        "scene": str(run.scene_root),
        "absence_cut": model.absence,
        "kinds": kinds,
        "kinds_seconds": round(kinds_s, 1),
        "own": plain_figures(model, scene, own, views, gt_of),
    }
    if paraphrases:
        out["paraphrases"] = plain_figures(model, scene, paraphrases, views, gt_of)
    return out


def _suite_module() -> Any:
    spec = importlib.util.spec_from_file_location("suite_bench", ROOT / "suite_bench.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def suite_run(key: str, work: Path, refit: bool = True) -> tuple[Path, list[dict[str, Any]]]:
    """Synthesise and fit (fast preset) the suite scene ``family_sSEED`` under ``work`` unless there (a
    fitted run is kept as it is with ``refit`` False); its resolved held-out paraphrases."""
    from saaf.app.fit import fit
    from saaf.scene.synth import synthesize

    suite = _suite_module()
    family, _, seed = key.rpartition("_s")
    if family not in suite.FAMILIES:
        raise SaafError("--suite", f"{key!r}: no family {family!r}; families are {', '.join(suite.FAMILIES)}")
    spec = suite.FAMILIES[family]
    scene = work / "scenes" / key
    if not (scene / "scene.json").is_file():
        synthesize(scene, progress=False, seed=int(seed), **spec["synth"])
    run_dir = work / "runs" / f"{key}_fast"
    if refit or not (run_dir / "run.json").is_file():
        fit(scene, run_dir, preset="offline", fast=True)
    run = Run.open(run_dir)
    queries, _ = suite.resolve_queries(
        suite.load_query_sets(spec["queries"]), read_json(scene / "scene.json"), suite.training_labels(run)
    )
    return run_dir, queries


def summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Per kind, the figures pooled over every run's queries; plain figures averaged over runs."""
    pooled: dict[str, list[dict]] = {}
    for r in rows:
        for q in r["kinds"]["queries"]:
            pooled.setdefault(q["kind"], []).append(q)
    out: dict[str, Any] = {}
    for kind, qs in pooled.items():
        out[kind] = kind_figures(kind, qs)
    single = [q for k in ("relational", "negation", "superlative") for q in pooled.get(k, [])]
    if single:
        out["relational+negation+superlative"] = {
            "n": len(single),
            "right_set": mean(q["right_set"] for q in single),
            "miou": mean(q["iou"] for q in single if q["iou"] is not None),
            "anchor_answers": sum(q["anchor_answer"] for q in single),
        }
    for name in ("own", "paraphrases"):
        have = [r[name] for r in rows if name in r]
        if have:
            out[f"plain_{name}"] = {
                k: mean(h[k] for h in have)
                for k in ("miou_before", "miou_model", "accuracy_before", "accuracy_model")
            }
            out[f"plain_{name}"]["false_absent"] = sum(len(h["false_absent"]) for h in have)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="*", type=Path, help="fitted run folders")
    ap.add_argument("--suite", nargs="*", default=[], help="suite scenes family_sSEED to fit and score")
    ap.add_argument("--work", type=Path, default=ROOT / "results" / "tmp" / "relations")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "relations_bench.json")
    ap.add_argument("--queries-dir", type=Path, default=None, help="write each run's generated queries here")
    ap.add_argument("--no-refit", action="store_true", help="score suite runs already fitted as they are")
    args = ap.parse_args()
    if not args.runs and not args.suite:
        ap.error("give run folders or --suite scenes")
    load = [round(x, 2) for x in os.getloadavg()]
    t0 = time.perf_counter()
    rows = []
    suite = [suite_run(k, args.work, not args.no_refit) for k in args.suite]
    targets = [(r, None) for r in args.runs] + suite
    for run_dir, paraphrases in targets:
        rows.append(bench_run(run_dir, paraphrases, args.queries_dir))
        print(run_dir, {k: v for k, v in rows[-1]["kinds"]["per_kind"].items()}, flush=True)
    result = {
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "threads": int(os.environ.get("OMP_NUM_THREADS", "0") or 0),
        "load_1min": {"start": load[0], "end": round(os.getloadavg()[0], 2)},
        "seconds": round(time.perf_counter() - t0, 1),
        "python": sys.version.split()[0],
        "summary": summary(rows),
        "runs": rows,
    }
    write_json(args.out, result)
    for kind, fig in result["summary"].items():
        print(f"{kind:32} {fig}")


if __name__ == "__main__":
    main()
