"""The evaluation protocol (docs/DESIGN.md §7), the one place that says what is scored and how.

Views are the held-out ones by default. For each view and *specific* query (``Query.specific``), the IoU
of the predicted mask with the union of the query's ground-truth instance masks, over the views where that
union covers at least ``min_visible`` pixels; mean over queries per view, then over views. Closed-set:
among the specific queries of the scene each pixel that some query selects takes the query that scores it
highest. Track ids map to ground-truth ids by majority overlap of the track masks with the instance maps,
background counted (``saaf.scene.truth.dominant_id``; evaluation only, no stage sees ground truth); a
background track maps to the background instance it lies on where the scene writes background as
instances (:func:`track_to_gt`).

``saaf eval`` (``saaf.eval.evaluate``), the ablation grid (``saaf.eval.ablation``) and the query checks
(``saaf.eval.checks``) all score through these functions.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro

from saaf.errors import SaafError
from saaf.eval.metrics import mask_iou, mean
from saaf.io import read_json
from saaf.query.config import QueryConfig
from saaf.scene.scene import Query
from saaf.scene.truth import majority_map, object_ids

VIEWS = ("train", "test", "all")

# predict(view) -> (open masks [Q, H, W] bool, scores [Q, H, W]) over the specific queries, in order.
Predictor = Callable[[int], tuple[np.ndarray, np.ndarray]]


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
        query: How SaaF is queried (field, autoencoder, decision, retrieval): the query API's settings.
    """

    views: str = "test"
    queries: str | None = None
    baselines: bool = True
    ablation: bool = False
    examples: int = 2
    latency_repeats: int = 5
    min_visible: int = 20
    query: Annotated[QueryConfig, tyro.conf.arg(name="")] = field(default_factory=QueryConfig)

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


def eval_queries(scene, cfg: EvalConfig) -> list[Query]:
    """The queries ``cfg`` names: its queries file, else the scene's queries.json (a SaafError if none)."""
    queries = load_queries(cfg.queries) if cfg.queries else list(scene.queries)
    if not queries:
        raise SaafError(scene.root, "no queries: the scene has no queries.json; pass --queries FILE")
    return queries


def specific_indices(queries: list[Query]) -> list[int]:
    """Indices of the specific queries (``Query.specific``), the ones retrieval is scored on."""
    return [k for k, q in enumerate(queries) if q.specific]


def select_views(scene, views: str) -> list[int]:
    """The frame indices of the view set ``views`` (train, test or all) of the scene's one split."""
    train, test = scene.split()
    chosen = {"train": train, "test": test, "all": sorted(train + test)}[views]
    if not chosen:
        raise SaafError("--views", f"the scene has no {views} views (test_every={scene.test_every})")
    return chosen


def track_to_gt(scene, tracks) -> dict[int, int]:
    """Track id -> ground-truth id by majority pixel overlap over the tracks' frames, background counted
    as the offline labeller counts it: an object's id, else 0 (background).

    When the scene writes its background as instances (``kind: "background"``: table, floor, walls), a
    track that lies mostly on background maps to the background instance holding most of its background
    pixels (a table track to the table's id, so that "the tabletop" answered with it is scored as a hit
    and its candidates name the table), or 0 where unlisted background (``background_id``) holds more.
    """
    if not scene.has_instances:
        raise SaafError(scene.root, "evaluation needs ground-truth instance maps (instance/)")
    objects = object_ids(scene)
    surfaces = {int(i.id) for i in scene.instances if i.kind == "background"} - {int(scene.background_id)}
    if not surfaces:
        return majority_map(((tracks.id_map(f), scene.load_instance(f)) for f in tracks.frames), objects)
    pairs = [(tracks.id_map(f), scene.load_instance(f)) for f in tracks.frames]
    out = majority_map(pairs, objects)
    # The same vote among the background ids alone, object pixels left out of the tracks.
    on_background = majority_map(((np.where(np.isin(g, list(objects)), 0, t), g) for t, g in pairs), surfaces)
    return {t: on_background.get(t, 0) if gt == 0 else gt for t, gt in out.items()}


def instance_kind(scene, instance_id: int) -> str | None:
    """``kind`` of a ground-truth instance, None when the scene has no such id (a foreign queries file)."""
    return next((i.kind for i in scene.instances if i.id == instance_id), None)


def closed_set(scores: np.ndarray, opens: np.ndarray, groups: list[int] | None = None) -> np.ndarray:
    """Closed-set masks [Q, H, W]: each pixel selected by any query (opens [Q, H, W]) goes to the query
    that scores it highest (scores [Q, H, W]). Queries of the same ``groups`` value (synonyms: the same
    ground-truth ids) share their pixels, so that "bread" and "loaf of bread" do not split the loaf."""
    if not len(scores):
        return opens
    groups = list(range(len(scores))) if groups is None else groups
    fg = opens.any(axis=0)
    best = np.asarray(groups)[scores.argmax(axis=0)]
    return np.stack([fg & (best == g) for g in groups])


def answer_queries(lf, queries: list[Query]) -> tuple[list[Any], np.ndarray, np.ndarray]:
    """Every query answered once, as the query API answers it (no view): (answers [QueryResult], text
    features [Q, D], codes [Q, d]). A SaafError when the space has no calibrated decision."""
    feats = np.asarray(lf.encoder.encode_texts([q.text for q in queries]), np.float32)
    codes = np.asarray(lf.space.encode(feats), np.float32)
    answers = [lf.query_code(codes[k], None, text=q.text, feature=feats[k]) for k, q in enumerate(queries)]
    return answers, feats, codes


def retrieval_codes(answers: list[Any] | None, codes: np.ndarray, specific: list[int]) -> list[np.ndarray]:
    """Per specific query, the codes [k, d] its mask is the union over: each answer's retrieval codes (the
    target's prototype where the query API retrieves with it, every named surface's prototype for a
    surface query), or the query's own code without answers."""
    if answers is None:
        return [codes[k][None] for k in specific]
    return [
        np.atleast_2d(
            answers[k].retrieval_codes
            if answers[k].retrieval_codes is not None
            else answers[k].retrieval_code
        )
        for k in specific
    ]


def saaf_view(lf, codes: Sequence[np.ndarray], view: int) -> tuple[np.ndarray, np.ndarray]:
    """SaaF's masks [Q, H, W] and cosine maps [Q, H, W] on ``view`` for ``codes`` (per query [d] or [k, d]):
    the codes the answers retrieve with (``QueryResult.retrieval_codes``), selected as the query API
    selects a mask (cosine of the rendered code > tau, ``saaf.query.boxes.cosine_to``; the best of a
    query's k codes, so the mask is the union over them)."""
    from saaf.query.boxes import cosine_to

    fmap, _ = lf.render_view(view)
    h, w, d = fmap.shape
    flat = fmap.reshape(-1, d)
    cos = np.stack([np.max([cosine_to(flat, c) for c in np.atleast_2d(cs)], axis=0) for cs in codes])
    cos = cos.reshape(len(codes), h, w)
    return cos > lf.tau, cos


def score_views(
    scene, views: list[int], queries: list[Query], specific: list[int], predict: Predictor, min_visible: int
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
        closed = closed_set(scores, opens, groups)
        masks[v] = opens
        for j, k in enumerate(specific):
            g = np.isin(gt, queries[k].ids)
            if g.sum() < min_visible:
                continue
            iou.setdefault(queries[k].text, {})[v] = mask_iou(opens[j], g)
            closed_iou.setdefault(queries[k].text, {})[v] = mask_iou(closed[j], g)
    return iou, closed_iou, masks


def view_mean(per_query: dict[str, dict[int, float]], views: list[int]) -> float:
    """Mean over queries per view, then over views (views where no query is visible are left out)."""
    return mean(mean(d[v] for d in per_query.values() if v in d) for v in views)


def candidate_recall(candidate_gt: list[int], truth: list[int]) -> float:
    """Share of an ambiguous query's true instances among the offered candidates' ground-truth ids."""
    return len(set(candidate_gt) & set(truth)) / len(truth)


def summary_of(per_query: dict[str, dict[int, float]]) -> dict[str, Any]:
    """Mean IoU per query over its scored views, and how many views scored it."""
    return {t: {"mean_iou": mean(d.values()), "views": len(d)} for t, d in per_query.items()}
