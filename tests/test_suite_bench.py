"""benchmarks/suite_bench.py's own bookkeeping: query resolution, split-object counts, per-seed means."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "suite_bench.py"


@pytest.fixture(scope="module")
def sb():
    spec = importlib.util.spec_from_file_location("suite_bench", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class _Run:
    def __init__(self, root: Path) -> None:
        self.root = root

    def require(self, stage: str) -> Path:
        return self.root / stage


def _label(text: str) -> dict:
    return {"text": text, "level": "specific"}


def test_split_objects_counts_object_tracks_sharing_a_first_label(sb, tmp_path: Path) -> None:
    (tmp_path / "labels").mkdir()
    instances = [
        {"track_id": 1, "kind": "object", "labels": [_label("red mug"), _label("mug")]},
        {"track_id": 2, "kind": "object", "labels": [_label("Red mug")]},
        {"track_id": 3, "kind": "object", "labels": [_label("lemon")]},
        {"track_id": 4, "kind": "background", "labels": [_label("background")]},
        {"track_id": 5, "kind": "background", "labels": [_label("background")]},
        {"track_id": 6, "kind": "object", "labels": [_label("mug")]},  # second label of 1: not a split
    ]
    (tmp_path / "labels" / "labels.json").write_text(json.dumps({"instances": instances}))
    assert sb.split_objects(_Run(tmp_path)) == {"red mug": [1, 2]}


def test_resolve_queries_drops_absent_and_training_wordings(sb) -> None:
    scene = {"instances": [{"id": 3, "name": "red_apple"}, {"id": 5, "name": "green_apple"}]}
    queries = [
        {"text": "the scarlet apple", "objects": ["red_apple"]},
        {"text": "an apple", "objects": ["red_apple", "green_apple", "yellow_apple"]},
        {"text": "a soda can", "objects": ["red_can"]},
        {"text": "Green Apple", "objects": ["green_apple"]},
    ]
    out, dropped = sb.resolve_queries(queries, scene, {"green apple"})
    assert out == [
        {"text": "the scarlet apple", "ids": [3], "ambiguous": False},
        {"text": "an apple", "ids": [3, 5], "ambiguous": True},
    ]
    assert dropped == {"absent_objects": ["a soda can"], "training_label": ["Green Apple"]}


def _row(sb, seed: int, miou: float) -> dict:
    figures = {k: 0.5 for _, k in sb.COLUMNS}
    figures.update(saaf_miou=miou, raw_miou=0.25)
    return {
        "family": "small",
        "seed": seed,
        "own": dict(figures),
        "paraphrases": dict(figures),
        "fit_seconds": 10.0,
    }


def test_write_results_means_per_seed_and_fast_minus_full(sb, tmp_path: Path) -> None:
    full = {"a_s11": _row(sb, 11, 0.9), "a_s12": _row(sb, 12, 0.7), "b_s12": _row(sb, 12, 0.5)}
    sb.write_results(tmp_path / "suite_bench_full.json", full, False, (0.0, 0.0, 0.0))
    fast = {"a_s11": _row(sb, 11, 0.8), "a_s12": _row(sb, 12, 0.7)}
    out = sb.write_results(tmp_path / "suite_bench_fast.json", fast, True, (0.0, 0.0, 0.0))
    full_out = json.loads((tmp_path / "suite_bench_full.json").read_text())
    assert full_out["mean"]["paraphrases"]["saaf_miou"] == pytest.approx(0.7)
    assert full_out["mean_per_seed"]["11"]["paraphrases"]["saaf_miou"] == pytest.approx(0.9)
    assert full_out["mean_per_seed"]["12"]["paraphrases"]["saaf_miou"] == pytest.approx(0.6)
    # fast minus full on the two scenes both ran: (0.8 - 0.9 + 0.7 - 0.7) / 2
    assert out["fast_minus_full"]["scenes"] == ["a_s11", "a_s12"]
    assert out["fast_minus_full"]["paraphrases_saaf_miou"] == pytest.approx(-0.05)


def test_iou0_queries_name_the_track_their_mask_came_from(sb) -> None:
    answers = [
        {"text": "the citrus", "flagged": False, "track": 7},
        {"text": "the cup", "flagged": True, "track": None},
        {"text": "the fruit", "flagged": False, "track": 2},
        {"text": "the pear", "flagged": False, "track": 3},
    ]
    metrics = {
        "queries": [{"text": a["text"], "ambiguous": False} for a in answers],
        "specific": [a["text"] for a in answers],
        "track_to_gt": {"2": 5, "3": 4, "7": 0},
        "methods": {
            "saaf": {
                "miou": 0.25,
                "per_query_iou": {"the citrus": 0.0, "the cup": 0.0, "the fruit": 0.0, "the pear": 1.0},
                "ambiguity": {"auroc": None, "accuracy": 1.0},
                "clarification_recall": None,
                "answers": answers,
            }
        },
    }
    out = sb.query_set_metrics(metrics, {2: "object", 3: "object", 7: "background"})
    assert out["specific_at_iou0"] == 3
    assert out["iou0_background_track"] == 1
    assert out["iou0_queries"] == {
        "the citrus": "wrong region: background track 7 (ground-truth id 0)",
        "the cup": "flagged ambiguous",
        "the fruit": "wrong region: object track 2 (ground-truth id 5)",
    }
