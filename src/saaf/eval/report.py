"""``RUN/eval/report.html``: one self-contained page (figures as base64 PNGs, matplotlib Agg, no scripts)."""

from __future__ import annotations

import base64
import html
import io
import math
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

METHOD_NAMES = {"saaf": "SaaF", "langsplat": "LangSplat-style", "raw": "raw features"}
MASK_COLOURS = {"gt": (40, 200, 60), "saaf": (230, 40, 40), "langsplat": (40, 90, 230), "raw": (230, 160, 20)}
# Edges of an axis-aligned box as pairs of corner indices (corner bits: x, y, z from min to max).
BOX_EDGES = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]

CSS = """
body{font-family:system-ui,sans-serif;margin:24px;max-width:1150px;color:#222}
table{border-collapse:collapse;margin:8px 0 18px}td,th{border:1px solid #bbb;padding:3px 8px;text-align:right}
th{background:#eee}td:first-child,th:first-child{text-align:left}
figure{margin:10px 0}figure img{max-width:100%}figcaption{color:#555;font-size:90%}
.warn{background:#fff3cd;border:1px solid #e0c36a;padding:8px}
"""


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _fmt(v: Any, digits: int = 3) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return "n/a" if math.isnan(v) else f"{v:.{digits}f}"
    if isinstance(v, list | tuple):
        return ", ".join(_fmt(x) for x in v)
    return html.escape(str(v))


def _table(tid: str, header: list[str], rows: list[list[Any]]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{_fmt(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f'<table id="{tid}"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


def _figure(fid: str, png: str, caption: str) -> str:
    return (
        f'<figure id="{fid}"><img alt="{html.escape(caption)}" src="data:image/png;base64,{png}">'
        f"<figcaption>{html.escape(caption)}</figcaption></figure>"
    )


def _overlay(rgb: np.ndarray, mask: np.ndarray, colour: tuple[int, int, int]) -> np.ndarray:
    out = rgb.astype(np.float32).copy()
    out[mask] = 0.45 * out[mask] + 0.55 * np.asarray(colour, np.float32)
    return out.astype(np.uint8)


def ambiguity_figure(metrics: dict[str, Any]) -> str:
    """Bars of SaaF's ambiguity score and of the code norm per query, threshold drawn (as the paper's)."""
    saaf = metrics["methods"]["saaf"]
    rows = saaf["answers"]
    texts = [r["text"] for r in rows]
    colours = ["#d9534f" if r["ambiguous_truth"] else "#4a90d9" for r in rows]
    fig, axes = plt.subplots(2, 1, figsize=(max(6, 0.45 * len(rows) + 2), 6.5), sharex=True)
    amb = saaf["ambiguity"]
    axes[0].bar(range(len(rows)), [r["score"] for r in rows], color=colours)
    axes[0].axhline(amb["threshold"], color="k", ls="--", lw=1, label=f"threshold ({amb['scorer']})")
    axes[0].set_ylabel(f"ambiguity score ({amb['scorer']})")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[1].bar(range(len(rows)), [r["norm"] for r in rows], color=colours)
    axes[1].set_ylabel("‖q‖ (the paper's test)")
    axes[1].set_xticks(range(len(rows)), texts, rotation=60, ha="right", fontsize=8)
    axes[0].set_title("red = ambiguous query, blue = specific (ground truth)")
    return _png(fig)


def masks_figure(view_data: list, text: str, examples: int, methods: list[str]) -> str | None:
    """Rendered views with the ground truth and each method's mask for one specific query."""
    shown = [vd for vd in view_data if text in vd.masks.get("saaf", {})][:examples]
    if not shown:
        return None
    cols = ["gt", *methods]
    fig, axes = plt.subplots(
        len(shown), len(cols), figsize=(2.6 * len(cols), 2.1 * len(shown)), squeeze=False
    )
    for r, vd in enumerate(shown):
        for c, m in enumerate(cols):
            mask = vd.gt_masks[text] if m == "gt" else vd.masks[m][text]
            axes[r, c].imshow(_overlay(vd.rgb, mask, MASK_COLOURS[m]))
            axes[r, c].set_axis_off()
            axes[r, c].set_title(
                f"{'ground truth' if m == 'gt' else METHOD_NAMES[m]} · view {vd.index}", fontsize=8
            )
    return _png(fig)


def _corners(box: np.ndarray) -> np.ndarray:
    box = np.asarray(box, np.float64)
    return np.array([[box[(k >> a) & 1, a] for a in range(3)] for k in range(8)])


def boxes_figure(metrics: dict[str, Any], view_data: list, scene) -> str | None:
    """Retrieved (red) and ground-truth (green) 3D boxes projected into a rendered view, and in 3-D."""
    rows = [r for r in metrics["methods"]["saaf"]["answers"] if "box" in r]
    if not rows or not view_data:
        return None
    vd = view_data[0]
    cam = scene.frames[vd.index].camera
    fig = plt.figure(figsize=(12, 5))
    ax = fig.add_subplot(1, 2, 1)
    ax.imshow(vd.rgb)
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    for r in rows:
        for box, colour in ((r["gt_box"], "#28c83c"), (r["box"], "#e62828")):
            c = _corners(box)
            uv, z = cam.project(c)
            for a, b in BOX_EDGES:
                if z[a] > 0 and z[b] > 0:
                    ax.plot(uv[[a, b], 0], uv[[a, b], 1], color=colour, lw=1)
                ax3.plot(c[[a, b], 0], c[[a, b], 1], c[[a, b], 2], color=colour, lw=1)
        uv, z = cam.project(np.asarray(r["centroid"])[None])
        if z[0] > 0:
            ax.text(uv[0, 0], uv[0, 1], r["text"], color="w", fontsize=7, ha="center")
    ax.set_xlim(0, cam.width)
    ax.set_ylim(cam.height, 0)
    ax.set_axis_off()
    ax.set_title(f"view {vd.index}: retrieved (red) vs ground-truth (green) boxes", fontsize=9)
    ax3.set_title("the same boxes in world coordinates (m)", fontsize=9)
    return _png(fig)


def latency_figure(lat: dict[str, Any]) -> str:
    """Stacked bars of the latency parts per method."""
    methods = [m for m in ("saaf", "langsplat") if m in lat]
    parts = ["text_encoding", "compression", "scoring"]
    fig, ax = plt.subplots(figsize=(6, 2.2 + 0.4 * len(methods)))
    left = np.zeros(len(methods))
    for p in parts:
        vals = np.array([lat[m][p] for m in methods])
        ax.barh([METHOD_NAMES[m] for m in methods], vals, left=left, label=p.replace("_", " "))
        left += vals
    ax.set_xlabel("ms per query (median)")
    ax.legend(fontsize=8)
    return _png(fig)


def models_used(run) -> dict[str, str]:
    """What made the run's tracks, labels and features, as the stages recorded it (issue 17): SAM2 and CLIP
    checkpoints with their hub commit or content hash, the VLM's model, endpoint and prompt version."""
    from saaf.io import read_json
    from saaf.labels.base import read_labels

    def ident(p: dict) -> str:
        ref = p.get("commit") or p.get("sha1") or ""
        return f"{p.get('model')}" + (f" @ {ref[:12]}" if ref else "")

    out: dict[str, str] = {}
    tracks = run.manifest("tracks") or {}
    sam2 = tracks.get("config", {}).get("sam2_checkpoint")
    out["tracks"] = ident(sam2) if sam2 else str(tracks.get("config", {}).get("backend", "")) or ""
    for stage, name, key in (
        ("labels", "labels.json", "labeller"),
        ("features", "features.json", "checkpoint"),
    ):
        path = run.stage_dir(stage) / name
        meta = (read_labels(path) if stage == "labels" else read_json(path)) if path.is_file() else {}
        p = meta.get(key)
        if stage == "labels" and p and p.get("backend") == "vlm":
            out[stage] = f"{p['model']} at {p['base_url']} (prompts {p['prompts']})"
        elif stage == "features" and p:
            out[stage] = ident(p)
        elif meta:
            out[stage] = str(meta.get("backend") or meta.get("encoder") or "") + (
                " (simulated)" if meta.get("simulated") else ""
            )
    return {k: v for k, v in out.items() if v}


def write_report(metrics: dict[str, Any], view_data: list, run) -> str:
    """The report page as one HTML string."""
    scene = run.scene()
    methods = list(metrics["methods"])
    for vd in view_data:
        vd.gt_masks = {q["text"]: np.isin(vd.gt, q["ids"]) for q in metrics["queries"]}
    saaf = metrics["methods"]["saaf"]
    answers = {a["text"]: a for a in saaf["answers"]}

    parts = [
        f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>saaf evaluation</title><style>{CSS}</style>"
        "</head><body>",
        "<h1>saaf evaluation report</h1>",
    ]
    parts.append(
        f"<p>run <code>{html.escape(metrics['run'])}</code> · "
        f"scene <code>{html.escape(metrics['scene'])}</code> · "
        f"views <b>{metrics['views']}</b> ({len(metrics['view_indices'])}) · queries "
        f"<code>{html.escape(metrics['queries_file'])}</code></p>"
    )
    models = models_used(run)
    if models:
        parts.append(
            '<p id="models">models: '
            + " · ".join(f"{k} <code>{html.escape(v)}</code>" for k, v in models.items())
            + "</p>"
        )
    if metrics.get("simulated"):
        parts.append(
            '<p class="warn" id="simulated">The image encoder of this run is <b>SIMULATED</b> '
            "from ground truth "
            "(offline preset): these figures test everything around the models, not recognition.</p>"
        )
    rows = []
    for m in methods:
        d = metrics["methods"][m]
        amb = d.get("ambiguity") or {}
        rows.append(
            [
                METHOD_NAMES[m],
                d["miou"],
                d.get("miou_objects"),
                d["miou_closed"],
                amb.get("auroc"),
                amb.get("accuracy"),
                d.get("clarification_recall"),
                d.get("centroid_error_m"),
                d.get("box_iou"),
            ]
        )
    parts.append('<section id="summary"><h2>Summary</h2>')
    parts.append(
        _table(
            "summary-table",
            [
                "method",
                "mIoU",
                "mIoU objects",
                "mIoU closed-set",
                "ambiguity AUROC",
                "ambiguity accuracy",
                "clarification recall",
                "centroid error (m)",
                "3D box IoU",
            ],
            rows,
        )
    )
    parts.append(
        "<p>mIoU: specific queries, views where the object is visible, mean over queries per view then over "
        "views. Closed-set: each pixel selected by some query goes to the best-scoring query of the scene. "
        "<b>Raw features</b> retrieve by cosine in the encoder's D dimensions between the query and each "
        "track's best-frame image feature; their masks are the instance regions of the SaaF field's "
        "rendering "
        "(each pixel labelled with the instance prototype its rendered code points at most, above τ). Their "
        "ambiguity score is the gap between the best and second-best cosine, thresholded on the training "
        "labels like SaaF's. The LangSplat-style baseline has no ambiguity test.</p></section>"
    )

    q_rows = []
    for q in metrics["queries"]:
        a = answers[q["text"]]
        q_rows.append(
            [
                q["text"],
                q["ids"],
                q["ambiguous"],
                a["flagged"],
                a["score"],
                a["norm"],
                a["candidate_ids"],
                *[metrics["methods"][m]["per_query_iou"].get(q["text"]) for m in methods],
            ]
        )
    parts.append('<section id="queries"><h2>Per query</h2>')
    parts.append(
        _table(
            "query-table",
            [
                "query",
                "true ids",
                "ambiguous",
                "flagged",
                "score",
                "‖q‖",
                "candidates (GT ids)",
                *[f"IoU {METHOD_NAMES[m]}" for m in methods],
            ],
            q_rows,
        )
    )
    parts.append("</section>")

    parts.append('<section id="ambiguity"><h2>Ambiguity per query</h2>')
    parts.append(
        _figure(
            "fig-ambiguity",
            ambiguity_figure(metrics),
            "SaaF's ambiguity score (top, threshold dashed) and code norm ‖q‖ (bottom) per query",
        )
    )
    parts.append("</section>")

    parts.append('<section id="masks"><h2>Example masks</h2>')
    for j, text in enumerate(metrics["specific"]):
        png = masks_figure(view_data, text, 2, methods)
        if png is not None:
            parts.append(
                _figure(
                    f"fig-masks-{j}",
                    png,
                    f"“{text}”: ground truth (green), SaaF (red), "
                    "LangSplat-style (blue), raw features (orange) over rendered views",
                )
            )
    parts.append("</section>")

    parts.append('<section id="boxes"><h2>3D boxes</h2>')
    box_rows = [
        [a["text"], a.get("centroid_error_m"), a.get("box_iou")] for a in saaf["answers"] if "box_iou" in a
    ]
    parts.append(_table("box-table", ["query", "centroid error (m)", "3D box IoU"], box_rows))
    png = boxes_figure(metrics, view_data, scene)
    if png is not None:
        parts.append(_figure("fig-boxes", png, "retrieved vs ground-truth boxes (aabb_world)"))
    parts.append("</section>")

    lat = metrics["latency_ms"]
    parts.append('<section id="latency"><h2>Query latency</h2>')
    lrows = [
        [
            METHOD_NAMES[m],
            lat[m]["text_encoding"],
            lat[m]["compression"],
            lat[m]["scoring"],
            lat[m]["total"],
            lat[m]["render"],
        ]
        for m in ("saaf", "langsplat")
        if m in lat
    ]
    parts.append(
        _table(
            "latency-table",
            [
                "method",
                "text encoding (ms)",
                "compression / decoding (ms)",
                "scoring (ms)",
                "total (ms)",
                "feature render (ms, apart)",
            ],
            lrows,
        )
    )
    if "ratio_langsplat_over_saaf" in lat:
        parts.append(
            f"<p>LangSplat-style / SaaF latency: <b>{lat['ratio_langsplat_over_saaf']:.2f}×</b> "
            f"(without text encoding {lat['ratio_without_text']:.2f}×), view {lat['view']}.</p>"
        )
    parts.append(
        "<p>Text encoding is the run's own text encoder, which caches the embeddings of texts it has seen "
        "(a repeated query is a cache lookup); the comparison that matters is compression / decoding plus "
        "scoring. All parts run on the CPU in one process.</p>"
    )
    parts.append(_figure("fig-latency", latency_figure(lat), "median latency per query, split into parts"))
    parts.append("</section>")

    if metrics.get("ablation"):
        parts.append('<section id="ablation"><h2>Ablation (the paper\'s table)</h2>')
        arows = [
            [r["best_frame"], r["labels"], r["miou"], r["miou_closed"], r.get("auroc")]
            for r in metrics["ablation"]
        ]
        parts.append(
            _table(
                "ablation-table",
                ["best frame", "text labels", "mIoU", "mIoU closed-set", "ambiguity AUROC"],
                arows,
            )
        )
        parts.append("</section>")
    parts.append("</body></html>")
    return "\n".join(parts)
