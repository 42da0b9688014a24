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
        "track_major": track_major,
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


def surface_metrics(
    tracks, scene: Scene, min_frac: float = 0.01, max_planes: int = 8, stride: int = 4
) -> dict[str, Any]:
    """Background surfaces -> tracks (reporting only; reads the ground truth and depth).

    The ground truth names the background by instance (table, floor, "wall" for all four walls) or not
    at all (id 0); the tracker should give one track per *surface*: per plane. So each background id's
    pixels (every ``stride``-th, fused over the tracked frames) are split into planes by sequential
    RANSAC (``fit_plane``, 1 % of depth; planes holding at least ``min_frac`` of the sampled pixels), and
    every background pixel belongs to its id's nearest plane. ``min_frac`` is of all sampled pixels of
    all tracked frames (a wall seen in a few views holds ~3 % of them; thin parts such as a table top's
    edge faces stay with the nearest plane): 3 % of that id's own points instead missed a wall on
    background-as-0 scenes, where the table top holds ~70 % of the background. A surface's tracks are
    the tracks whose own majority (objects and surfaces counted) is that surface. Needs depth; {} without.
    """
    from saaf.tracks.offline import fit_plane

    frames = tracks.frames
    bg_ids = sorted({i.id for i in scene.instances if i.kind == "background"} | {scene.background_id})
    labels = {i.id: i.label for i in scene.instances}
    world: dict[int, np.ndarray] = {}
    gts: dict[int, np.ndarray] = {}
    fused: dict[int, list[np.ndarray]] = {}
    sampled = 0
    for f in frames:
        d = scene.load_depth(f)
        if d is None:
            return {}
        gts[f] = scene.load_instance(f).astype(np.int64)
        world[f] = scene.frames[f].camera.unproject(d)
        valid = d > 0
        sampled += valid[::stride, ::stride].sum()
        for b in bg_ids:
            sel = (gts[f] == b) & valid
            keep = np.zeros_like(sel)
            keep[::stride, ::stride] = sel[::stride, ::stride]
            if keep.any():
                fused.setdefault(b, []).append(np.concatenate([world[f][keep], d[keep][:, None]], 1))
    planes: dict[int, list[tuple[np.ndarray, float]]] = {}
    min_pts = max(min_frac * sampled, 50)
    for b, chunks in fused.items():
        p = np.concatenate(chunks)
        pts, tol = p[:, :3], 0.01 * p[:, 3]
        left = np.ones(len(pts), bool)
        found = []
        while len(found) < max_planes and left.sum() >= min_pts:
            n, d, _, _ = fit_plane(pts[left], tol[left])
            on = left & (np.abs(pts @ n + d) < tol)
            if on.sum() < min_pts:
                break
            found.append((n, d))
            left &= ~on
        if found:
            planes[b] = found
    # Surface code per pixel: object id * 16, or background id * 16 + 1 + plane index.
    joint: dict[tuple[int, int], int] = {}
    for f in frames:
        code = gts[f] * 16
        for b, ps in planes.items():
            m = gts[f] == b
            dist = np.stack([np.abs(world[f][m] @ n + d) for n, d in ps], 1)
            code[m] = b * 16 + 1 + np.argmin(dist, 1)
        pair = code * (1 << 20) + tracks.id_map(f)
        keys, counts = np.unique(pair, return_counts=True)
        for key, c in zip(keys, counts, strict=True):
            k = (int(key >> 20), int(key & ((1 << 20) - 1)))
            joint[k] = joint.get(k, 0) + int(c)
    major: dict[int, int] = {}
    for t in tracks.ids:
        cands = {s: n for (s, tt), n in joint.items() if tt == t}
        if cands:
            major[t] = max(cands, key=lambda s: (cands[s], -s))
    kind = {t.id: t.kind for t in tracks.tracks}
    rows = []
    for b, ps in planes.items():
        for k in range(len(ps)):
            s = b * 16 + 1 + k
            area = sum(n for (ss, _), n in joint.items() if ss == s)
            mine = [t for t, m in major.items() if m == s]
            best = max((joint.get((s, t), 0) for t in tracks.ids), default=0)
            rows.append(
                {
                    "surface": f"{labels.get(b, 'background id ' + str(b))} plane {k + 1}",
                    "pixels": area,
                    "tracks": len(mine),
                    "marked_background": sum(1 for t in mine if kind[t] == "background"),
                    "largest_track_share": round(best / area, 4) if area else 0.0,
                }
            )
    return {
        "surfaces": rows,
        "summary": {
            "surfaces": len(rows),
            "with_exactly_one_track": sum(1 for r in rows if r["tracks"] == 1),
            "tracks_on_surfaces": sum(r["tracks"] for r in rows),
        },
    }
