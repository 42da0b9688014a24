"""Feature-space benchmark: code dimension x ambiguity scorer x norm term, over seeds and scenes, scored on
held-out paraphrases (benchmarks/paraphrases.json) that never enter training or calibration.

Scenes: the built-in synthetic scene, ``synthesize(seed=1)`` and ``synthesize(seed=2)``; features come from
the real offline pipeline stages (offline tracker, offline labeller, SIMULATED image encoder); with
``--gt-tracks`` the ground-truth instance maps replace the tracker. Per setting and seed the autoencoder is
trained in-process (one thread) and every scorer is read off the same model. A leave-one-group-out variant
removes the labels shared by exactly one look-alike group (e.g. both apples) from training and calibration
and scores that group's paraphrases against all specific ones.

Run: ``.venv/bin/python benchmarks/space_bench.py`` (writes benchmarks/results/space_bench.json).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from saaf.autoencoder.calibrate import auroc  # noqa: E402
from saaf.autoencoder.scorers import SCORERS  # noqa: E402
from saaf.autoencoder.train import AutoencoderConfig, Inputs, label_pairs, load_inputs  # noqa: E402
from saaf.calibration import fit_space  # noqa: E402
from saaf.io import config_hash, write_json  # noqa: E402
from saaf.pipeline import Run  # noqa: E402

HERE = Path(__file__).resolve().parent
PARAPHRASES = HERE / "paraphrases.json"


@dataclass
class Query:
    text: str
    ids: list[int]  # ground-truth instance ids
    ambiguous: bool


@dataclass
class Prepared:
    name: str
    inputs: Inputs
    track_to_gt: dict[int, int]  # dominant ground-truth object of each track
    queries: list[Query]
    feats: np.ndarray  # [Q, D] text features of the queries
    source: str
    dropped: list[str]  # paraphrases equal to a training label (never scored)


def scene_queries(scene, paraphrases: dict) -> list[Query]:
    """Paraphrase queries of a scene: a wording refers to every object whose scene.json field matches."""
    objs = scene.objects
    out: dict[str, Query] = {}

    def add(texts: list[str], ids: list[int]) -> None:
        for t in texts:
            if ids and t not in out:
                out[t] = Query(t, sorted(ids), len(ids) > 1)

    for o in objs:
        add(paraphrases["labels"].get(o.label, []), [o.id])
    for cat, texts in paraphrases["categories"].items():
        add(texts, [o.id for o in objs if o.category == cat])
    for sc, texts in paraphrases["supercategories"].items():
        add(texts, [o.id for o in objs if sc in o.supercategories])
    for g in paraphrases["groups"]:
        add(g["texts"], [o.id for o in objs if o.category in g["categories"]])
    return list(out.values())


def track_majority(run: Run, scene) -> dict[int, int]:
    """Each track's dominant ground-truth object id (majority of its pixels over its frames)."""
    from saaf.tracks import TrackSet

    ts = TrackSet.load(run.stage_dir("tracks"))
    votes: dict[int, dict[int, int]] = {}
    for f in ts.frames:
        tmap, gt = ts.id_map(f), scene.load_instance(f)
        for t in np.unique(tmap):
            if t == 0:
                continue
            ids, counts = np.unique(gt[tmap == t], return_counts=True)
            for i, c in zip(ids, counts, strict=True):
                votes.setdefault(int(t), {}).setdefault(int(i), 0)
                votes[int(t)][int(i)] += int(c)
    return {t: max(v, key=v.get) for t, v in votes.items()}


def write_gt_tracks(run: Run, scene) -> None:
    """A tracks stage from the ground-truth instance maps (for --gt-tracks), in the tracker's format."""
    from saaf.io import write_npz

    train, _ = scene.split()
    objs = {o.id for o in scene.objects}

    def build(out: Path, work: Path) -> dict:
        masks, areas = {}, {}
        for f in train:
            m = scene.load_instance(f)
            m = np.where(np.isin(m, list(objs)), m, 0).astype(np.uint16)
            masks[f"f{f:05d}"] = m
            for i, c in zip(*np.unique(m[m > 0], return_counts=True), strict=True):
                areas.setdefault(int(i), {})[str(f)] = int(c)
        tracks = []
        for i, a in sorted(areas.items()):
            order = sorted(a, key=a.get, reverse=True)
            tracks.append(
                {
                    "id": i,
                    "areas": a,
                    "best_frame": int(order[0]),
                    "top_frames": [int(x) for x in order[:5]],
                    "num_frames": len(a),
                }
            )
        write_npz(out / "masks.npz", **masks)
        write_json(
            out / "tracks.json",
            {"backend": "groundtruth", "frames": train, "tracks": tracks, "metrics": None},
        )
        return {"tracks": len(tracks)}

    run.run_stage("tracks", {"backend": "groundtruth"}, ["scene"], build)


def prepare(name: str, scene_root: Path, cache: Path, gt_tracks: bool, paraphrases: dict) -> Prepared:
    from saaf.app.presets import preset_config, run_stage
    from saaf.features import load_encoder_for

    def stages(names: list[str]) -> None:
        # The offline preset's configs of just these stages (fit() would also run the splat).
        cfgs = preset_config("offline").by_stage()
        for n in names:
            run_stage(n, run, cfgs[n])

    run_dir = cache / f"run_{scene_root.name}{'_gt' if gt_tracks else ''}"
    run = Run.create(run_dir, scene_root)
    scene = run.scene()
    if gt_tracks:
        write_gt_tracks(run, scene)
        stages(["labels", "features"])
        source = (
            "ground-truth instance maps as tracks + offline labeller + simulated encoder (pipeline stages)"
        )
    else:
        stages(["tracks", "labels", "features"])
        source = "offline pipeline stages: offline tracker + offline labeller + simulated encoder"
    inputs = load_inputs(run)
    train_texts = {t.casefold() for t, _, _ in label_pairs(inputs.labels)}
    queries = scene_queries(scene, paraphrases)
    dropped = [q.text for q in queries if q.text.casefold() in train_texts]
    queries = [q for q in queries if q.text.casefold() not in train_texts]
    enc = load_encoder_for(run)
    feats = np.asarray(enc.encode_texts([q.text for q in queries]), np.float32)
    return Prepared(name, inputs, track_majority(run, scene), queries, feats, source, dropped)


def evaluate(space, prep: Prepared, mask: np.ndarray | None = None) -> dict:
    """Per scorer: AUROC and accuracy at the calibrated threshold on the (masked) paraphrases; retrieval
    top-1 of the specific ones; cosine of image codes within and across instances."""
    sel = np.ones(len(prep.queries), bool) if mask is None else mask
    amb = np.array([q.ambiguous for q in prep.queries])[sel]
    q = space.encode(prep.feats[sel])
    out = {"n_queries": int(sel.sum()), "n_ambiguous": int(amb.sum())}
    for name in SCORERS:
        if name not in space.calibration["scorers"]:
            continue
        s = space.scorer_named(name)
        pred = s.is_ambiguous(q)
        out[name] = {
            "auroc": auroc(s.score(q), amb),
            "accuracy": float((pred == amb).mean()),
            "balanced_accuracy": float(0.5 * (pred[amb].mean() + (~pred[~amb]).mean())),
        }
    # The space's own verdict per query and the track each specific one retrieves: what --compare matches
    # between two reports (e.g. the same trainings under ATEN_CPU_CAPABILITY=avx2 and =default).
    active = space.scorer_named(space.calibration["scorer"]).is_ambiguous(q)
    out["decisions"] = "".join("1" if a else "0" for a in active)
    spec = [i for i, ok in enumerate(sel) if ok and not prep.queries[i].ambiguous]
    out["retrieved"] = []
    if spec:
        sim = space.similarity(space.encode(prep.feats[spec]))
        tracks = space.prototypes.track_ids[np.argmax(sim, 1)]
        out["retrieved"] = [int(t) for t in tracks]
        hits = [
            prep.track_to_gt.get(int(t), -1) == prep.queries[i].ids[0]
            for t, i in zip(tracks, spec, strict=True)
        ]
        out["retrieval_top1"] = float(np.mean(hits))
    img = prep.inputs.image
    # image.npz holds the train views of the run's split only (the features stage encodes no others).
    z = space.encode(np.asarray(img["feats"], np.float32))
    zn = z / np.maximum(np.linalg.norm(z, axis=1, keepdims=True), 1e-12)
    cos = zn @ zn.T
    ids = np.asarray(img["track_ids"])
    same = ids[:, None] == ids[None, :]
    np.fill_diagonal(same, False)
    diff = ids[:, None] != ids[None, :]
    out["image_cos_same"] = float(cos[same].mean())
    out["image_cos_diff"] = float(cos[diff].mean())
    return out


def logo_group(prep: Prepared) -> tuple[list[int], tuple[str, ...], np.ndarray] | None:
    """The look-alike group to leave out: the GT ids of the first ambiguous category with paraphrases,
    the training labels shared by exactly that group's tracks, and the mask of queries to score."""
    owners: dict[str, set[int]] = {}
    for t, tid, _ in label_pairs(prep.inputs.labels):
        owners.setdefault(t, set()).add(prep.track_to_gt.get(tid, -1))
    amb_sets = sorted({tuple(q.ids) for q in prep.queries if q.ambiguous}, key=lambda s: (len(s), s))
    for ids in amb_sets:
        removed = tuple(sorted(t for t, o in owners.items() if o == set(ids)))
        if removed:
            mask = np.array([(not q.ambiguous) or tuple(q.ids) == ids for q in prep.queries])
            return list(ids), removed, mask
    return None


PREPS: list[Prepared] = []


def _worker_init() -> None:
    torch.set_num_threads(1)


def run_task(task: tuple) -> dict:
    """Train one setting on one scene with one seed (optionally leaving a group out) and evaluate it."""
    st, pi, seed, epochs, logo = task
    prep = PREPS[pi]
    extra, mask, ids = {}, None, None
    if logo:
        ids, removed, mask = logo_group(prep)
        extra = {"exclude_labels": removed}
    cfg = AutoencoderConfig(**st, epochs=epochs, seed=seed, **extra).resolved()
    space, hist = fit_space(prep.inputs, cfg, progress=False)
    r = evaluate(space, prep, mask)
    r.update(
        key=key(st),
        logo=logo,
        scene=prep.name,
        seed=seed,
        train_seconds=hist["seconds"],
        epochs=cfg.epochs,
        batch_size=cfg.batch_size,
        averaged_epochs=hist["averaged_epochs"],
        final_loss=hist["epochs"][-1]["loss"],
        kernel=torch.backends.cpu.get_cpu_capability(),
    )
    if logo:
        r.update(group_ids=ids, removed_labels=len(extra["exclude_labels"]))
    return r


def task_row(task: tuple) -> dict:
    st, pi, seed, epochs, logo = task
    cfg = AutoencoderConfig(**st, epochs=epochs).resolved()
    return {"key": key(st), "scene": PREPS[pi].name, "seed": seed, "epochs": cfg.epochs, "logo": logo}


def task_id(row: dict) -> str:
    """Identity of a training in the journal: setting, scene, seed, epochs, leave-one-group-out, and the
    CPU kernels it ran on (``ATEN_CPU_CAPABILITY``): another kernel is another training."""
    kernel = row.get("kernel", torch.backends.cpu.get_cpu_capability())
    return f"{row['key']}|{row['scene']}|{row['seed']}|{row['epochs']}|{row['logo']}|{kernel}"


def settings(
    dims: list[int], norm_weights: list[float], langsplat: bool = False, shared_out: bool = False
) -> list[dict]:
    out = [
        {"variant": "saaf", "code_dim": d, "norm_weight": w, "shared_in_metric": not shared_out}
        for d in dims
        for w in norm_weights
    ]
    if langsplat:
        out.append({"variant": "langsplat", "code_dim": 3, "norm_weight": 0.0})
    return out


def key(s: dict) -> str:
    if s["variant"] != "saaf":
        return f"{s['variant']}_exact"
    if s.get("shared_in_metric") is False:
        return f"d{s['code_dim']}_norm{s['norm_weight']:g}_sharedout"
    return f"d{s['code_dim']}_norm{s['norm_weight']:g}"


def summarise(rows: list[dict]) -> dict:
    """Mean, std, min, max of every numeric leaf over rows (seeds x scenes)."""
    out: dict = {}
    for k in rows[0]:
        v = rows[0][k]
        if isinstance(v, dict):
            out[k] = summarise([r[k] for r in rows])
        elif isinstance(v, (int, float)):
            a = np.array([r[k] for r in rows], float)
            a = a[~np.isnan(a)]
            out[k] = (
                {"mean": float(a.mean()), "std": float(a.std()), "min": float(a.min()), "max": float(a.max())}
                if len(a)
                else None
            )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5, help="training seeds per setting and scene")
    ap.add_argument("--epochs", type=int, default=None, help="training epochs (default: the saaf variant's)")
    ap.add_argument("--convergence", action="store_true", help="also run the epoch study (50-300 epochs)")
    ap.add_argument("--dims", default="3,8,16", help="code dimensions to sweep")
    ap.add_argument("--norm-weights", default="0,1", help="weights of the explicit norm term to sweep")
    ap.add_argument("--scene-seeds", default="builtin,1,2", help="'builtin' and/or synthesize() seeds")
    ap.add_argument("--gt-tracks", action="store_true", help="use ground-truth instance maps as tracks")
    ap.add_argument("--jobs", type=int, default=1, help="training processes (one torch thread each)")
    ap.add_argument(
        "--paper-seeds",
        type=int,
        default=5,
        help="seeds of the paper's exact setting (500 epochs, batch 1024) on the first scene",
    )
    ap.add_argument(
        "--logo-dims", default="8", help="code dimensions that also get the leave-one-group-out run"
    )
    ap.add_argument("--logo-norm-weights", default="0,1", help="norm-term weights that get the LOGO run")
    ap.add_argument("--priority", default="d8_norm1,d3_norm0", help="settings trained first")
    ap.add_argument(
        "--shared-out",
        action="store_true",
        help="keep shared-label samples out of L_lmc (reconstruction and norm term only)",
    )
    ap.add_argument("--langsplat", action="store_true", help="also train the LangSplat-style baseline")
    ap.add_argument("--no-logo", action="store_true", help="skip the leave-one-group-out variant")
    ap.add_argument(
        "--cache",
        default=str(Path.home() / ".cache" / "saaf" / "space_bench"),
        help="folder for the synthetic scenes and runs",
    )
    ap.add_argument("--merge", default=None, help="merge the results of another report into --out and exit")
    ap.add_argument(
        "--compare", nargs=2, default=None, metavar=("A", "B"), help="print how two reports agree, exit"
    )
    ap.add_argument("--out", default=str(HERE / "results" / "space_bench.json"), help="result JSON")
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.merge:
        merge_reports(Path(args.out), Path(args.merge))
        return
    if args.compare:
        print(json.dumps(compare_reports(*map(Path, args.compare)), indent=1))
        return
    from saaf.scene.synth import builtin_scene, synthesize

    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    paraphrases = json.loads(PARAPHRASES.read_text())
    t_all = time.perf_counter()
    preps, roots = [], []
    for s in args.scene_seeds.split(","):
        if s == "builtin":
            root = builtin_scene()
        else:
            root = cache / f"scene_seed{s}"
            if not (root / "scene.json").is_file():
                synthesize(root, seed=int(s))
        roots.append(root)
        t0 = time.perf_counter()
        prep = prepare(s, Path(root), cache, args.gt_tracks, paraphrases)
        print(
            f"scene {s}: {len(prep.queries)} paraphrases ({sum(q.ambiguous for q in prep.queries)} "
            f"ambiguous), {len(prep.dropped)} dropped as training labels, "
            f"{len(prep.inputs.image['feats'])} image rows, prepared in {time.perf_counter() - t0:.0f} s",
            flush=True,
        )
        preps.append(prep)

    dims = [int(x) for x in args.dims.split(",")]
    norm_weights = [float(x) for x in args.norm_weights.split(",")]
    epochs = args.epochs
    convergence = None
    if args.convergence:
        # Epoch study on the first scene with the saaf setting: held-out metrics and final loss per length.
        conv_tasks = [
            ({"variant": "saaf"}, 0, seed, e, False) for e in (50, 100, 150, 300) for seed in range(3)
        ]
        PREPS[:] = preps
        with ProcessPoolExecutor(
            max_workers=args.jobs, mp_context=multiprocessing.get_context("fork"), initializer=_worker_init
        ) as pool:
            rows = list(pool.map(run_task, conv_tasks))
        convergence = {}
        for e in (50, 100, 150, 300):
            rr = [r for r in rows if r["epochs"] == e]
            convergence[str(e)] = {
                "final_loss": float(np.mean([r["final_loss"] for r in rr])),
                "combined_auroc": float(np.mean([r["combined"]["auroc"] for r in rr])),
                "norm_auroc": float(np.mean([r["norm"]["auroc"] for r in rr])),
                "retrieval_top1": float(np.mean([r["retrieval_top1"] for r in rr])),
                "train_seconds": float(np.mean([r["train_seconds"] for r in rr])),
            }
        print(f"convergence: {convergence}", flush=True)

    PREPS[:] = preps
    tasks = []
    logo_dims = [int(x) for x in args.logo_dims.split(",")]
    logo_w = [float(w) for w in args.logo_norm_weights.split(",")]
    # Priority settings first (the default candidate, the paper's method, the LOGO runs), then the rest,
    # each seed-major: a report written part-way covers those settings over every scene evenly.
    first = [
        st
        for st in settings(dims, norm_weights, args.langsplat, args.shared_out)
        if key(st) in args.priority.split(",")
    ]
    rest = [st for st in settings(dims, norm_weights, args.langsplat, args.shared_out) if st not in first]
    for group in (first, rest):
        for seed in range(args.seeds):
            for pi, prep in enumerate(preps):
                for st in group:
                    tasks.append((st, pi, seed, epochs, False))
                    logo_ok = st["variant"] == "saaf" and st["code_dim"] in logo_dims
                    if not args.no_logo and logo_ok and st["norm_weight"] in logo_w and logo_group(prep):
                        tasks.append((st, pi, seed, epochs, True))
    paper = {"variant": "paper", "code_dim": 3, "norm_weight": 0.0}
    tasks += [(paper, 0, seed, None, False) for seed in range(args.paper_seeds)]
    all_settings = [
        *settings(dims, norm_weights, args.langsplat, args.shared_out),
        *([paper] if args.paper_seeds else []),
    ]
    # Finished trainings are appended to a journal in the cache, so a rerun (after a crash) skips them.
    scenes_id = config_hash([str(r) for r in roots])[:10]  # a regenerated scene starts a new journal
    journal = cache / f"journal_{Path(args.out).stem}_{scenes_id}.jsonl"
    seen = {}
    if journal.is_file():
        for line in journal.read_text().splitlines():
            r = json.loads(line)
            seen[task_id(r)] = r
    done = [seen[task_id(t)] for t in map(task_row, tasks) if task_id(t) in seen]
    todo = [t for t in tasks if task_id(task_row(t)) not in seen]
    print(f"{len(todo)} trainings on {args.jobs} process(es), {len(done)} from the journal", flush=True)
    ctx = multiprocessing.get_context("fork")  # workers inherit the prepared scenes
    meta = {"args": args, "preps": preps, "convergence": convergence, "t0": t_all, "n_tasks": len(tasks)}
    with ProcessPoolExecutor(max_workers=args.jobs, mp_context=ctx, initializer=_worker_init) as pool:
        for i, r in enumerate(pool.map(run_task, todo)):
            done.append(r)
            with open(journal, "a") as f:
                f.write(json.dumps(r) + "\n")
            if (i + 1) % 10 == 0 or i + 1 == len(todo):
                write_json(args.out, build_report(done, all_settings, meta))
                print(
                    f"  {i + 1}/{len(todo)} trainings done ({time.perf_counter() - t_all:.0f} s)", flush=True
                )
    report = build_report(done, all_settings, meta)
    write_json(args.out, report)
    for k, r in report["results"].items():
        h = r["held_out"]
        print(
            f"{k}: "
            + " ".join(f"{n}={h[n]['auroc']['mean']:.3f}" for n in SCORERS if n in h)
            + f" top1={h['retrieval_top1']['mean']:.3f} t={r['train_seconds_builtin']:.1f}s",
            flush=True,
        )
    print(f"best: {report['best']}; wrote {args.out}")


def best_setting(results: dict) -> dict:
    """The swept setting and scorer ranked by mean held-out retrieval top-1 capped at the issue's 0.9,
    then by mean held-out ambiguity AUROC (a setting that finds the object and flags ambiguity)."""
    best = {"setting": None, "scorer": None, "auroc": -1.0, "retrieval_top1": -1.0}
    rank = (-1.0, -1.0)
    for k, r in results.items():
        if not k.startswith("d"):
            continue
        top1 = r["held_out"]["retrieval_top1"]["mean"]
        for n in SCORERS:
            h = r["held_out"].get(n)
            if h and (min(top1, 0.9), h["auroc"]["mean"]) > rank:
                rank = (min(top1, 0.9), h["auroc"]["mean"])
                best = {"setting": k, "scorer": n, "auroc": h["auroc"]["mean"], "retrieval_top1": top1}
    return best


def compare_reports(a: Path, b: Path) -> dict:
    """Per setting: the share of queries whose verdict (ambiguous or not), and of specific queries whose
    retrieved track, are the same in two reports' runs of one scene and seed (e.g. one per CPU kernel)."""
    ra, rb = json.loads(a.read_text()), json.loads(b.read_text())
    out = {}
    for k in sorted(set(ra["per_run"]) & set(rb["per_run"])):
        runs_b = {(r["scene"], r["seed"], r["logo"]): r for r in rb["per_run"][k]}
        same_dec, same_ret, n, n_ret, identical, runs = 0, 0, 0, 0, 0, 0
        for r in ra["per_run"][k]:
            o = runs_b.get((r["scene"], r["seed"], r["logo"]))
            if o is None or "decisions" not in r or "decisions" not in o:
                continue
            same_dec += sum(x == y for x, y in zip(r["decisions"], o["decisions"], strict=True))
            same_ret += sum(x == y for x, y in zip(r["retrieved"], o["retrieved"], strict=True))
            n += len(r["decisions"])
            n_ret += len(r["retrieved"])
            identical += r["decisions"] == o["decisions"] and r["retrieved"] == o["retrieved"]
            runs += 1
        if runs:
            out[k] = {"runs": runs, "runs_identical": identical, "verdicts_same": same_dec / n,
                      "retrieved_same": same_ret / max(n_ret, 1)}  # fmt: skip
    return out


def merge_reports(out: Path, other: Path) -> None:
    """Add the settings of report ``other`` (e.g. the paper's exact schedule, run apart) to ``out``."""
    base, extra = json.loads(out.read_text()), json.loads(other.read_text())
    for k, r in extra["results"].items():
        base["results"][k] = r
        base["per_run"][k] = extra["per_run"][k]
        if k == "paper_exact":
            base["paper"][k] = r["held_out"].get("norm")
    base.setdefault("merged", []).append({"from": extra["command"], "settings": sorted(extra["results"])})
    base["best"] = best_setting(base["results"])
    write_json(out, base)
    print(f"merged {sorted(extra['results'])} into {out}")


def build_report(done: list[dict], all_settings: list[dict], meta: dict) -> dict:
    """The JSON report from the finished trainings (also written part-way, with ``complete`` false)."""
    args, preps = meta["args"], meta["preps"]
    results: dict = {}
    per_run: dict = {}
    strip = ("key", "logo", "scene", "seed", "group_ids")
    for st in all_settings:
        k = key(st)
        rows = [r for r in done if r["key"] == k and not r["logo"]]
        if not rows:
            continue
        logo_rows = [r for r in done if r["key"] == k and r["logo"]]
        per_run[k] = rows + logo_rows
        builtin = [r["train_seconds"] for r in rows if r["scene"] == preps[0].name]
        results[k] = {
            "setting": st,
            "runs": len(rows),
            "held_out": summarise([{a: v for a, v in r.items() if a not in strip} for r in rows]),
            "leave_one_group_out": summarise(
                [{a: v for a, v in r.items() if a not in strip} for r in logo_rows]
            )
            if logo_rows
            else None,
            "train_seconds_builtin": float(np.mean(builtin)) if builtin else None,
            "epochs": rows[0]["epochs"],
            "batch_size": rows[0]["batch_size"],
        }
    return {
        "benchmark": "space_bench",
        "complete": len(done) == meta["n_tasks"],
        "machine": f"{os.cpu_count()}-core CPU shared with other jobs, 1 torch thread per training process",
        "date": time.strftime("%Y-%m-%d"),
        "features": preps[0].source,
        "simulated": True,
        "scenes": {
            p.name: {
                "queries": len(p.queries),
                "ambiguous": sum(q.ambiguous for q in p.queries),
                "dropped_as_training_labels": p.dropped,
                "tracks": len(p.track_to_gt),
                "image_rows": len(p.inputs.image["feats"]),
            }
            for p in preps
        },
        "seeds": args.seeds,
        "jobs": args.jobs,
        "convergence": meta["convergence"],
        "results": results,
        "best": best_setting(results),
        "paper": {k: results[k]["held_out"].get("norm") for k in ("d3_norm0", "paper_exact") if k in results},
        "per_run": per_run,
        "total_seconds": time.perf_counter() - meta["t0"],
        "command": " ".join(["python", *sys.argv]),
    }


if __name__ == "__main__":
    main()
