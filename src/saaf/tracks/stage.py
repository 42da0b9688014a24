"""The ``tracks`` stage: ``RUN/tracks/`` (masks.npz, tracks.json) from the tracking loop, the surface finder
and the backend its config selects."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from saaf.errors import SaafError
from saaf.pipeline import Run, Stage, StageResult, stage_summary
from saaf.scene.scene import Scene
from saaf.tracks.base import ScaledFrames, upsample_ids
from saaf.tracks.config import TRACKERS, TracksConfig, build_backends, track_factor
from saaf.tracks.geometry import camera_order
from saaf.tracks.loop import merge_and_filter, track_frames
from saaf.tracks.surfaces import mark_background, reclaim_hidden
from saaf.tracks.trackset import TrackSet, track_areas


def depth_source(run: Run | None, scene: Scene):
    """Depth for every frame: the scene's depth maps, else rendered from the fitted splat."""
    if scene.has_depth:
        return scene.load_depth
    splat_dir = run.stage_dir("splat") if run is not None else None
    if splat_dir is None or run.manifest("splat") is None:
        raise SaafError(scene.root, "scene has no depth maps: run saaf splat first (its depth is used)")
    from saaf.splat import Gaussians

    gaussians = Gaussians.load(splat_dir)

    def render_depth(i: int) -> np.ndarray:
        import torch

        with torch.no_grad():
            out = gaussians.render(scene.frames[i].camera)
        depth = out["depth"].detach().cpu().numpy().astype(np.float32)
        alpha = out["alpha"].detach().cpu().numpy().astype(np.float32)
        # Pixels the splat barely covers have no reliable depth.
        return np.where(alpha > 0.5, depth, 0.0).astype(np.float32)

    return render_depth


def track_scene(
    scene: Scene, cfg: TracksConfig, run: Run | None = None, progress: bool = True
) -> tuple[TrackSet, dict[str, Any]]:
    """Track the train views of ``scene``; returns the TrackSet (metrics added when ground truth
    exists) and a summary."""
    train, _ = scene.split()
    if not train:
        raise SaafError(scene.root, "the scene has no train views to track")
    depth_fn = depth_source(run, scene) if TRACKERS[cfg.backend].needs_depth or scene.has_depth else None
    # The loop, the merge and the surface rules work at the tracker's size (TracksConfig.max_pixels);
    # the maps come back to the images' size at the end.
    full = scene.frames[train[0]].camera
    k = track_factor(cfg, full.width, full.height)
    frames = ScaledFrames(scene, k, depth_fn)
    segmenter, propagator = build_backends(cfg, frames, run.work_dir("tracks") if run is not None else None)
    t0 = time.perf_counter()
    order = camera_order(frames, train)
    raw, summary = track_frames(order, frames, segmenter, propagator, cfg, progress)
    has_depth = depth_fn is not None
    maps, post = merge_and_filter(raw, frames if has_depth else None, order, cfg)
    summary.update(post)
    kinds: dict[int, str] = {}
    if has_depth and maps:
        maps, kinds, bg = mark_background(maps, frames, order, cfg)
        summary.update(bg)
        if cfg.reclaim:
            maps, reclaimed = reclaim_hidden(maps, frames, kinds, cfg)
            summary.update(reclaimed)
        summary["tracks"] = len(track_areas(maps))
    summary["seconds"] = round(time.perf_counter() - t0, 3)
    summary["scale"] = 1.0 / k
    if k > 1:
        cams = {f: scene.frames[f].camera for f in maps}
        maps = {f: upsample_ids(m, k, cams[f].height, cams[f].width) for f, m in maps.items()}
    ts = TrackSet.from_maps(maps, cfg.backend, cfg.top_k, kinds)
    if scene.has_instances:
        from saaf.tracks.metrics import track_metrics

        ts.metrics = track_metrics(ts, scene)
    return ts, summary


def run_tracks(
    run: Run,
    cfg: TracksConfig | None = None,
    scene: Scene | None = None,
    force: bool = False,
    progress: bool = True,
) -> StageResult:
    """The ``tracks`` stage: writes ``RUN/tracks/masks.npz`` and ``tracks.json`` (docs/ARTIFACTS.md); it
    reads the splat (for depth) only when the backend needs depth and the scene has none."""
    cfg = cfg or TracksConfig()
    scene = scene if scene is not None else run.scene()
    backend = TRACKERS[cfg.backend]
    upstream = list(STAGE.upstream) if backend.needs_depth and not scene.has_depth else ["scene"]
    if "splat" in upstream and run.manifest("splat") is None:
        raise SaafError(scene.root, "scene has no depth maps: run saaf splat first (its depth is used)")

    def build(out_dir: Path, work_dir: Path) -> dict[str, Any]:
        ts, summary = track_scene(scene, cfg, run, progress)
        ts.save(out_dir)
        if ts.metrics is not None:
            summary["metrics"] = ts.metrics["summary"]
        return summary

    return run.run_stage("tracks", TRACKERS.digest_config(cfg), upstream, build, force=force)


def report(res: StageResult) -> str:
    from saaf.tracks.metrics import format_table

    ts = TrackSet.load(res.dir)
    line = (
        f"tracks: {len(ts.tracks)} tracks over {len(ts.frames)} frames, {len(ts.background_ids)} of them "
        f"background surfaces ({ts.backend}; {stage_summary(res)})"
    )
    return line if ts.metrics is None else f"{line}\n{format_table(ts.metrics)}"


STAGE = Stage(
    name="tracks",
    config=TracksConfig,
    runner=run_tracks,
    upstream=("scene", "splat"),
    summary="Track instances over the train views with stable ids (masks.npz, tracks.json).",
    report=report,
    registry="saaf.tracks.config:TRACKERS",
)
