"""Tracking quality against ground-truth instance maps (reporting only: the tracker never reads them).

Per ground-truth instance, over all tracked frames: its *majority track* (the track holding most of its
pixels), the fraction of its pixels given to that track, the pooled mask IoU with it
(sum of intersections / sum of unions over frames) and its id switches (frames where the instance's
majority track differs from the overall one). Each track has its own majority instance; a track is
*spurious* when that is nothing (the scene's background id: it matches no instance), and a *duplicate*
when its instance's majority track is another one (an object split over two tracks, or a room's walls,
which the ground truth gives one id, tracked plane by plane). Tracks the tracker marked as background
(``Track.kind``) are counted apart: ``background_tracks``, and ``background_tracks_on_objects`` for those
whose majority instance is an object (a wrong mark: that object would lose its track); they are neither
spurious nor duplicates. ``object_tracks_on_background`` counts object tracks lying mostly on the
background (the background id or a background instance), the tracks a labeller could misname.
``eligible`` instances cover >= 150 px at 320x240 (the smallest object size the tracker must keep) in >= 3
tracked frames; the issue's check asks each eligible object to have exactly one track (exactly one track
whose own majority instance it is).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from saaf.scene.scene import Scene

# 150 px at 320x240: objects this large in a view must get a track of their own (issue 11).
MIN_OBJECT_FRAC = 150 / (320 * 240)


def track_metrics(
    tracks, scene: Scene, min_frac: float = MIN_OBJECT_FRAC, min_views: int = 3
) -> dict[str, Any]:
    """Metrics of a TrackSet against ``scene``'s instance maps; {"instances": [...], "summary": {...}}."""
    frames = tracks.frames
    kinds = {inst.id: inst.kind for inst in scene.instances}
    labels = {inst.id: inst.label for inst in scene.instances}
    bg = scene.background_id
    # joint[(gt, track)] = pixels over all frames; per-frame majority for id switches.
    joint: dict[tuple[int, int], int] = {}
    gt_area: dict[int, int] = {}
    tr_area: dict[int, int] = {}
    visible_views: dict[int, int] = {}
    per_frame: list[dict[int, dict[int, int]]] = []
    for f in frames:
        gt = scene.load_instance(f)
        tr = tracks.id_map(f)
        hw = gt.size
        pair = gt.astype(np.int64) * (1 << 20) + tr
        keys, counts = np.unique(pair, return_counts=True)
        frame_joint: dict[int, dict[int, int]] = {}
        for key, c in zip(keys, counts, strict=True):
            g, t = int(key >> 20), int(key & ((1 << 20) - 1))
            joint[(g, t)] = joint.get((g, t), 0) + int(c)
            gt_area[g] = gt_area.get(g, 0) + int(c)
            tr_area[t] = tr_area.get(t, 0) + int(c)
            frame_joint.setdefault(g, {})[t] = int(c)
        for g, d in frame_joint.items():
            if sum(d.values()) >= min_frac * hw:
                visible_views[g] = visible_views.get(g, 0) + 1
        per_frame.append(frame_joint)

    # Each track's own majority instance (background id included: a track on nothing is spurious).
    track_major: dict[int, int] = {}
    for t in tracks.ids:
        cands = {g: n for (g, tt), n in joint.items() if tt == t}
        track_major[t] = max(cands, key=lambda g: (cands[g], -g)) if cands else bg

    rows = []
    matched_tracks: set[int] = set()
    for g in sorted(gt_area):
        if g == bg:
            continue
        cands = {t: n for (gg, t), n in joint.items() if gg == g and t > 0}
        major = max(cands, key=lambda t: (cands[t], -t)) if cands else 0
        inter = joint.get((g, major), 0) if major else 0
        union = gt_area[g] + (tr_area.get(major, 0) if major else 0) - inter
        switches = 0
        for fj in per_frame:
            d = {t: n for t, n in fj.get(g, {}).items() if t > 0}
            if d and max(d, key=lambda t: (d[t], -t)) != major:
                switches += 1
        if major:
            matched_tracks.add(major)
        rows.append(
            {
                "gt_id": g,
                "label": labels.get(g, str(g)),
                "kind": kinds.get(g, "object"),
                "eligible": visible_views.get(g, 0) >= min_views,
                "majority_track": major,
                "fraction": inter / gt_area[g],
                "iou": inter / union if union else 0.0,
                "tracks": sum(1 for t, mg in track_major.items() if mg == g),
                "id_switches": switches,
            }
        )
    track_kind = {t.id: getattr(t, "kind", "object") for t in tracks.tracks}
    marked = [t for t in tracks.ids if track_kind[t] == "background"]
    on_nothing = {t for t in tracks.ids if track_major[t] == bg or track_major[t] not in gt_area}
    spurious = [t for t in tracks.ids if t in on_nothing and t not in marked]
    duplicates = [
        t for t in tracks.ids if t not in matched_tracks and t not in on_nothing and t not in marked
    ]
    on_background = [
        t
        for t in tracks.ids
        if track_kind[t] == "object" and (t in on_nothing or kinds.get(track_major[t]) == "background")
    ]
    summary: dict[str, Any] = {
        "tracks": len(tracks.ids),
        "spurious_tracks": len(spurious),
        "background_tracks": len(marked),
        "background_tracks_on_objects": sum(
            1 for t in marked if t not in on_nothing and kinds.get(track_major[t], "object") == "object"
        ),
        "object_tracks_on_background": len(on_background),
        "duplicate_tracks": {
            kind: sum(1 for t in duplicates if kinds.get(track_major[t], "object") == kind)
            for kind in ("object", "background")
        },
    }
    for kind in ("object", "background"):
        sel = [r for r in rows if r["kind"] == kind and r["eligible"]]
        summary[kind] = {
            "eligible": len(sel),
            "exactly_one_track": sum(1 for r in sel if r["tracks"] == 1 and r["majority_track"]),
            "mean_iou": float(np.mean([r["iou"] for r in sel])) if sel else None,
            "mean_fraction": float(np.mean([r["fraction"] for r in sel])) if sel else None,
            "id_switches": int(sum(r["id_switches"] for r in sel)),
        }
    return {
        "instances": rows,
        "spurious": spurious,
        "duplicates": duplicates,
        "background": marked,
        "summary": summary,
    }


def format_table(metrics: dict[str, Any]) -> str:
    """A plain-text table of per-instance metrics and the summary."""
    lines = [
        f"{'gt':>4} {'label':<22} {'kind':<10} {'elig':<4} {'track':>5} {'frac':>5} {'iou':>5} "
        f"{'#tr':>3} {'sw':>3}"
    ]
    for r in metrics["instances"]:
        lines.append(
            f"{r['gt_id']:>4} {r['label'][:22]:<22} {r['kind']:<10} {'yes' if r['eligible'] else 'no':<4} "
            f"{r['majority_track']:>5} {r['fraction']:>5.2f} {r['iou']:>5.2f} {r['tracks']:>3} "
            f"{r['id_switches']:>3}"
        )
    s = metrics["summary"]
    for kind in ("object", "background"):
        k = s[kind]
        if k["eligible"]:
            lines.append(
                f"{kind}s: {k['exactly_one_track']}/{k['eligible']} eligible with exactly one track, "
                f"mean IoU {k['mean_iou']:.3f}, mean fraction {k['mean_fraction']:.3f}, "
                f"id switches {k['id_switches']}"
            )
    dup = s["duplicate_tracks"]
    lines.append(
        f"tracks: {s['tracks']}, spurious (match no instance): {s['spurious_tracks']}, duplicates: "
        f"{dup['object']} on objects, {dup['background']} on background"
    )
    if "background_tracks" in s:  # metrics written before tracks had kinds lack these
        lines.append(
            f"marked background: {s['background_tracks']} ({s['background_tracks_on_objects']} on objects); "
            f"object tracks on background: {s['object_tracks_on_background']}"
        )
    return "\n".join(lines)
