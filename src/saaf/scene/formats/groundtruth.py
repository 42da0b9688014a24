"""``scene.json`` (ground-truth objects) and ``queries.json`` (evaluation queries); extra keys are ignored."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from saaf.errors import SaafError
from saaf.io import read_json
from saaf.scene.scene import Instance, Query

KINDS = ("object", "background")


def _matrix(v: Any, shape: tuple[int, int], path: Path, what: str) -> np.ndarray | None:
    if v is None:
        return None
    try:
        a = np.asarray(v, np.float64)
    except (TypeError, ValueError):
        a = np.zeros(0)
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise SaafError(path, f"{what} must be a {shape[0]}x{shape[1]} matrix of finite numbers")
    return a


def read_instances(path: Path) -> tuple[list[Instance], int]:
    """Instances of a ``scene.json`` and its ``background_id`` (default 0)."""
    meta = read_json(path)
    if not isinstance(meta, dict) or not isinstance(meta.get("instances", []), list):
        raise SaafError(path, "must be a JSON object with an 'instances' list")
    bg = meta.get("background_id", 0)
    if not isinstance(bg, int) or isinstance(bg, bool):
        raise SaafError(path, f"background_id must be an integer, got {bg!r}")
    out = []
    seen = set()
    for k, d in enumerate(meta.get("instances", [])):
        what = f"instances[{k}]"
        if not isinstance(d, dict):
            raise SaafError(path, f"{what} must be an object")
        iid = d.get("id")
        if not isinstance(iid, int) or isinstance(iid, bool) or iid == bg:
            raise SaafError(
                path, f"{what}: 'id' must be an integer other than background_id {bg}, got {iid!r}"
            )
        if iid in seen:
            raise SaafError(path, f"{what}: id {iid} appears twice")
        seen.add(iid)
        if not isinstance(d.get("label"), str) or not d["label"]:
            raise SaafError(path, f"{what}: needs a 'label' string")
        kind = d.get("kind", "object")
        if kind not in KINDS:
            raise SaafError(path, f"{what}: kind must be 'object' or 'background', got {kind!r}")
        supers = d.get("supercategories", [])
        if not isinstance(supers, list) or not all(isinstance(s, str) for s in supers):
            raise SaafError(path, f"{what}: supercategories must be a list of strings")
        out.append(
            Instance(
                id=iid,
                label=d["label"],
                category=str(d.get("category", "")),
                supercategories=list(supers),
                color=str(d.get("color", "")),
                description=str(d.get("description", "")),
                aabb_world=_matrix(d.get("aabb_world"), (2, 3), path, f"{what}: aabb_world"),
                pose_world=_matrix(d.get("pose_world"), (4, 4), path, f"{what}: pose_world"),
                kind=kind,
            )
        )
    return out, bg


def read_queries(path: Path) -> list[Query]:
    """Queries of a ``queries.json``: a list (or ``{"queries": [...]}``) of ``{text, ids, ambiguous}``.

    A missing ``ambiguous`` means "more than one id".
    """
    meta = read_json(path)
    items = meta.get("queries") if isinstance(meta, dict) else meta
    if not isinstance(items, list):
        raise SaafError(path, "must be a JSON list of queries")
    out = []
    for k, d in enumerate(items):
        what = f"query {k}"
        if not isinstance(d, dict) or not isinstance(d.get("text"), str) or not d["text"].strip():
            raise SaafError(path, f"{what}: needs a non-empty 'text' string")
        ids = d.get("ids")
        if (
            not isinstance(ids, list)
            or not ids
            or not all(isinstance(i, int) and not isinstance(i, bool) for i in ids)
        ):
            raise SaafError(path, f"{what} ({d['text']!r}): 'ids' must be a non-empty list of instance ids")
        amb = d.get("ambiguous", len(ids) > 1)
        if not isinstance(amb, bool):
            raise SaafError(path, f"{what} ({d['text']!r}): 'ambiguous' must be true or false")
        out.append(Query(text=d["text"], ids=list(ids), ambiguous=amb))
    return out
