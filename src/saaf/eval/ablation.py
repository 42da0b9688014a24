"""The paper's ablation table: best-frame targets on/off x training labels none / specific / multiple.

Each cell trains its own autoencoder (``RUN/autoencoder_labels_<set>``; the run's own ``autoencoder`` for
"multiple") and field (``RUN/field_<bf|pf>_<set>``; the run's own ``field`` for best frame + multiple), all
derived from the run's configs so they train as long as SaaF itself, and skipped when already trained.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from tqdm import tqdm

from saaf.errors import SaafError
from saaf.eval import baselines as bl
from saaf.eval.protocol import (
    EvalConfig,
    answer_queries,
    eval_queries,
    retrieval_codes,
    saaf_view,
    score_views,
    select_views,
    specific_indices,
    view_mean,
)
from saaf.pipeline import Run

LABEL_SETS = ("none", "specific", "multiple")


def cell_names(best_frame: bool, labels: str) -> tuple[str, str]:
    """(autoencoder folder, field folder) of one ablation cell."""
    space = "autoencoder" if labels == "multiple" else f"autoencoder_labels_{labels}"
    field = (
        "field" if best_frame and labels == "multiple" else f"field_{'bf' if best_frame else 'pf'}_{labels}"
    )
    return space, field


GRID = [(bf, labels) for labels in LABEL_SETS for bf in (False, True)]


def run_ablation(
    run: Run, cfg: EvalConfig, cells: list[tuple[bool, str]] | None = None, progress: bool = True
) -> list[dict[str, Any]]:
    """Train every cell (best_frame, labels) of the grid, or of ``cells``, when needed, and score its
    retrieval on the evaluation views; one row per cell."""
    from dataclasses import replace

    from saaf.autoencoder.calibrate import auroc

    scene = run.scene()
    queries = eval_queries(scene, cfg)
    views = select_views(scene, cfg.views)
    specific = specific_indices(queries)
    rows = []
    for best_frame, labels in tqdm(GRID if cells is None else cells, desc="ablation", disable=not progress):
        space_name, field_name = cell_names(best_frame, labels)
        field_changes = {"targets": "best-frame" if best_frame else "per-frame"}
        if field_name != "field":  # the SaaF cell is the run's own field: scored, never retrained here
            bl.train_space_and_field(run, space_name, field_name, {"labels": labels}, field_changes)
        lf = replace(cfg.query, field=field_name, autoencoder=space_name, calibration=None).setup(run)
        try:
            answers, _, q_codes = answer_queries(lf, queries)
            amb = auroc(np.asarray([a.score for a in answers]), np.asarray([q.ambiguous for q in queries]))
        except SaafError:  # a space trained without labels has no calibrated ambiguity decision
            answers, amb = None, None
            feats = np.asarray(lf.encoder.encode_texts([q.text for q in queries]), np.float32)
            q_codes = np.asarray(lf.space.encode(feats), np.float32)
        r_codes = retrieval_codes(answers, q_codes, specific)
        iou, closed, _ = score_views(
            scene,
            views,
            queries,
            specific,
            lambda v, lf=lf, c=r_codes: saaf_view(lf, c, v),
            cfg.min_visible,
        )
        rows.append(
            {
                "best_frame": best_frame,
                "labels": labels,
                "autoencoder": space_name,
                "field": field_name,
                "miou": view_mean(iou, views),
                "miou_closed": view_mean(closed, views),
                "auroc": amb,
            }
        )
    return rows
