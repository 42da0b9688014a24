"""``saaf eval``: SaaF and its baselines on the same tracks and features, scored against ground truth.

The protocol (views, specific queries, IoU per view, closed set, the track-to-ground-truth vote) is
``saaf.eval.protocol``; this module runs it for SaaF and the baselines and adds what only the full
evaluation reports. Ambiguity: AUROC of the ambiguity score the answers carry for ambiguous vs specific
queries and accuracy of the answers' decision. Clarification: for ambiguous queries, the share of their
true instances among the offered candidates. 3D: centroid error and box IoU against ``aabb_world``.
``specific_at_iou0`` lists the specific queries SaaF misses, flagged or with the track retrieved and
whether it is a background one.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from saaf.arrays import box_iou, l2_normalise
from saaf.autoencoder.calibrate import auroc, calibration_stage
from saaf.eval import baselines as bl
from saaf.eval.kinds import has_kinds, load_kind_queries, score_kinds
from saaf.eval.metrics import accuracy, box_center, by_size, mean, size_class
from saaf.eval.protocol import (
    EvalConfig,
    answer_queries,
    candidate_recall,
    eval_queries,
    instance_kind,
    retrieval_codes,
    saaf_view,
    score_views,
    select_views,
    specific_indices,
    track_to_gt,
    view_mean,
)
from saaf.io import config_hash, read_json, write_json, write_text
from saaf.pipeline import Run, StageResult
from saaf.scene.truth import object_ids

METHODS = ("saaf", "langsplat", "raw")


@dataclass
class ViewData:
    """What one evaluated view contributes (kept for the report, not written to metrics.json)."""

    index: int
    rgb: np.ndarray  # [H, W, 3] rendered
    gt: np.ndarray  # [H, W] ground-truth ids
    masks: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)  # method -> query -> [H, W] bool


def _timed(fn, repeats: int) -> tuple[Any, float]:
    """(result, median seconds) of ``fn()`` over ``repeats`` calls."""
    times = []
    out = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return out, float(np.median(times))


def evaluate(run: Run, cfg: EvalConfig, progress: bool = True) -> tuple[dict[str, Any], list[ViewData]]:
    """Score SaaF (and the baselines) on ``run``. Returns (metrics, per-view data for the report)."""
    from saaf.tracks import TrackSet

    cfg.validate()
    scene = run.scene()
    gt_of = track_to_gt(scene, TrackSet.load(run.require("tracks")))
    queries = eval_queries(scene, cfg)
    # Entries of another kind than a plain noun phrase (saaf.eval.kinds) are scored through the query
    # model below; the protocol scores the plain ones (the scene's own when the file has none).
    kind_queries = load_kind_queries(cfg.queries) if cfg.queries else []
    if has_kinds(kind_queries):
        plain = {q.text for q in kind_queries if q.kind == "plain"}
        queries = [q for q in queries if q.text in plain] or eval_queries(
            scene, dataclasses.replace(cfg, queries=None)
        )
    views = select_views(scene, cfg.views)
    specific = specific_indices(queries)

    lf = cfg.query.setup(run)
    space = lf.space
    # The answers as the query API gives them: one decision per query (score, threshold, reason) and the
    # code each retrieves with; every SaaF figure below reads them.
    answers, text_feats, q_codes = answer_queries(lf, queries)
    protos, proto_ids = np.asarray(space.reference_codes), np.asarray(space.prototypes.track_ids)
    r_codes = retrieval_codes(answers, q_codes, specific)
    predictors = {"saaf": lambda v: saaf_view(lf, r_codes, v)}
    ls = raw = None
    if cfg.baselines:
        bl.ensure_langsplat(run)
        canon = np.asarray(lf.encoder.encode_texts(list(bl.CANONICAL_PHRASES)), np.float32)
        ls = bl.LangSplatMethod(run, canon)
        raw = bl.RawFeatureMethod(run)
        raw_cos = raw.cosines(text_feats)  # [Q, T]

        def langsplat_view(v: int) -> tuple[np.ndarray, np.ndarray]:
            decoded, _ = ls.decode_view(scene.frames[v].camera)
            rel = np.stack([ls.score(decoded, text_feats[k]) for k in specific])
            return np.stack([bl.langsplat_mask(r) for r in rel]), rel

        def raw_view(v: int) -> tuple[np.ndarray, np.ndarray]:
            codes, alpha = lf.render_view(v)
            regions = bl.instance_regions(codes, alpha, protos, proto_ids, space.tau)
            lut = np.full(max(int(regions.max()), int(raw.track_ids.max())) + 1, -1)
            lut[raw.track_ids] = np.arange(len(raw.track_ids))
            col = lut[regions]
            best = raw.track_ids[raw_cos[specific].argmax(axis=1)]
            sc = np.where(col[None] >= 0, raw_cos[specific][:, np.maximum(col, 0)], -np.inf)
            return np.stack([regions == t for t in best]), sc

        predictors.update(langsplat=langsplat_view, raw=raw_view)

    metrics: dict[str, Any] = {
        "run": str(run.path),
        "scene": str(run.scene_root),
        "views": cfg.views,
        "view_indices": views,
        "queries_file": str(Path(cfg.queries).resolve())
        if cfg.queries
        else str(run.scene_root / "queries.json"),
        "queries": [dataclasses.asdict(q) for q in queries],
        "specific": [queries[k].text for k in specific],
        "track_to_gt": {str(k): v for k, v in gt_of.items()},
        "simulated": bool(getattr(lf.encoder, "simulated", False)),
        "methods": {},
    }
    # Specific queries about objects (not table, floor or walls): the 3D-OVS-style figure.
    objects = {queries[k].text for k in specific if instance_kind(scene, queries[k].ids[0]) == "object"}
    view_masks: dict[str, dict[int, np.ndarray]] = {}
    for m, predict in tqdm(predictors.items(), desc="eval methods", disable=not progress):
        iou, closed, view_masks[m] = score_views(scene, views, queries, specific, predict, cfg.min_visible)
        metrics["methods"][m] = {
            "miou": view_mean(iou, views),
            "miou_objects": view_mean({t: d for t, d in iou.items() if t in objects}, views),
            "miou_closed": view_mean(closed, views),
            "per_query_iou": {t: mean(d.values()) for t, d in iou.items()},
            "per_query_iou_closed": {t: mean(d.values()) for t, d in closed.items()},
        }
    metrics["methods"]["saaf"].update(_saaf_answers(queries, answers, space, gt_of, scene))
    metrics["methods"]["saaf"]["specific_at_iou0"] = _failures(
        metrics["methods"]["saaf"], lf.background_tracks, gt_of, queries, scene
    )
    if has_kinds(kind_queries):
        from saaf.query.compose import QueryModel

        model = QueryModel(lf)
        metrics["methods"]["saaf"]["kinds"] = score_kinds(
            model, scene, kind_queries, views, gt_of, cfg.min_visible
        )
    if raw is not None:
        metrics["methods"]["raw"].update(_raw_ambiguity(run, raw, queries, text_feats))
        metrics["methods"]["langsplat"]["ambiguity"] = None  # LangSplat has no ambiguity test
    metrics["latency_ms"] = _latency(run, scene, views[0], queries, specific, lf, ls, cfg)

    view_data = []
    for v in views:
        vd = ViewData(v, lf.render_rgb(v), scene.load_instance(v))
        for m, per_view in view_masks.items():
            vd.masks[m] = {queries[k].text: per_view[v][j] for j, k in enumerate(specific)}
        view_data.append(vd)
    return metrics, view_data


def _saaf_answers(queries, answers, space, gt_of: dict[int, int], scene) -> dict[str, Any]:
    """Ambiguity, clarification and 3D metrics of the SaaF answers: the score, norm and decision each
    answer carries are read, never recomputed."""
    truth = [q.ambiguous for q in queries]
    scores = np.asarray([a.score for a in answers], np.float64)
    norms = np.asarray([a.norm for a in answers], np.float64)
    flagged = [bool(a.ambiguous) for a in answers]
    per_query = []
    recalls, cerr, biou, answered, sized = [], [], [], [], []
    for q, a, s, n in zip(queries, answers, scores, norms, strict=True):
        cand_tracks = [int(c.track_id) for c in (a.candidates or [])]
        cand_gt = sorted({gt_of.get(t, 0) for t in cand_tracks} - {0})
        row: dict[str, Any] = {
            "text": q.text,
            "ambiguous_truth": q.ambiguous,
            "flagged": bool(a.ambiguous),
            "reason": a.reason,
            "track": None if a.track_id is None else int(a.track_id),
            "score": float(s),
            "norm": float(n),
            "candidate_ids": cand_gt,
        }
        if q.ambiguous:
            row["recall"] = candidate_recall(cand_gt, q.ids)
            recalls.append(row["recall"])
        elif q.specific and instance_kind(scene, q.ids[0]) == "object":
            gt_box = scene.instance(q.ids[0]).aabb_world
            row["box_answered"] = a.box is not None
            answered.append(row["box_answered"])
            if gt_box is not None and a.box is not None:
                row["box"], row["centroid"] = np.asarray(a.box).tolist(), np.asarray(a.centroid).tolist()
                row["gt_box"] = np.asarray(gt_box).tolist()
                row["centroid_error_m"] = float(np.linalg.norm(np.asarray(a.centroid) - box_center(gt_box)))
                row["box_iou"] = box_iou(a.box, gt_box)
                row["size"] = size_class(gt_box)
                cerr.append(row["centroid_error_m"])
                biou.append(row["box_iou"])
                sized.append((row["size"], row["box_iou"]))
        per_query.append(row)
    return {
        "ambiguity": {
            "scorer": answers[0].scorer if answers else space.scorer.name,
            "threshold": answers[0].threshold if answers else space.threshold,
            "auroc": auroc(scores, np.asarray(truth)),
            "auroc_norm": auroc(-norms, np.asarray(truth)),
            "accuracy": accuracy(flagged, truth),
        },
        "clarification_recall": mean(recalls),
        "centroid_error_m": mean(cerr),
        "box_iou": mean(biou),
        # Box IoU per object size (saaf.eval.metrics.size_class of the true box): {class: {n, mean}}.
        "box_iou_by_size": by_size(sized),
        "box_answered": mean(answered),
        "answers": per_query,
    }


def _failures(
    saaf: dict[str, Any], background_tracks, gt_of: dict[int, int], queries=(), scene=None
) -> list[dict[str, Any]]:
    """The specific queries SaaF scores at IoU < 0.05, each with why: flagged ambiguous (no mask), or the
    track it retrieved, and whether that track is a background one (labels.json kind, or mapped to no
    object by the ground-truth vote) that the query does not name — the failure a background track
    causes ("the tabletop" answered with the table's track is not one, whatever its IoU). Without the
    ``scene``, a track the vote maps to 0 is the background one."""
    rows = {r["text"]: r for r in saaf["answers"]}
    ids = {q.text: set(q.ids) for q in queries}
    objects = object_ids(scene) if scene is not None else {g for g in gt_of.values() if g}
    out = []
    for text, iou in saaf["per_query_iou"].items():
        if not iou < 0.05:
            continue
        r = rows.get(text, {})
        tid = r.get("track")
        gt = gt_of.get(tid, 0) if tid is not None else None
        bg = (
            tid is not None
            and (tid in background_tracks or gt not in objects)
            and gt not in ids.get(text, set())
        )
        out.append(
            {"text": text, "iou": iou, "flagged": r.get("flagged"), "track": tid, "background_track": bg}
        )
    return out


def _raw_ambiguity(run: Run, raw: bl.RawFeatureMethod, queries, text_feats: np.ndarray) -> dict[str, Any]:
    """The gap scorer on raw D-dim cosines to the tracks' features, its threshold calibrated on the
    training labels like SaaF's (the same ambiguity truth: shared labels)."""
    from saaf.autoencoder.scorers import GapScorer
    from saaf.autoencoder.train import label_pairs
    from saaf.features.stage import read_text_features
    from saaf.labels.base import read_labels

    labels = read_labels(run.require("labels"))
    text = read_text_features(run.require("features"))
    shared = {t for t, _, sh in label_pairs(labels) if sh}
    scorer = GapScorer(raw.feats)
    thr = scorer.calibrate(text["feats"], np.asarray([str(t) in shared for t in text["texts"]]))
    truth = [q.ambiguous for q in queries]
    return {
        "ambiguity": {
            "scorer": "gap (raw)",
            "threshold": thr.threshold,
            "auroc": auroc(scorer.score(text_feats), np.asarray(truth)),
            "accuracy": accuracy(scorer.is_ambiguous(text_feats), truth),
        }
    }


def _latency(run: Run, scene, view, queries, specific, lf, ls, cfg) -> dict[str, Any]:
    """Median per-query latency in ms, split into text encoding, compression and scoring, on one view.

    SaaF compresses the text feature (encoder) and scores cosines in d dimensions; the LangSplat-style
    baseline decodes the rendered code map back to D and scores relevancy. Rendering the feature map is
    the same kind of work for both and reported apart.
    """
    cam = scene.frames[view].camera
    text = queries[specific[0] if specific else 0].text
    r = cfg.latency_repeats
    space = lf.space
    saaf_render = bl.FieldRenderer(run, cfg.query.field)
    feat, t_text = _timed(lambda: np.asarray(lf.encoder.encode_texts([text]), np.float32), r)
    (codes, _), t_render = _timed(lambda: saaf_render.render(cam), r)
    q, t_comp = _timed(lambda: np.asarray(space.encode(feat))[0], r)
    e = codes.reshape(-1, codes.shape[-1])

    def saaf_score() -> np.ndarray:
        lf.decision.decide(space.ambiguity(q[None]))  # the ambiguity decision is part of every SaaF answer
        return (l2_normalise(e) @ l2_normalise(q)) > space.tau

    _, t_score = _timed(saaf_score, r)
    out: dict[str, Any] = {
        "view": view,
        "saaf": _ms(t_text, t_comp, t_score, t_render),
    }
    if ls is not None:
        (ls_codes, _), t_render_ls = _timed(lambda: ls.renderer.render(cam), r)
        ls_e = ls_codes.reshape(-1, ls_codes.shape[-1])
        dec, t_dec = _timed(lambda: np.asarray(ls.space.decode(ls_e)), r)
        _, t_rel = _timed(
            lambda: bl.langsplat_mask(bl.relevancy(dec, feat[0], ls.canon).reshape(cam.height, cam.width)), r
        )
        out["langsplat"] = _ms(t_text, t_dec, t_rel, t_render_ls)
        s, lsm = out["saaf"], out["langsplat"]
        out["ratio_langsplat_over_saaf"] = lsm["total"] / s["total"]
        out["ratio_without_text"] = (lsm["compression"] + lsm["scoring"]) / (s["compression"] + s["scoring"])
    return out


def _ms(text: float, comp: float, score: float, render: float) -> dict[str, float]:
    return {
        "text_encoding": text * 1e3,
        "compression": comp * 1e3,
        "scoring": score * 1e3,
        "total": (text + comp + score) * 1e3,
        "render": render * 1e3,
    }


def run_eval(run: Run, cfg: EvalConfig) -> StageResult:
    """Evaluate ``run`` into ``RUN/eval`` (metrics.json, report.html); skipped when nothing changed."""
    from saaf.eval.report import write_report

    cfg.validate()
    q = cfg.query
    calibration = q.calibration or calibration_stage(q.autoencoder)
    upstream = ["scene", "splat", "tracks", "labels", "features", q.autoencoder, calibration, q.field]
    config = dataclasses.asdict(cfg)
    if cfg.queries:
        qpath = Path(cfg.queries).resolve()
        config["queries"] = str(qpath)
        config["queries_digest"] = config_hash(read_json(qpath))

    def build(out: Path, work: Path) -> dict[str, Any]:
        metrics, view_data = evaluate(run, cfg)
        if cfg.ablation:
            from saaf.eval.ablation import run_ablation

            metrics["ablation"] = run_ablation(run, cfg)
        write_json(out / "metrics.json", metrics)
        write_text(out / "report.html", write_report(metrics, view_data, run))
        return headline(metrics)

    return run.run_stage("eval", config, upstream, build)


def headline(metrics: dict[str, Any]) -> dict[str, Any]:
    """The few numbers worth a summary line (also stored in the stage manifest)."""
    m = metrics["methods"]
    out = {f"{k}_miou": v["miou"] for k, v in m.items()}
    out["saaf_auroc"] = m["saaf"]["ambiguity"]["auroc"]
    out["saaf_ambiguity_accuracy"] = m["saaf"]["ambiguity"]["accuracy"]
    out["clarification_recall"] = m["saaf"]["clarification_recall"]
    if "ratio_langsplat_over_saaf" in metrics["latency_ms"]:
        out["latency_ratio"] = metrics["latency_ms"]["ratio_langsplat_over_saaf"]
    for kind, fig in m["saaf"].get("kinds", {}).get("per_kind", {}).items():
        for key in ("right_set", "miou", "count_exact", "absent_answered"):
            if key in fig:
                out[f"{kind}_{key}"] = fig[key]
    return out
