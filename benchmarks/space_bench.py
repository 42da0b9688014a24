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
import os
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from saaf.io import write_json  # noqa: E402
from saaf.pipeline import Run  # noqa: E402
from saaf.space.calibrate import auroc  # noqa: E402
from saaf.space.scorers import SCORERS  # noqa: E402
from saaf.space.train import Inputs, SpaceConfig, fit_space, label_pairs, load_inputs  # noqa: E402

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
    from saaf.track import TrackSet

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


def write_gt_tracks(run: Run, scene, test_every: int = 8) -> None:
    """A tracks stage from the ground-truth instance maps (for --gt-tracks), in the tracker's format."""
    from saaf.io import write_npz

    train, _ = scene.split(test_every)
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

    run.run_stage("tracks", {"backend": "groundtruth", "test_every": test_every}, ["scene"], build)


def prepare(name: str, scene_root: Path, cache: Path, gt_tracks: bool, paraphrases: dict) -> Prepared:
    from saaf.app.fit import fit
    from saaf.encode import load_encoder_for

    run_dir = cache / f"run_{name}{'_gt' if gt_tracks else ''}"
    run = Run.create(run_dir, scene_root)
    scene = run.load_scene()
    if gt_tracks:
        write_gt_tracks(run, scene)
        fit(scene_root, run_dir, preset="offline", only=["labels", "features"])
        source = (
            "ground-truth instance maps as tracks + offline labeller + simulated encoder (pipeline stages)"
        )
    else:
        fit(scene_root, run_dir, preset="offline", only=["tracks", "labels", "features"])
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
    spec = [i for i, ok in enumerate(sel) if ok and not prep.queries[i].ambiguous]
    if spec:
        sim = space.similarity(space.encode(prep.feats[spec]))
        tracks = space.prototypes.track_ids[np.argmax(sim, 1)]
        hits = [
            prep.track_to_gt.get(int(t), -1) == prep.queries[i].ids[0]
            for t, i in zip(tracks, spec, strict=True)
        ]
        out["retrieval_top1"] = float(np.mean(hits))
    img = prep.inputs.image
    keep = np.asarray(img["frame_idx"]) % 8 != 0
    z = space.encode(np.asarray(img["feats"], np.float32)[keep])
    zn = z / np.maximum(np.linalg.norm(z, axis=1, keepdims=True), 1e-12)
    cos = zn @ zn.T
    ids = np.asarray(img["track_ids"])[keep]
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


def settings(dims: list[int], norm_weights: list[float]) -> list[dict]:
    out = [{"variant": "saaf", "code_dim": d, "norm_weight": w} for d in dims for w in norm_weights]
    out.append({"variant": "langsplat", "code_dim": 3, "norm_weight": 0.0})
    return out


def key(s: dict) -> str:
    if s["variant"] == "langsplat":
        return "langsplat_d3"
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
    ap.add_argument("--epochs", type=int, default=None, help="training epochs (default: measured, see JSON)")
    ap.add_argument("--dims", default="3,8,16", help="code dimensions to sweep")
    ap.add_argument("--norm-weights", default="0,1", help="weights of the explicit norm term to sweep")
    ap.add_argument("--scene-seeds", default="builtin,1,2", help="'builtin' and/or synthesize() seeds")
    ap.add_argument("--gt-tracks", action="store_true", help="use ground-truth instance maps as tracks")
    ap.add_argument("--no-logo", action="store_true", help="skip the leave-one-group-out variant")
    ap.add_argument(
        "--cache",
        default=str(Path.home() / ".cache" / "saaf" / "space_bench"),
        help="folder for the synthetic scenes and runs",
    )
    ap.add_argument("--out", default=str(HERE / "results" / "space_bench.json"), help="result JSON")
    args = ap.parse_args()
    torch.set_num_threads(1)
    from saaf.scene.synth import builtin_scene, synthesize

    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    paraphrases = json.loads(PARAPHRASES.read_text())
    t_all = time.perf_counter()
    preps = []
    for s in args.scene_seeds.split(","):
        if s == "builtin":
            root = builtin_scene()
        else:
            root = cache / f"scene_seed{s}"
            if not (root / "scene.json").is_file():
                synthesize(root, seed=int(s))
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
    convergence = None
    epochs = args.epochs
    if epochs is None:
        # Measure convergence once on the built-in scene at the paper's 500 epochs: the sweep then uses the
        # first epoch whose loss is within 2 % of the 500-epoch best (rounded up to 50).
        conv = {}
        for s in (
            {"variant": "saaf", "code_dim": 8, "norm_weight": 1.0},
            {"variant": "paper", "code_dim": 3, "norm_weight": 0.0},
        ):
            _, hist = fit_space(preps[0].inputs, SpaceConfig(**s, epochs=500, seed=0), progress=False)
            losses = np.array([e["loss"] for e in hist["epochs"]])
            best = losses.min()
            reach = int(np.argmax(losses <= best + 0.02 * abs(best)))
            conv[key({**s, "variant": "saaf"})] = {
                "best_epoch": hist["best_epoch"],
                "within_2pct": reach,
                "seconds_500": hist["seconds"],
                "loss_every_25": losses[::25].round(4).tolist(),
            }
        epochs = int(min(500, 50 * np.ceil(max(v["within_2pct"] for v in conv.values()) / 50 + 1)))
        convergence = {"per_setting": conv, "chosen_epochs": epochs}
        print(f"convergence: {conv} -> {epochs} epochs", flush=True)

    results: dict = {}
    per_run: dict = {}
    for st in settings(dims, norm_weights):
        k = key(st)
        rows, logo_rows, secs = [], [], []
        for prep in preps:
            for seed in range(args.seeds):
                cfg = SpaceConfig(**st, epochs=epochs, seed=seed)
                space, hist = fit_space(prep.inputs, cfg, progress=False)
                r = evaluate(space, prep)
                r["train_seconds"] = hist["seconds"]
                secs.append((prep.name, hist["seconds"]))
                rows.append(r)
                per_run.setdefault(k, []).append({"scene": prep.name, "seed": seed, **r})
                g = None if args.no_logo else logo_group(prep)
                if g is not None:
                    ids, removed, mask = g
                    sp2, _ = fit_space(
                        prep.inputs,
                        SpaceConfig(**st, epochs=epochs, seed=seed, exclude_labels=removed),
                        progress=False,
                    )
                    lr = evaluate(sp2, prep, mask)
                    lr["group_ids"] = ids
                    lr["removed_labels"] = len(removed)
                    logo_rows.append({k2: v for k2, v in lr.items() if k2 not in ("group_ids",)})
        results[k] = {
            "setting": st,
            "held_out": summarise(rows),
            "leave_one_group_out": summarise(logo_rows) if logo_rows else None,
            "train_seconds_builtin": float(np.mean([s for n, s in secs if n == preps[0].name])),
        }
        h = results[k]["held_out"]
        print(
            f"{k}: "
            + " ".join(f"{n}={h[n]['auroc']['mean']:.3f}" for n in SCORERS if n in h)
            + f" top1={h['retrieval_top1']['mean']:.3f} t={results[k]['train_seconds_builtin']:.1f}s",
            flush=True,
        )

    best_key, best_scorer, best_val = None, None, -1.0
    for k, r in results.items():
        if k.startswith("langsplat"):
            continue
        for n in SCORERS:
            h = r["held_out"].get(n)
            if h and r["held_out"]["retrieval_top1"]["mean"] >= 0.9 and h["auroc"]["mean"] > best_val:
                best_key, best_scorer, best_val = k, n, h["auroc"]["mean"]
    report = {
        "benchmark": "space_bench",
        "machine": f"{os.cpu_count()}-core CPU shared, 1 torch thread, {platform.processor() or 'cpu'}",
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
        "epochs": epochs,
        "convergence": convergence,
        "results": results,
        "best": {"setting": best_key, "scorer": best_scorer, "auroc": best_val},
        "paper": results.get("d3_norm0", {}).get("held_out", {}).get("norm"),
        "per_run": per_run,
        "total_seconds": time.perf_counter() - t_all,
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
    }
    write_json(args.out, report)
    print(f"best: {best_key} with {best_scorer} (AUROC {best_val:.3f}); wrote {args.out}")


if __name__ == "__main__":
    main()
