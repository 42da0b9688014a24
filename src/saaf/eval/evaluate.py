"""``saaf eval``: SaaF and its baselines on the same tracks and features, scored against ground truth.

Protocol (docs/DESIGN.md §7). Views are the held-out ones by default. For each view and *specific* query, the
IoU of the predicted mask with the union of the query's ground-truth instance masks, over the views where
that union is visible; mean over queries per view, then over views. Closed-set: among the specific queries
of the scene each pixel that some query selects takes the query that scores it highest. Ambiguity: AUROC
of the ambiguity score for ambiguous vs specific queries and accuracy of the calibrated decision.
Clarification: for ambiguous queries, the share of their true instances among the offered candidates.
3D: centroid error and box IoU against ``aabb_world``. Track ids map to ground-truth ids by majority overlap
of the track masks with the ground-truth instance maps, background counted as the offline labeller counts it
(``saaf.eval.metrics.dominant_id``; evaluation only, no stage sees ground truth). ``specific_at_iou0`` lists
the specific queries SaaF misses, flagged or with the track retrieved and whether it is a background one.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from saaf.errors import SaafError
from saaf.eval import baselines as bl
from saaf.eval.metrics import (
    accuracy,
    box_center,
    box_iou_3d,
    majority_map,
    mask_iou,
    mean,
    object_ids,
)
from saaf.io import config_hash, read_json, write_json, write_text
from saaf.pipeline import Run, StageResult
from saaf.scene.scene import Query
from saaf.space.calibrate import auroc, calibrate_threshold

VIEWS = ("train", "test", "all")
METHODS = ("saaf", "langsplat", "raw")


@dataclass
class EvalConfig:
    """Config of the evaluation.

    Attributes:
        views: "test" (held-out views, default), "train" or "all".
        queries: a queries file in the docs/SCENE_FORMAT.md layout, anywhere; None = the scene's queries.json.
        baselines: also train and score the LangSplat-style and raw-feature baselines.
        ablation: also train and score the paper's ablation grid (best frame x label set).
        examples: views per query shown with masks in the report.
        latency_repeats: timed repetitions per latency figure (the median is reported).
        min_visible: ground-truth pixels a query's objects need in a view for that view to be scored.
    """

    views: str = "test"
    queries: str | None = None
    baselines: bool = True
    ablation: bool = False
    examples: int = 2
    latency_repeats: int = 5
    min_visible: int = 20

    def validate(self) -> None:
        if self.views not in VIEWS:
            raise SaafError("--views", f"unknown view set {self.views!r}; choose {', '.join(VIEWS)}")
        if self.examples < 0 or self.latency_repeats < 1:
            raise SaafError("EvalConfig", "examples must be >= 0 and latency_repeats >= 1")


def load_queries(path: str | Path) -> list[Query]:
    """Queries from a file in the docs/SCENE_FORMAT.md layout (a JSON list of {text, ids, ambiguous})."""
    data = read_json(path)
    if not isinstance(data, list):
        raise SaafError(path, "a queries file must hold a JSON list of {text, ids, ambiguous}")
    out = []
    for k, q in enumerate(data):
        if (
            not isinstance(q, dict)
            or not isinstance(q.get("text"), str)
            or not isinstance(q.get("ids"), list)
        ):
            raise SaafError(path, f"entry {k} needs 'text' (string) and 'ids' (list of instance ids)")
        ids = [int(i) for i in q["ids"]]
        out.append(Query(text=q["text"], ids=ids, ambiguous=bool(q.get("ambiguous", len(ids) > 1))))
    return out


def select_views(scene, views: str) -> list[int]:
    train, test = scene.split()
    chosen = {"train": train, "test": test, "all": sorted(train + test)}[views]
    if not chosen:
        raise SaafError("--views", f"the scene has no {views} views (test_every={scene.test_every})")
    return chosen


@dataclass
class ViewData:
    """What one evaluated view contributes (kept for the report, not written to metrics.json)."""

    index: int
    rgb: np.ndarray  # [H, W, 3] rendered
    gt: np.ndarray  # [H, W] ground-truth ids
    masks: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)  # method -> query -> [H, W] bool


def _gt_mask(gt: np.ndarray, ids: list[int]) -> np.ndarray:
    return np.isin(gt, ids)


def _closed_set(scores: np.ndarray, opens: np.ndarray, groups: list[int] | None = None) -> np.ndarray:
    """Closed-set masks [Q, H, W]: each pixel selected by any query (opens [Q, H, W]) goes to the query
    that scores it highest (scores [Q, H, W]). Queries of the same ``groups`` value (synonyms: the same
    ground-truth ids) share their pixels, so that "bread" and "loaf of bread" do not split the loaf."""
    if not len(scores):
        return opens
    groups = list(range(len(scores))) if groups is None else groups
    fg = opens.any(axis=0)
    best = np.asarray(groups)[scores.argmax(axis=0)]
    return np.stack([fg & (best == g) for g in groups])


def _timed(fn, repeats: int) -> tuple[Any, float]:
    """(result, median seconds) of ``fn()`` over ``repeats`` calls."""
    times = []
    out = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return out, float(np.median(times))


def saaf_view(lf, q_codes: np.ndarray, view: int) -> tuple[np.ndarray, np.ndarray]:
    """SaaF's open-query masks [Q, H, W] (the query API's own) and cosine maps [Q, H, W] for ``view``."""
    codes, _ = lf.render_view(view)
    h, w, d = codes.shape
    opens = np.stack([np.asarray(lf.query_code(q, view).mask, bool) for q in q_codes])
    cos = (bl.normalise(codes.reshape(-1, d)) @ bl.normalise(q_codes).T).T.reshape(len(q_codes), h, w)
    return opens, cos


def score_views(
    scene, views: list[int], queries: list[Query], specific: list[int], predict, min_visible: int
) -> tuple[dict[str, dict[int, float]], dict[str, dict[int, float]], dict[int, np.ndarray]]:
    """Per-query, per-view IoU (open and closed-set) of ``predict(view) -> (opens, scores)`` over the
    specific queries; also returns the open masks per view for the report."""
    iou: dict[str, dict[int, float]] = {}
    closed_iou: dict[str, dict[int, float]] = {}
    masks = {}
    targets = [tuple(sorted(queries[k].ids)) for k in specific]
    groups = [targets.index(t) for t in targets]
    for v in views:
        gt = scene.load_instance(v)
        opens, scores = predict(v)
        closed = _closed_set(scores, opens, groups)
        masks[v] = opens
        for j, k in enumerate(specific):
            g = _gt_mask(gt, queries[k].ids)
            if g.sum() < min_visible:
                continue
            iou.setdefault(queries[k].text, {})[v] = mask_iou(opens[j], g)
            closed_iou.setdefault(queries[k].text, {})[v] = mask_iou(closed[j], g)
    return iou, closed_iou, masks


def evaluate(run: Run, cfg: EvalConfig, progress: bool = True) -> tuple[dict[str, Any], list[ViewData]]:
    """Score SaaF (and the baselines) on ``run``. Returns (metrics, per-view data for the report)."""
    from saaf.query import LanguageField
    from saaf.track import TrackSet

    cfg.validate()
    scene = run.load_scene()
    if not scene.has_instances:
        raise SaafError(run.scene_root, "evaluation needs ground-truth instance maps (instance/)")
    queries = load_queries(cfg.queries) if cfg.queries else list(scene.queries)
    if not queries:
        raise SaafError(run.scene_root, "no queries: the scene has no queries.json; pass --queries FILE")
    views = select_views(scene, cfg.views)
    specific = [k for k, q in enumerate(queries) if not q.ambiguous and len(q.ids) == 1]

    tracks = TrackSet.load(run.require("tracks"))
    # Background counted (id 0 with no entry and kind-"background" instances pooled), as the labeller does.
    track_to_gt = majority_map(
        ((tracks.id_map(f), scene.load_instance(f)) for f in tracks.frames), object_ids(scene)
    )

    lf = LanguageField.load(run)
    space = lf.space
    text_feats = np.asarray(lf.encoder.encode_texts([q.text for q in queries]), np.float32)  # [Q, D]
    q_codes = np.asarray(space.encode(text_feats), np.float32)  # [Q, d]
    protos, proto_ids = np.asarray(space.reference_codes), np.asarray(space.prototypes.track_ids)

    predictors = {"saaf": lambda v: saaf_view(lf, q_codes[specific], v)}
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
        "track_to_gt": {str(k): v for k, v in track_to_gt.items()},
        "simulated": bool(getattr(lf.encoder, "simulated", False)),
        "methods": {},
    }
    # Specific queries about objects (not table, floor or walls): the 3D-OVS-style figure.
    objects = {queries[k].text for k in specific if _kind(scene, queries[k].ids[0]) == "object"}
    view_masks: dict[str, dict[int, np.ndarray]] = {}
    for m, predict in tqdm(predictors.items(), desc="eval methods", disable=not progress):
        iou, closed, view_masks[m] = score_views(scene, views, queries, specific, predict, cfg.min_visible)
        metrics["methods"][m] = {
            "miou": _view_mean(iou, views),
            "miou_objects": _view_mean({t: d for t, d in iou.items() if t in objects}, views),
            "miou_closed": _view_mean(closed, views),
            "per_query_iou": {t: mean(d.values()) for t, d in iou.items()},
            "per_query_iou_closed": {t: mean(d.values()) for t, d in closed.items()},
        }
    answers = [
        lf.query_code(q_codes[k], None, text=q.text, feature=text_feats[k]) for k, q in enumerate(queries)
    ]
    metrics["methods"]["saaf"].update(_saaf_answers(queries, answers, space, q_codes, track_to_gt, scene))
    metrics["methods"]["saaf"]["specific_at_iou0"] = _failures(
        metrics["methods"]["saaf"], lf.background_tracks, track_to_gt
    )
    if raw is not None:
        metrics["methods"]["raw"].update(_raw_ambiguity(run, raw, queries, raw_cos))
        metrics["methods"]["langsplat"]["ambiguity"] = None  # LangSplat has no ambiguity test
    metrics["latency_ms"] = _latency(run, scene, views[0], queries, specific, lf, ls, cfg)

    view_data = []
    for v in views:
        vd = ViewData(v, lf.render_rgb(v), scene.load_instance(v))
        for m, per_view in view_masks.items():
            vd.masks[m] = {queries[k].text: per_view[v][j] for j, k in enumerate(specific)}
        view_data.append(vd)
    return metrics, view_data


def _kind(scene, instance_id: int) -> str | None:
    """``kind`` of a ground-truth instance, None when the scene has no such id (a foreign queries file)."""
    return next((i.kind for i in scene.instances if i.id == instance_id), None)


def _view_mean(per_query: dict[str, dict[int, float]], views: list[int]) -> float:
    """Mean over queries per view, then over views (views where no query is visible are left out)."""
    per_view = [mean(d[v] for d in per_query.values() if v in d) for v in views]
    return mean(per_view)


def _saaf_answers(queries, answers, space, q_codes, track_to_gt, scene) -> dict[str, Any]:
    """Ambiguity, clarification and 3D metrics of the SaaF answers."""
    truth = [q.ambiguous for q in queries]
    scores = np.asarray(space.ambiguity(q_codes), np.float64)
    norms = np.linalg.norm(q_codes, axis=1)
    flagged = [bool(a.ambiguous) for a in answers]
    per_query = []
    recalls, cerr, biou, answered = [], [], [], []
    for q, a, s, n in zip(queries, answers, scores, norms, strict=True):
        cand_tracks = [int(c.track_id) for c in (a.candidates or [])]
        cand_gt = sorted({track_to_gt.get(t, 0) for t in cand_tracks} - {0})
        row: dict[str, Any] = {
            "text": q.text,
            "ambiguous_truth": q.ambiguous,
            "flagged": bool(a.ambiguous),
            "track": None if a.track_id is None else int(a.track_id),
            "score": float(s),
            "norm": float(n),
            "candidate_ids": cand_gt,
        }
        if q.ambiguous:
            row["recall"] = len(set(cand_gt) & set(q.ids)) / len(q.ids)
            recalls.append(row["recall"])
        elif len(q.ids) == 1 and _kind(scene, q.ids[0]) == "object":
            gt_box = scene.instance(q.ids[0]).aabb_world
            row["box_answered"] = a.box is not None
            answered.append(row["box_answered"])
            if gt_box is not None and a.box is not None:
                row["box"], row["centroid"] = np.asarray(a.box).tolist(), np.asarray(a.centroid).tolist()
                row["gt_box"] = np.asarray(gt_box).tolist()
                row["centroid_error_m"] = float(np.linalg.norm(np.asarray(a.centroid) - box_center(gt_box)))
                row["box_iou"] = box_iou_3d(np.asarray(a.box), gt_box)
                cerr.append(row["centroid_error_m"])
                biou.append(row["box_iou"])
        per_query.append(row)
    return {
        "ambiguity": {
            "scorer": space.scorer.name,
            "threshold": space.threshold,
            "auroc": auroc(scores, np.asarray(truth)),
            "auroc_norm": auroc(-norms, np.asarray(truth)),
            "accuracy": accuracy(flagged, truth),
        },
        "clarification_recall": mean(recalls),
        "centroid_error_m": mean(cerr),
        "box_iou": mean(biou),
        "box_answered": mean(answered),
        "answers": per_query,
    }


def _failures(saaf: dict[str, Any], background_tracks, track_to_gt: dict[int, int]) -> list[dict[str, Any]]:
    """The specific queries SaaF scores at IoU < 0.05, each with why: flagged ambiguous (no mask), or the
    track it retrieved, and whether that track is a background one (labels.json kind, or mapped to no
    object by the ground-truth vote) — the failure a background track causes."""
    rows = {r["text"]: r for r in saaf["answers"]}
    out = []
    for text, iou in saaf["per_query_iou"].items():
        if not iou < 0.05:
            continue
        r = rows.get(text, {})
        tid = r.get("track")
        bg = tid is not None and (tid in background_tracks or track_to_gt.get(tid, 0) == 0)
        out.append(
            {"text": text, "iou": iou, "flagged": r.get("flagged"), "track": tid, "background_track": bg}
        )
    return out


def _raw_ambiguity(run: Run, raw: bl.RawFeatureMethod, queries, raw_cos: np.ndarray) -> dict[str, Any]:
    """The gap score on raw D-dim cosines, its threshold calibrated on the training labels like SaaF's."""
    from saaf.io import read_npz
    from saaf.space.train import label_pairs

    labels = read_json(run.require("labels") / "labels.json")
    text = read_npz(run.require("features") / "text.npz")
    shared = {t for t, _, sh in label_pairs(labels) if sh}  # the same ambiguity truth as SaaF's calibration
    cal_cos = raw.cosines(text["feats"])
    cal_truth = np.asarray([str(t) in shared for t in text["texts"]])
    thr = calibrate_threshold(_gap(cal_cos), cal_truth)
    s = _gap(raw_cos)
    truth = [q.ambiguous for q in queries]
    return {
        "ambiguity": {
            "scorer": "gap (raw)",
            "threshold": thr.threshold,
            "auroc": auroc(s, np.asarray(truth)),
            "accuracy": accuracy(s > thr.threshold, truth),
        }
    }


def _gap(cos: np.ndarray) -> np.ndarray:
    """Negated gap between best and second-best cosine per row of [Q, T] (higher = more ambiguous)."""
    c = np.sort(cos, axis=1)
    return -(c[:, -1] - c[:, -2])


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
    saaf_render = bl.FieldRenderer(run, "field")
    feat, t_text = _timed(lambda: np.asarray(lf.encoder.encode_texts([text]), np.float32), r)
    (codes, _), t_render = _timed(lambda: saaf_render.render(cam), r)
    q, t_comp = _timed(lambda: np.asarray(space.encode(feat))[0], r)
    e = codes.reshape(-1, codes.shape[-1])

    def saaf_score() -> np.ndarray:
        space.is_ambiguous(q[None])  # the ambiguity test is part of every SaaF answer
        return (bl.normalise(e) @ bl.normalise(q)) > space.tau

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
    upstream = ["scene", "splat", "tracks", "labels", "features", "autoencoder", "calibration", "field"]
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
    return out
