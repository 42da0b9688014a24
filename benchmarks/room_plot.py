"""The room figures against object count (10 / 30 / 60), per code dimension and image size: a table and a PNG.

Run: .venv/bin/python benchmarks/room_plot.py [--out benchmarks/results/room_scaling.png]

Reads the room_bench results (benchmarks/room_bench.py) named in SOURCES and prints one markdown row per
(object count, image size, code dimension): SaaF mIoU, AUROC, clarification recall, centroid error, box
IoU, fit seconds (a sweep point's: its own autoencoder, calibration and field, plus the reused stages'
seconds of the fit it copies) and peak memory, with the views, the commit the fit ran and the load (1 min
average at the fit's start, or at the sweep point's end) beside them. The
plot draws each quality figure against the object count, one line per (image size, code dimension);
the issue's checks (mIoU >= 0.70, AUROC >= 0.90) are drawn as dotted lines. Rooms were fitted on
different days with different code (the commit column), so a step between two counts is the room's
size and the code's change together where the commits differ; a refit of a room on later code (LATER)
is drawn as a star beside its series.
"""

from __future__ import annotations

import argparse
import re
import subprocess
from pathlib import Path

from saaf.io import read_json

ROOT = Path(__file__).resolve().parent
RESULTS = ROOT / "results"
# Result files, in the order a count found in several is listed.
SOURCES = (
    "room_bench_fast.json",
    "room_bench_fast_640.json",
    "room_bench_60.json",
    "room_bench_60_head.json",
    "room_bench_30_s0.json",
    "room_bench_30_s1.json",
)
# Files of a refit on later code: drawn as stars beside the series, not joined to it.
LATER = ("room_bench_60_head.json", "room_bench_30_s0.json", "room_bench_30_s1.json")
FIGURES = (
    ("saaf_miou", "SaaF mIoU", 0.70),
    ("auroc", "ambiguity AUROC", 0.90),
    ("clarification_recall", "clarification recall", None),
    ("centroid_error_cm", "centroid error (cm)", None),
    ("box_iou", "box IoU", None),
)


def _size(doc: dict, room: dict) -> str:
    """The room's image size: recorded per room by newer runs, else named in the file's scene line."""
    if "image_size" in room:
        return "x".join(str(v) for v in room["image_size"])
    m = re.search(r"(\d+)x(\d+)", doc.get("scene", ""))
    return m.group(0) if m else "?"


def _views(doc: dict, room: dict) -> int | None:
    if "views" in room:
        return int(room["views"])
    m = re.search(r"--views (\d+)", doc.get("scene", ""))
    return int(m.group(1)) if m else None


def _seed(doc: dict) -> int | None:
    m = re.search(r"--seed (\d+)", doc.get("scene", ""))
    return int(m.group(1)) if m else None


def _committed_in(path: Path) -> str:
    """The commit that last wrote a result file (older files do not record the commit their fit ran)."""
    out = subprocess.run(
        ["git", "log", "-1", "--format=%h %ad", "--date=short", "--", path.name],
        cwd=path.parent,
        capture_output=True,
        text=True,
    ).stdout.strip()
    return f"results of {out}" if out else "uncommitted"


def rows(sources: tuple[str, ...] = SOURCES) -> list[dict]:
    """One row per (file, object count, code dimension) found in ``sources``."""
    out = []
    for name in sources:
        path = RESULTS / name
        if not path.is_file():
            continue
        doc = read_json(path)
        for count, room in doc.get("rooms", {}).items():
            base = {
                "objects": int(count),
                "size": _size(doc, room),
                "views": _views(doc, room),
                "seed": _seed(doc),
                "commit": room.get("commit") or _committed_in(path),
                "file": name,
                "date": doc.get("date"),
            }
            points = dict(room.get("sweep", {}))
            if "fit" in room:
                points.setdefault(str(room["fit"].get("code_dim", 8)), room["fit"])
            for d, res in sorted(points.items(), key=lambda kv: int(kv[0])):
                if "saaf_miou" not in res:
                    continue
                stages = res.get("stages", {})
                fit_s = sum(v["seconds"] for k, v in stages.items() if k != "eval")
                load = res.get("load", room.get("load"))
                out.append(
                    {
                        **base,
                        "d": int(d),
                        **{k: res.get(k) for k, _, _ in FIGURES},
                        "fit_s": round(fit_s, 1) if stages else None,
                        "peak_gib": None if res.get("peak_mib") is None else round(res["peak_mib"] / 1024, 2),
                        "load1": None if not load else round(float(load[0]), 1),
                    }
                )
    return out


def _fmt(v: object, digits: int = 3) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def table(data: list[dict]) -> str:
    """The rows as a markdown table."""
    head = [
        "objects", "seed", "size", "views", "d", "mIoU", "AUROC", "clar. recall", "centroid cm", "box IoU",
        "fit s", "peak GiB", "load", "code",
    ]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in sorted(data, key=lambda r: (r["objects"], r["size"], r["d"], r["seed"] or 0)):
        cells = [
            r["objects"], _fmt(r["seed"]), r["size"], r["views"], r["d"], _fmt(r["saaf_miou"]),
            _fmt(r["auroc"]), _fmt(r["clarification_recall"]), _fmt(r["centroid_error_cm"], 1),
            _fmt(r["box_iou"]), _fmt(r["fit_s"], 0), _fmt(r["peak_gib"], 2), _fmt(r["load1"], 1), r["commit"],
        ]  # fmt: skip
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    return "\n".join(lines)


def plot(data: list[dict], out: Path) -> None:
    """Each figure against object count, one line per (image size, code dimension)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(13, 7.5))
    series: dict[tuple[str, int, str], list[dict]] = {}
    for r in data:
        later = r["commit"] if r["file"] in LATER else ""
        series.setdefault((r["size"], r["d"], later), []).append(r)
    colours = {3: "tab:red", 8: "tab:blue", 16: "tab:green", 32: "tab:purple"}
    counts = sorted({r["objects"] for r in data})
    panels = [*FIGURES, ("peak_gib", "peak memory (GiB)", None)]
    for ax, (key, title, check) in zip(axes.flat, panels, strict=True):
        for (size, d, later), rs in sorted(series.items()):
            rs = sorted((r for r in rs if r.get(key) is not None), key=lambda r: r["objects"])
            if not rs:
                continue
            style = "*" if later else "-o" if size == "640x480" else "--s"
            ax.plot(
                [r["objects"] for r in rs],
                [r[key] for r in rs],
                style,
                color=colours.get(d, "grey"),
                label=f"{size}, d={d}" + (f", code of {later}" if later else ""),
                markersize=11 if later else 6,
                alpha=0.9,
            )
        if check is not None:
            ax.axhline(check, color="black", linestyle=":", linewidth=1)
        ax.set_title(title)
        ax.set_xlabel("objects in the room")
        ax.set_xticks(counts)
        ax.grid(alpha=0.3)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=5, fontsize=8)
    fig.suptitle(
        "saaf room layout, fast preset, 1 thread, seed 0 and a second seed's star at 30 "
        "(offline preset: SIMULATED image encoder)"
    )
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=RESULTS / "room_scaling.png")
    args = ap.parse_args()
    data = rows()
    print(table(data))
    plot(data, args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
