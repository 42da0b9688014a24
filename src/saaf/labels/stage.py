"""The labels stage: every track gets text labels; texts given to several tracks are recorded as shared."""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage
from tqdm import tqdm

from saaf.io import read_json, write_json
from saaf.labels.base import Label, Labeller, TrackViews, label_owners
from saaf.labels.vlm import VlmConfig
from saaf.pipeline import Run, Stage, StageResult, check_range, option_name, stage_line
from saaf.registry import Backend, Registry
from saaf.scene.scene import Scene
from saaf.tracks import TrackSet

log = logging.getLogger(__name__)


@dataclass
class LabelsConfig:
    """Config of ``saaf labels``.

    Attributes:
        backend: "vlm" (OpenAI-compatible chat endpoint with images) or "offline" (ground-truth simulator).
        max_labels: labels per instance at most (offline backend).
        seed: seed of the VLM collage's frame choice (and of the offline labeller's mislabelling).
        min_area: frames where the track has fewer pixels are not shown to the labeller.
        mislabel: offline backend: share of tracks that also get another object's specific labels (a
            labeller that errs on purpose, to measure robustness; 0 = never).
        mislabel_target: "background" (only background tracks are mislabelled) or "any".
        contents: offline backend: a container named after what it holds ("wine bottle") is also labelled
            with its contents ("a bottle of wine") and their WordNet classes ("alcoholic beverage"); off =
            the labels before this rule.
        merge_parts: object tracks the labeller names alike (a specific label in common) whose masks
            touch in most train frames where both are seen are one object the tracker cut in two: the
            smaller ones are written ``part_of`` the largest (``merge_parts``); False keeps every track
            its own instance (the behaviour before; ``--no-merge-parts``).
        part_touch: share of the frames showing both tracks in which their masks must touch for
            ``merge_parts`` (0.5: most frames).
        vlm: the VLM backend: endpoint, model, API key variable, collage and retry settings.
    """

    backend: str = "vlm"
    max_labels: int = 100
    seed: int = 0
    min_area: int = 20
    mislabel: float = 0.0
    mislabel_target: str = "background"
    contents: bool = True
    merge_parts: bool = True
    part_touch: float = 0.5
    vlm: VlmConfig = dataclasses.field(default_factory=VlmConfig)

    def __post_init__(self) -> None:
        # Checked before the stage touches the run (--max-labels -1 once wrote a stage with no labels).
        for name, lo, hi in (
            ("max_labels", 1, None), ("seed", 0, None), ("min_area", 0, None),
        ):  # fmt: skip
            check_range(option_name(name), getattr(self, name), lo, hi, integer=True)
        check_range("--mislabel", self.mislabel, 0, 1)
        check_range("--part-touch", self.part_touch, 0, 1)


# The labellers ``--backend`` chooses from: a new one is its own module plus one line here.
LABELLERS: Registry[Backend] = Registry("labeller", "--backend")
LABELLERS.register(
    "offline",
    Backend(
        "saaf.labels.offline:OfflineLabeller",
        lambda cfg: {
            "max_labels": cfg.max_labels,
            "mislabel": cfg.mislabel,
            "mislabel_target": cfg.mislabel_target,
            "mislabel_seed": cfg.seed,
            "contents": cfg.contents,
        },
        needs_ground_truth=True,
    ),
)
LABELLERS.register(
    "vlm",
    Backend(
        "saaf.labels.vlm:VlmLabeller",
        lambda cfg: {"cfg": cfg.vlm, "seed": cfg.seed},
        # the environment picks endpoint and model when the config does not
        digest=lambda cfg: {"vlm_resolved": cfg.vlm.provenance()},
        check="saaf.labels.vlm:check_vlm",
        settings=("vlm",),
    ),
)


def get_labeller(name: str, **options: Any) -> Labeller:
    """Build a registered labeller by name: ``offline`` (``OfflineLabeller``) or ``vlm`` (``VlmLabeller``)."""
    return LABELLERS[name].build(**options)


def labeller_from_config(cfg: LabelsConfig, scene: Scene | None = None) -> Labeller:
    """The labeller a LabelsConfig names; ``scene``, when given, is checked for the ground truth that a
    simulated labeller reads."""
    entry = LABELLERS[cfg.backend]
    if scene is not None:
        entry.check_scene(scene, f"{cfg.backend} labeller")
    return get_labeller(cfg.backend, **entry.options(cfg))


def track_views(scene, tracks, train: set[int], min_area: int = 20) -> list[TrackViews]:
    """One TrackViews per track that has a mask of at least ``min_area`` pixels in a train frame."""
    image_cache: dict[int, np.ndarray] = {}

    def image(f: int) -> np.ndarray:
        if f not in image_cache:
            image_cache.clear()  # labellers walk frame by frame; one frame in memory is enough
            image_cache[f] = scene.load_image_u8(f)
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
                    kind=str(getattr(t, "kind", "object")),  # tracks.json "kind", absent = object
                )
            )
    return out


def labeller_provenance(labeller: Labeller) -> dict:
    """What made the labels: the VLM's endpoint, model and prompt version; the offline labeller's name."""
    own = getattr(labeller, "provenance", None)
    return own() if callable(own) else {"backend": labeller.name, "simulated": labeller.simulated}


def shared_texts(instances: list[dict]) -> dict[str, list[int]]:
    """labels.json's ``shared``: texts owned by several instances (``saaf.labels.base.label_owners``)."""
    owners = label_owners({"instances": instances})
    return {text: ids for text, ids in owners.items() if len(ids) > 1}


def label_tracks(views: list[TrackViews], labeller: Labeller, work: Path | None = None) -> dict:
    """labels.json content for ``views`` (see docs/ARTIFACTS.md). ``shared``: texts given to several
    tracks, counted among object tracks only (saaf.labels.base.label_owners says why).

    With ``work``, each track's answer is saved there as it arrives and tracks already saved are not
    asked again: a VLM error or a kill at track 40 keeps the 39 answers paid for.
    """
    tag = " (simulated from ground truth)" if labeller.simulated else ""
    provenance = labeller_provenance(labeller)
    instances = []
    resumed = 0
    for v in tqdm(views, desc=f"labels [{labeller.name}]{tag}", unit="track"):
        saved = work / f"track_{v.track_id}.json" if work is not None else None
        entry = read_json(saved) if saved is not None and saved.is_file() else None
        if entry is not None and entry.get("provenance") == provenance:
            resumed += 1
            instances.append(entry["instance"])
            continue
        labels: list[Label] = labeller.label(v)
        inst = {"track_id": v.track_id, "kind": labeller.kind(v), "labels": [lab.to_json() for lab in labels]}
        if saved is not None:
            write_json(saved, {"provenance": provenance, "instance": inst})
        instances.append(inst)
    if resumed:
        log.info("labels: %d of %d tracks resumed from answers saved by an earlier run", resumed, len(views))
    shared = shared_texts(instances)
    return {
        "backend": labeller.name,
        "simulated": labeller.simulated,
        "labeller": provenance,
        "instances": instances,
        "shared": shared,
    }


def specific_names(inst: dict) -> set[str]:
    """The specific-level label texts of a labels.json instance, lower-cased, spaces collapsed and a
    leading article dropped ("The blue mug" and "blue  mug" are one name)."""
    out = set()
    for lab in inst["labels"]:
        if lab.get("level") == "specific":
            words = lab["text"].casefold().split()
            if words and words[0] in ("a", "an", "the"):
                words = words[1:]
            if words:
                out.add(" ".join(words))
    return out


def touch_radius(width: int, height: int) -> int:
    """Pixels two masks may lie apart and still touch: 0.5 % of the image diagonal (2 px at 320x240),
    so a one-pixel seam left between two tracks of one surface does not part them."""
    return max(1, round(0.005 * float(np.hypot(width, height))))


def merge_parts(instances: list[dict], tracks: TrackSet, frames: list[int], touch: float = 0.5) -> int:
    """Mark object instances that are fragments of one object: ``inst["part_of"] = root track id``.

    Two object tracks are one object when the labeller gives both a specific-level label (a name of
    "this very object", ``specific_names``; the offline labeller's object name, any of a VLM's precise
    names) and their masks touch (within ``touch_radius``) in at least ``touch`` of the ``frames``
    showing both. A specific label held by two tracks is what would make the space call it shared and a
    query for that one object ambiguous. A group joined so is one object, rooted at the track with the
    largest mask in any frame (ties: the lower id), whose best-frame feature is then the instance's
    prototype. Look-alikes named alike but apart never touch and stay two. Measured on the issue-11 suite
    fits (full preset, both seeds): the three split objects touch in 0.94-1.0 of their shared frames,
    while 41 of the 352 touching pairs of distinct objects also touch in >= 0.5 of theirs, and neither
    the depth step across the seam nor the 3-D gap parts fragments from distinct objects; but only the
    fragments share a specific label. So the name decides, and touching keeps look-alikes that stand
    apart from being joined. Returns how many instances were marked.
    """
    names = {int(i["track_id"]): specific_names(i) for i in instances if i.get("kind", "object") == "object"}
    ids = sorted(names)
    pairs = [(a, b) for k, a in enumerate(ids) for b in ids[k + 1 :] if names[a] & names[b]]
    if not pairs:
        return 0
    both = {p: 0 for p in pairs}
    touching = {p: 0 for p in pairs}
    peak: dict[int, int] = {}
    for f in frames:
        ids = tracks.id_map(f)
        r = touch_radius(ids.shape[1], ids.shape[0])
        grown: dict[int, np.ndarray] = {}
        for a, b in pairs:
            mask_a, mask_b = ids == a, ids == b
            if not (mask_a.any() and mask_b.any()):
                continue
            both[(a, b)] += 1
            if a not in grown:
                grown[a] = ndimage.binary_dilation(mask_a, iterations=r)
            touching[(a, b)] += bool((grown[a] & mask_b).any())
    shown = set(frames)
    for t in tracks.tracks:
        peak[int(t.id)] = max((int(v) for k, v in t.areas.items() if int(k) in shown), default=0)
    parent = {t: t for pair in pairs for t in pair}

    def find(t: int) -> int:
        while parent[t] != t:
            t = parent[t]
        return t

    for (a, b), n in both.items():
        if n and touching[(a, b)] >= touch * n:
            ra, rb = find(a), find(b)
            if ra != rb:
                keep, drop = sorted((ra, rb), key=lambda t: (-peak.get(t, 0), t))
                parent[drop] = keep
    marked = 0
    for inst in instances:
        tid = int(inst["track_id"])
        if tid in parent and find(tid) != tid:
            inst["part_of"] = find(tid)
            marked += 1
    return marked


def run_labels(run: Run, cfg: LabelsConfig, force: bool = False) -> StageResult:
    """Stage ``labels``: writes RUN/labels/labels.json."""

    def build(out: Path, work: Path) -> dict:
        scene = run.scene()
        labeller = labeller_from_config(cfg, scene)
        tracks = TrackSet.load(run.require("tracks"))
        if labeller.simulated:
            log.warning("labels: the offline labeller is simulated (it reads ground-truth names)")
        train = scene.split()[0]
        data = label_tracks(track_views(scene, tracks, set(train), cfg.min_area), labeller, work)
        merged = 0
        if cfg.merge_parts:
            frames = [f for f in tracks.frames if f in set(train)]
            merged = merge_parts(data["instances"], tracks, frames, cfg.part_touch)
            if merged:
                data["shared"] = shared_texts(data["instances"])
                log.info("labels: %d tracks are parts of an object another track also covers", merged)
        write_json(out / "labels.json", data)
        n = [len(i["labels"]) for i in data["instances"]]
        return {
            "backend": data["backend"],
            "simulated": data["simulated"],
            "instances": len(n),
            "labels_per_instance": float(np.mean(n)) if n else 0.0,
            "shared": len(data["shared"]),
            "merged_parts": merged,
        }

    return run.run_stage("labels", LABELLERS.digest_config(cfg), list(STAGE.upstream), build, force=force)


def report(res: StageResult) -> str:
    s = res.summary
    figures = (
        f"{s.get('instances')} instances, {s.get('labels_per_instance', 0):.0f} labels each on average, "
        f"{s.get('shared')} shared"
    )
    return stage_line(res, f"labels [{s.get('backend')}]", figures, "from ground truth")


STAGE = Stage(
    name="labels",
    config=LabelsConfig,
    runner=run_labels,
    upstream=("scene", "tracks"),
    summary="Give every tracked instance labels from specific names to supercategories (labels.json); "
    "the VLM's API key is read from the environment only, so it never enters run.json.",
    report=report,
    registry="saaf.labels.stage:LABELLERS",
)
