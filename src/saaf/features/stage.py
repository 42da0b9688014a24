"""The features stage: image features per (track, train frame) and text features per label text."""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from saaf.errors import SaafError
from saaf.features.base import Crop, Encoder
from saaf.features.clip import ClipConfig
from saaf.features.simulated import SimulatedSettings
from saaf.io import read_json, read_npz, write_json, write_npz
from saaf.labels.base import label_texts, part_roots, read_labels
from saaf.pipeline import Run, Stage, StageResult, check_range, stage_line
from saaf.registry import Backend, Registry
from saaf.scene.scene import Scene
from saaf.tracks import TrackSet

log = logging.getLogger(__name__)


@dataclass
class FeaturesConfig:
    """Config of ``saaf features``.

    Attributes:
        encoder: "clip" (transformers CLIP) or "simulated" (offline preset: ground-truth simulator).
        clip: the CLIP checkpoint (hub id or local folder, revision), device and dtype (clip only).
        batch_size: crops / texts per forward pass.
        seed: seed of the simulated encoder's directions and noise (simulated only).
        min_area: masks with fewer pixels than this get no image feature (slivers at the image border).
        simulated: settings of the simulated encoder by name (``SimulatedSettings``), e.g. {"noise": 2.0}.
    """

    encoder: str = "clip"
    clip: ClipConfig = dataclasses.field(default_factory=ClipConfig)
    batch_size: int = 32
    seed: int = 0
    min_area: int = 20
    simulated: dict[str, float] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        # Checked before the stage touches the run: e.g. noise=nan would write all-NaN image features
        # over a good features stage.
        ENCODERS[self.encoder]  # a SaafError naming --encoder and the registered encoders
        check_range("--batch-size", self.batch_size, 1, integer=True)
        check_range("--seed", self.seed, 0, integer=True)
        check_range("--min-area", self.min_area, 0)
        if not isinstance(self.simulated, dict):
            raise SaafError("--simulated", f"must be KEY VALUE pairs, got {self.simulated!r}")
        SimulatedSettings.of({"seed": self.seed, **self.simulated})  # its names and ranges say them


def _clip_checkpoint(cfg: FeaturesConfig) -> dict[str, Any]:
    from saaf.features.clip import clip_checkpoint

    return {"clip_checkpoint": clip_checkpoint(cfg.clip).provenance()}


# The encoders ``--encoder`` chooses from: a new one is its own module plus one line here.
ENCODERS: Registry[Backend] = Registry("encoder", "--encoder")
ENCODERS.register(
    "clip",
    Backend(
        "saaf.features.clip:ClipEncoder",
        lambda cfg: {**dataclasses.asdict(cfg.clip), "batch_size": cfg.batch_size},
        digest=_clip_checkpoint,
        check="saaf.features.stage:check_encoder",
        settings=("clip",),
    ),
)
ENCODERS.register(
    "simulated",
    Backend(
        "saaf.features.simulated:SimulatedEncoder",
        lambda cfg: {"seed": cfg.seed, **cfg.simulated},
        needs_scene=True,
        needs_ground_truth=True,
        settings=("simulated",),
    ),
)


def get_encoder(name: str, **options: Any) -> Encoder:
    """Build a registered encoder by name with its constructor's ``options`` (``scene=`` where it needs
    the scene): ``clip`` (``ClipEncoder``), ``simulated`` (``SimulatedEncoder``)."""
    entry = ENCODERS[name]
    if entry.needs_scene and options.get("scene") is None:
        raise SaafError(name, f"the {name} encoder is built with the scene: scene=...")
    return entry.build(**options)


def encoder_from_config(cfg: FeaturesConfig, scene: Scene | None) -> Encoder:
    """The encoder a FeaturesConfig names (``scene`` is passed to the encoders that need it, and checked
    for ground truth where the encoder reads it)."""
    entry = ENCODERS[cfg.encoder]
    if scene is not None:
        entry.check_scene(scene, f"{cfg.encoder} encoder")
    return get_encoder(cfg.encoder, **entry.options(cfg), **({"scene": scene} if entry.needs_scene else {}))


def check_encoder(cfg: FeaturesConfig) -> None:
    """The prerequisite check of an encoder built from weights (``clip``'s ``check``): it builds here, so
    its checkpoint resolves, has the right architecture and loads, on a device this machine has."""
    encoder_from_config(cfg, scene=None)


def load_encoder_for(run: Run | str | Path) -> Encoder:
    """Rebuild the encoder that ``run``'s features came from (query texts must land in the same space)."""
    run = run if isinstance(run, Run) else Run.open(run)
    meta = read_json(run.require("features") / "features.json")
    options = dict(meta.get("options", {}))
    if ENCODERS[meta["encoder"]].needs_scene:
        options["scene"] = run.scene()
    encoder = get_encoder(meta["encoder"], **options)
    made, now = meta.get("checkpoint"), _provenance(encoder)
    if made and now and any(made.get(k) != now.get(k) for k in ("commit", "sha1")):
        # Text encoded by other weights lands in another space than the run's image features.
        raise SaafError(
            options.get("model", meta["encoder"]),
            "these are not the weights the run's features were computed with (hash changed); rerun "
            f"'saaf features {run.path} --force' or restore the checkpoint",
        )
    return encoder


def _provenance(encoder: Encoder) -> dict | None:
    own = getattr(encoder, "provenance", None)
    return own() if callable(own) else None


def compute_features(
    scene,
    tracks,
    texts: list[str],
    encoder: Encoder,
    cfg: FeaturesConfig,
    parts: dict[int, int] | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Image rows for every (track, train frame) mask of at least ``cfg.min_area`` pixels (and for each
    track's best frame), and text rows.

    ``parts`` (fragment track -> root track, labels.json ``part_of``): a fragment's pixels are its
    root's, so the root's row of a frame is the crop of the whole object and a fragment has no rows.

    Returns (image arrays: feats [K,D], track_ids [K], frame_idx [K], areas [K]; text arrays: texts [L],
    feats [L,D]).
    """
    train = set(scene.split()[0])
    frames = [f for f in tracks.frames if f in train]
    tag = " (simulated)" if encoder.simulated else ""
    # The field stage needs every track's best-frame feature, however small that mask is.
    parts = {int(k): int(v) for k, v in (parts or {}).items() if int(k) != int(v)}
    best = {int(t.id): int(t.best_frame) for t in tracks.tracks if int(t.id) not in parts}
    lut = None
    if parts:
        top = max([int(t.id) for t in tracks.tracks] + list(parts) + list(parts.values()))
        lut = np.arange(top + 1, dtype=np.int64)
        lut[list(parts)] = list(parts.values())
    feats, tids, fidx, areas = [], [], [], []
    pending: list[Crop] = []

    def flush() -> None:
        if pending:
            feats.append(encoder.encode_images(pending))
            pending.clear()

    for f in tqdm(frames, desc=f"image features [{encoder.name}]{tag}", unit="frame"):
        id_map = tracks.id_map(f)
        id_map = lut[id_map] if lut is not None else id_map
        ids, counts = np.unique(id_map[id_map > 0], return_counts=True)
        image = None
        for tid, area in zip(ids.tolist(), counts.tolist(), strict=True):
            if area < cfg.min_area and best.get(tid) != f:
                continue
            image = scene.load_image_u8(f) if image is None else image
            pending.append(Crop(image=image, mask=id_map == tid, frame_index=f))
            tids.append(tid)
            fidx.append(f)
            areas.append(area)
            if len(pending) >= cfg.batch_size:
                flush()
    flush()
    img = {
        "feats": np.concatenate(feats) if feats else np.zeros((0, encoder.dim), np.float32),
        "track_ids": np.asarray(tids, np.int32),
        "frame_idx": np.asarray(fidx, np.int32),
        "areas": np.asarray(areas, np.int32),
    }
    text_feats = [np.zeros((0, encoder.dim), np.float32)]
    step = max(1, cfg.batch_size)
    for s in tqdm(range(0, len(texts), step), desc=f"text features [{encoder.name}]{tag}", unit="batch"):
        text_feats.append(encoder.encode_texts(texts[s : s + step]))
    txt = {"texts": np.asarray(texts, dtype=np.str_), "feats": np.concatenate(text_feats)}
    return img, txt


def run_features(run: Run, cfg: FeaturesConfig, force: bool = False) -> StageResult:
    """Stage ``features``: writes RUN/features/{image.npz, text.npz, features.json}."""

    def build(out: Path, work: Path) -> dict:
        scene = run.scene()
        encoder = encoder_from_config(cfg, scene)
        labels = read_labels(run.require("labels"))
        tracks = TrackSet.load(run.require("tracks"))
        if encoder.simulated:
            log.warning("features: the simulated encoder simulates image features from ground truth")
        parts = {t: r for t, r in part_roots(labels).items() if t != r}
        img, txt = compute_features(scene, tracks, label_texts(labels), encoder, cfg, parts)
        write_npz(out / "image.npz", **img)
        write_npz(out / "text.npz", **txt)
        meta = {
            "encoder": encoder.name,
            "dim": encoder.dim,
            "simulated": encoder.simulated,
            "options": encoder.options(),
            "checkpoint": _provenance(encoder),
            "num_image": int(len(img["feats"])),
            "num_text": int(len(txt["feats"])),
            "num_tracks": int(len(np.unique(img["track_ids"]))),
        }
        write_json(out / "features.json", meta)
        return {k: meta[k] for k in ("encoder", "simulated", "dim", "num_image", "num_text")}

    # the chosen encoder's settings and what its digest adds (other weights under one name rerun the stage)
    config = ENCODERS.digest_config(cfg)
    return run.run_stage("features", config, list(STAGE.upstream), build, force=force)


def report(res: StageResult) -> str:
    s = res.summary
    figures = f"{s.get('num_image')} image, {s.get('num_text')} text, dim {s.get('dim')}"
    return stage_line(res, f"features [{s.get('encoder')}]", figures, "image features from ground truth")


STAGE = Stage(
    name="features",
    config=FeaturesConfig,
    runner=run_features,
    upstream=("scene", "tracks", "labels"),
    summary="Encode every tracked mask of the train views and every label text into one feature space "
    "(--simulated KEY VALUE ...: settings of the simulated encoder, e.g. --simulated noise 2.0).",
    report=report,
    registry="saaf.features.stage:ENCODERS",
)


def read_text_features(path: Path) -> dict[str, np.ndarray]:
    """``text.npz`` of a features stage folder (or the file): texts [L] and feats [L, D], checked to
    match. The one reader of text.npz."""
    path = Path(path)
    path = path / "text.npz" if path.is_dir() else path
    data = read_npz(path)
    if "texts" not in data or "feats" not in data or len(data["texts"]) != len(data["feats"]):
        raise SaafError(path, "not a text.npz of the documented layout (texts [L], feats [L, D])")
    return data


def text_table(text: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Text -> its feature [D] from ``read_text_features`` content."""
    return {str(t): f for t, f in zip(text["texts"], text["feats"], strict=True)}


def read_image_features(path: Path) -> dict[str, np.ndarray]:
    """``image.npz`` of a features stage folder (or the file): feats [K, D], track_ids [K], frame_idx [K],
    areas [K], checked to match. The one reader of image.npz."""
    path = Path(path)
    path = path / "image.npz" if path.is_dir() else path
    data = read_npz(path)
    keys = ("feats", "track_ids", "frame_idx")
    if any(k not in data for k in keys) or len({len(data[k]) for k in keys}) != 1:
        raise SaafError(path, "not an image.npz of the documented layout (feats, track_ids, frame_idx [K])")
    return data
