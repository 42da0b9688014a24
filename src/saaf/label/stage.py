"""The labels stage: every track gets text labels; texts given to several tracks are recorded as shared."""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from saaf.errors import SaafError
from saaf.io import write_json
from saaf.label.base import Label, Labeller, TrackViews
from saaf.pipeline import Run, StageResult, check_range, option_name

log = logging.getLogger(__name__)

BACKENDS = ("offline", "vlm")


@dataclass
class LabelConfig:
    """Config of ``saaf label``.

    backend:     "vlm" (OpenAI-compatible chat endpoint with images) or "offline" (ground-truth simulator).
    max_labels:  labels per instance at most (offline backend).
    base_url:    VLM endpoint; None reads $OPENAI_BASE_URL (the API key only ever comes from the
                 environment, $OPENAI_API_KEY, so that it is never written into run.json).
    model:       VLM model; None reads $SAAF_VLM_MODEL, else gpt-4o.
    num_frames:  views in the VLM collage, drawn at random among the ``pool`` largest-area views.
    pool:        see num_frames.
    timeout:     seconds per VLM request.
    retries:     VLM retries per instance, with exponential backoff.
    json_mode:   request JSON mode from the VLM endpoint.
    seed:        seed of the collage's frame choice.
    min_area:    frames where the track has fewer pixels are not shown to the labeller.
    test_every:  every ``test_every``-th view is held out; labellers see only train views.
    """

    backend: str = "vlm"
    max_labels: int = 100
    base_url: str | None = None
    model: str | None = None
    num_frames: int = 4
    pool: int = 8
    timeout: float = 120.0
    retries: int = 3
    json_mode: bool = True
    seed: int = 0
    min_area: int = 20
    test_every: int = 8

    def __post_init__(self) -> None:
        # Checked before the stage touches the run (--max-labels -1 once wrote a stage with no labels).
        for name, lo, hi in (
            ("max_labels", 1, None), ("num_frames", 1, None), ("pool", 1, None), ("retries", 0, None),
            ("seed", 0, None), ("min_area", 0, None), ("test_every", None, None),
        ):  # fmt: skip
            check_range(option_name(name), getattr(self, name), lo, hi, integer=True)
        check_range("--timeout", self.timeout, above=0)


def get_labeller(name: str, **options) -> Labeller:
    """Build a labeller by name: ``offline`` (``OfflineLabeller``) or ``vlm`` (``VlmLabeller``)."""
    if name == "offline":
        from saaf.label.offline import OfflineLabeller

        return OfflineLabeller(**options)
    if name == "vlm":
        from saaf.label.vlm import VlmLabeller

        return VlmLabeller(**options)
    raise SaafError("--backend", f"unknown labeller '{name}'; choose one of {', '.join(BACKENDS)}")


def labeller_from_config(cfg: LabelConfig) -> Labeller:
    if cfg.backend == "offline":
        return get_labeller("offline", max_labels=cfg.max_labels)
    if cfg.backend == "vlm":
        return get_labeller(
            "vlm",
            base_url=cfg.base_url,
            model=cfg.model,
            num_frames=cfg.num_frames,
            pool=cfg.pool,
            timeout=cfg.timeout,
            retries=cfg.retries,
            json_mode=cfg.json_mode,
            seed=cfg.seed,
        )
    return get_labeller(cfg.backend)


def track_views(scene, tracks, train: set[int], min_area: int = 20) -> list[TrackViews]:
    """One TrackViews per track that has a mask of at least ``min_area`` pixels in a train frame."""
    image_cache: dict[int, np.ndarray] = {}

    def image(f: int) -> np.ndarray:
        if f not in image_cache:
            image_cache.clear()  # labellers walk frame by frame; one frame in memory is enough
            image_cache[f] = (np.clip(scene.load_image(f), 0, 1) * 255 + 0.5).astype(np.uint8)
        return image_cache[f]

    out = []
    for t in tracks.tracks:
        in_train = {int(f): int(a) for f, a in t.areas.items() if int(f) in train}
        areas = {f: a for f, a in in_train.items() if a >= min_area}
        if in_train and not areas:  # a track of slivers only is still labelled, from its largest one
            f = max(in_train, key=lambda k: (in_train[k], -k))
            areas = {f: in_train[f]}
        if areas:
            out.append(
                TrackViews(
                    track_id=int(t.id),
                    areas=areas,
                    mask=lambda f, tid=int(t.id): tracks.mask(tid, f),
                    image=image,
                    scene=scene,
                )
            )
    return out


def label_tracks(views: list[TrackViews], labeller: Labeller) -> dict:
    """labels.json content for ``views`` (see docs/ARTIFACTS.md)."""
    tag = " (simulated from ground truth)" if labeller.simulated else ""
    instances = []
    owners: dict[str, list[int]] = {}
    for v in tqdm(views, desc=f"labels [{labeller.name}]{tag}", unit="track"):
        labels: list[Label] = labeller.label(v)
        instances.append({"track_id": v.track_id, "labels": [lab.to_json() for lab in labels]})
        for lab in labels:
            ids = owners.setdefault(lab.text, [])
            if v.track_id not in ids:
                ids.append(v.track_id)
    shared = {text: ids for text, ids in owners.items() if len(ids) > 1}
    return {
        "backend": labeller.name,
        "simulated": labeller.simulated,
        "instances": instances,
        "shared": shared,
    }


def run_label(run: Run, cfg: LabelConfig, force: bool = False) -> StageResult:
    """Stage ``labels``: writes RUN/labels/labels.json."""
    if cfg.backend not in BACKENDS:
        raise SaafError("--backend", f"unknown labeller '{cfg.backend}'; choose one of {', '.join(BACKENDS)}")

    def build(out: Path, work: Path) -> dict:
        scene = run.load_scene()
        if cfg.backend == "offline" and not (scene.instances and scene.has_instances):
            raise SaafError(scene.root, "the offline labeller needs ground truth (scene.json and instance/)")
        from saaf.track import TrackSet

        tracks = TrackSet.load(run.require("tracks"))
        labeller = labeller_from_config(cfg)
        if labeller.simulated:
            log.warning("labels: the offline labeller is simulated (it reads ground-truth names)")
        data = label_tracks(
            track_views(scene, tracks, set(scene.split(cfg.test_every)[0]), cfg.min_area), labeller
        )
        write_json(out / "labels.json", data)
        n = [len(i["labels"]) for i in data["instances"]]
        return {
            "backend": data["backend"],
            "simulated": data["simulated"],
            "instances": len(n),
            "labels_per_instance": float(np.mean(n)) if n else 0.0,
            "shared": len(data["shared"]),
        }

    return run.run_stage("labels", dataclasses.asdict(cfg), ["scene", "tracks"], build, force=force)
