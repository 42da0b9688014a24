"""The features stage: image features per (track, train frame) and text features per label text."""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from saaf.encode.base import Crop, Encoder
from saaf.encode.clip import ClipConfig
from saaf.errors import SaafError
from saaf.io import read_json, write_json, write_npz
from saaf.pipeline import Run, StageResult, check_range

log = logging.getLogger(__name__)

ENCODERS = ("clip", "simulated")


@dataclass
class FeaturesConfig:
    """Config of ``saaf features``.

    Attributes:
        encoder: "clip" (transformers CLIP) or "simulated" (offline preset: ground-truth simulator).
        clip: the CLIP checkpoint (hub id or local folder, revision), device and dtype (clip only).
        batch_size: crops / texts per forward pass.
        seed: seed of the simulated encoder's directions and noise (simulated only).
        min_area: masks with fewer pixels than this get no image feature (slivers at the image border).
        simulated: extra options of the simulated encoder (see ``SimulatedEncoder``), e.g. {"noise": 2.0}.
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
        if self.encoder not in ENCODERS:
            raise SaafError(
                "--encoder", f"unknown encoder {self.encoder!r}; choose one of {', '.join(ENCODERS)}"
            )
        check_range("--batch-size", self.batch_size, 1, integer=True)
        check_range("--seed", self.seed, 0, integer=True)
        check_range("--min-area", self.min_area, 0)
        if not isinstance(self.simulated, dict):
            raise SaafError("--simulated", f"must be KEY VALUE pairs, got {self.simulated!r}")
        for key, value in self.simulated.items():
            # gap_text_share is a cosine; full_visibility a fraction that divides; the rest are weights.
            lo, above, hi = {"gap_text_share": (-1.0, None, 1.0), "full_visibility": (None, 0.0, 1.0)}.get(
                key, (0.0, None, None)
            )
            check_range(f"--simulated {key}", value, lo, hi, above=above)


def get_encoder(name: str, **options) -> Encoder:
    """Build an encoder by name: ``clip`` (``ClipEncoder`` options) or ``simulated`` (needs ``scene=``)."""
    if name == "clip":
        from saaf.encode.clip import ClipEncoder

        return ClipEncoder(**options)
    if name == "simulated":
        from saaf.encode.simulated import SimulatedEncoder

        if options.get("scene") is None:
            raise SaafError("simulated", "the simulated encoder is built with the scene: scene=...")
        return SimulatedEncoder(**options)
    raise SaafError("--encoder", f"unknown encoder '{name}'; choose one of {', '.join(ENCODERS)}")


def encoder_from_config(cfg: FeaturesConfig, scene) -> Encoder:
    """The encoder a FeaturesConfig names."""
    if cfg.encoder == "clip":
        c = cfg.clip
        return get_encoder(
            "clip",
            model=c.model,
            revision=c.revision,
            device=c.device,
            dtype=c.dtype,
            batch_size=cfg.batch_size,
        )
    if cfg.encoder == "simulated":
        return get_encoder("simulated", scene=scene, seed=cfg.seed, **cfg.simulated)
    return get_encoder(cfg.encoder)


def load_encoder_for(run: Run | str | Path) -> Encoder:
    """Rebuild the encoder that ``run``'s features came from (query texts must land in the same space)."""
    run = run if isinstance(run, Run) else Run.open(run)
    meta = read_json(run.require("features") / "features.json")
    options = dict(meta.get("options", {}))
    if meta["encoder"] == "simulated":
        options["scene"] = run.load_scene()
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


def label_texts(labels_json: dict) -> list[str]:
    """Every distinct label text of a labels.json, in first-seen order."""
    seen: dict[str, None] = {}
    for inst in labels_json["instances"]:
        for lab in inst["labels"]:
            seen.setdefault(lab["text"], None)
    return list(seen)


def _image_u8(scene, i: int) -> np.ndarray:
    return (np.clip(scene.load_image(i), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def compute_features(
    scene, tracks, texts: list[str], encoder: Encoder, cfg: FeaturesConfig
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Image rows for every (track, train frame) mask of at least ``cfg.min_area`` pixels (and for each
    track's best frame), and text rows.

    Returns (image arrays: feats [K,D], track_ids [K], frame_idx [K], areas [K]; text arrays: texts [L],
    feats [L,D]).
    """
    train = set(scene.split()[0])
    frames = [f for f in tracks.frames if f in train]
    tag = " (simulated)" if encoder.simulated else ""
    # The field stage needs every track's best-frame feature, however small that mask is.
    best = {int(t.id): int(t.best_frame) for t in tracks.tracks}
    feats, tids, fidx, areas = [], [], [], []
    pending: list[Crop] = []

    def flush() -> None:
        if pending:
            feats.append(encoder.encode_images(pending))
            pending.clear()

    for f in tqdm(frames, desc=f"image features [{encoder.name}]{tag}", unit="frame"):
        id_map = tracks.id_map(f)
        ids, counts = np.unique(id_map[id_map > 0], return_counts=True)
        image = None
        for tid, area in zip(ids.tolist(), counts.tolist(), strict=True):
            if area < cfg.min_area and best.get(tid) != f:
                continue
            image = _image_u8(scene, f) if image is None else image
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
    if cfg.encoder not in ENCODERS:
        raise SaafError("--encoder", f"unknown encoder '{cfg.encoder}'; choose one of {', '.join(ENCODERS)}")

    def build(out: Path, work: Path) -> dict:
        scene = run.load_scene()
        from saaf.track import TrackSet

        tracks = TrackSet.load(run.require("tracks"))
        labels = read_json(run.require("labels") / "labels.json")
        encoder = encoder_from_config(cfg, scene)
        if encoder.simulated:
            log.warning("features: the simulated encoder simulates image features from ground truth")
        img, txt = compute_features(scene, tracks, label_texts(labels), encoder, cfg)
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

    config = dataclasses.asdict(cfg)
    if cfg.encoder == "clip":  # other weights under the same name must rerun the stage
        from saaf.encode.clip import clip_checkpoint

        config["clip_checkpoint"] = clip_checkpoint(cfg.clip).provenance()
    return run.run_stage("features", config, ["scene", "tracks", "labels"], build, force=force)
