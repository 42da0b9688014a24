"""Query kinds in a queries file, and how ``saaf eval`` scores each (docs/QUERIES.md).

A queries-file entry may carry ``kind``: "plain" (default: a noun phrase, scored by saaf.eval.protocol as
before), "relational", "negation", "superlative" (one instance wanted), "plural" (every instance of
``ids``, answered at once: ``ambiguous: false`` with several ids), "count" (``count``: the expected
number; ``ids`` the instances counted) or "absent" (nothing in the scene: ``ids`` empty). A relational
entry may name ``anchor_ids``, the instances its anchor phrase means, so that an answer with the anchor is
counted. ``view``: the view whose camera left and right are read in (view-relative wording).

Every kind is answered once by the query model (saaf.query.compose.QueryModel), as every entry point
answers it; the figures read the answers: the right instance set (the answered tracks' ground-truth ids
equal ``ids``), mask IoU of the union of the answer's masks against the union of ``ids`` in each held-out
view where those are visible (an answer with no instance scores 0), count exact, absent answered (kind
"absent", no track, no question), questions asked, and answers that include an anchor instance.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from saaf.errors import SaafError
from saaf.eval.metrics import mask_iou, mean
from saaf.io import read_json

KINDS = ("plain", "relational", "negation", "superlative", "plural", "count", "absent")
# Kinds whose answer is one instance.
SINGLE = ("relational", "negation", "superlative")


@dataclass
class KindQuery:
    """One query of a kind (see the module docstring)."""

    text: str
    ids: list[int]
    kind: str = "plain"
    ambiguous: bool = False
    count: int | None = None
    anchor_ids: list[int] = field(default_factory=list)
    view: int | None = None

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "text": self.text,
            "ids": self.ids,
            "ambiguous": self.ambiguous,
            "kind": self.kind,
        }
        if self.count is not None:
            out["count"] = self.count
        if self.anchor_ids:
            out["anchor_ids"] = self.anchor_ids
        if self.view is not None:
            out["view"] = self.view
        return out


def parse_entry(q: Any, where: str | Path, k: int) -> KindQuery:
    """One queries-file entry as a KindQuery; a SaafError naming the file and entry when it is malformed."""
    if not isinstance(q, dict) or not isinstance(q.get("text"), str) or not isinstance(q.get("ids"), list):
        raise SaafError(where, f"entry {k} needs 'text' (string) and 'ids' (list of instance ids)")
    kind = q.get("kind", "plain")
    if kind not in KINDS:
        raise SaafError(where, f"entry {k} ({q['text']!r}): kind {kind!r} is not one of {', '.join(KINDS)}")
    ids = [int(i) for i in q["ids"]]
    count = q.get("count")
    if kind == "count" and not (isinstance(count, int) and count >= 0):
        raise SaafError(where, f"entry {k} ({q['text']!r}): a count query needs 'count', an integer >= 0")
    if kind == "absent" and ids:
        raise SaafError(where, f"entry {k} ({q['text']!r}): an absent query has no ids")
    if kind in SINGLE and len(ids) != 1:
        raise SaafError(where, f"entry {k} ({q['text']!r}): a {kind} query names one instance in 'ids'")
    ambiguous = bool(q.get("ambiguous", len(ids) > 1 and kind == "plain"))
    view = q.get("view")
    return KindQuery(
        text=q["text"],
        ids=ids,
        kind=kind,
        ambiguous=ambiguous,
        count=count if kind == "count" else None,
        anchor_ids=[int(i) for i in q.get("anchor_ids", [])],
        view=None if view is None else int(view),
    )


def load_kind_queries(path: str | Path) -> list[KindQuery]:
    """Every entry of a queries file (docs/SCENE_FORMAT.md, with the kinds above)."""
    data = read_json(path)
    if not isinstance(data, list):
        raise SaafError(path, "a queries file must hold a JSON list of {text, ids, ambiguous}")
    return [parse_entry(q, path, k) for k, q in enumerate(data)]


def has_kinds(queries: list[KindQuery]) -> bool:
    return any(q.kind != "plain" for q in queries)


def score_kinds(
    model: Any,
    scene: Any,
    queries: list[KindQuery],
    views: list[int],
    gt_of: dict[int, int],
    min_visible: int = 20,
) -> dict[str, Any]:
    """Per kind of ``queries`` (plain ones left to the protocol), the figures of the module docstring, and
    one row per query. ``model``: a QueryModel; ``gt_of``: track id -> ground-truth id
    (saaf.eval.protocol.track_to_gt)."""
    from saaf.eval.protocol import saaf_view

    lf = model.field
    rows: list[dict[str, Any]] = []
    kind_queries = [q for q in queries if q.kind != "plain"]
    answers = [model.answer(q.text, view=q.view) for q in kind_queries]
    gt_masks: dict[int, np.ndarray] = {}
    codes = [a.retrieval_codes() for a in answers]
    ious: list[dict[int, float]] = [{} for _ in kind_queries]
    with_codes = [k for k, c in enumerate(codes) if c is not None]
    for v in views:
        gt = gt_masks.setdefault(v, scene.load_instance(v))
        masks = saaf_view(lf, [codes[k] for k in with_codes], v)[0] if with_codes else []
        mask_of = dict(zip(with_codes, masks, strict=True))
        for k, q in enumerate(kind_queries):
            if not q.ids:
                continue
            g = np.isin(gt, q.ids)
            if g.sum() < min_visible:
                continue
            ious[k][v] = mask_iou(mask_of[k], g) if k in mask_of else 0.0
    for k, (q, a) in enumerate(zip(kind_queries, answers, strict=True)):
        tracks = a.track_ids
        got = sorted({gt_of.get(t, 0) for t in tracks})
        row: dict[str, Any] = {
            "text": q.text,
            "kind": q.kind,
            "ids": q.ids,
            "answer_kind": a.kind,
            "say": a.say,
            "tracks": tracks,
            "answer_ids": got,
            "right_set": bool(q.ids) and got == sorted(set(q.ids)),
            "question": a.kind == "question",
            "anchor_answer": bool(set(got) & set(q.anchor_ids)),
            "parse": a.parse.to_dict(),
            "iou": mean(ious[k].values()) if ious[k] else None,
        }
        if q.kind == "count":
            row["count"], row["expected_count"] = a.count, q.count
            row["count_exact"] = a.count == q.count
        if q.kind == "absent":
            row["absent_answered"] = a.kind == "absent" and not tracks
        rows.append(row)
    out: dict[str, Any] = {"per_kind": {}, "queries": rows}
    for kind in KINDS[1:]:
        rs = [r for r in rows if r["kind"] == kind]
        if not rs:
            continue
        out["per_kind"][kind] = kind_figures(kind, rs)
    return out


def kind_figures(kind: str, rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The figures of one query kind over its scored ``rows``: how many, how many got a question, and
    the absent share (absent queries) or the right-set share, mIoU and anchor answers (the rest), plus
    exact counts for count queries."""
    fig: dict[str, Any] = {"n": len(rows), "questions": sum(r["question"] for r in rows)}
    if kind == "absent":
        fig["absent_answered"] = mean(r["absent_answered"] for r in rows)
    else:
        fig["right_set"] = mean(r["right_set"] for r in rows)
        fig["miou"] = mean(r["iou"] for r in rows if r["iou"] is not None)
        fig["anchor_answers"] = sum(r["anchor_answer"] for r in rows)
    if kind == "count":
        fig["count_exact"] = mean(r["count_exact"] for r in rows)
    return fig
