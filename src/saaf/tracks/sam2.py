"""The SAM2 backend through ``transformers``: automatic masks from a point grid (``Sam2Model``) and
mask propagation with the video model's memory (``Sam2VideoModel`` + ``Sam2VideoInferenceSession``).

``Sam2Processor`` needs torchvision, which does not import beside our torch, so resizing, normalisation
and point scaling are done here by hand with the processor's conventions (square input of
``image_size``, ImageNet mean/std, points in input pixels).

Cost: the image is encoded once per frame and the grid's prompts are decoded in batches against that
encoding (the decoder, ~0.4 s a prompt with hiera-tiny on one CPU thread, is the cost), skipping points
inside masks already kept; at most ``max_proposals`` masks are kept per frame; each propagation conditions
every tracked object on one source frame only (the most trusted one showing it) and runs each object once
at the target, in a session holding only those objects (the previous version re-ran every object ever
added, twice a frame). Every frame's proposals and propagated masks are saved in the stage's work folder as
they are made, so a killed stage replays them and resumes at the first frame not done. Figures:
docs/REAL_MODELS.md.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from saaf.errors import SaafError
from saaf.hub import CheckpointConfig
from saaf.io import read_npz, write_npz
from saaf.scene.camera import Camera
from saaf.tracks.base import FrameData, Masks, Propagator, Segmenter

if TYPE_CHECKING:
    import torch

    from saaf.hub import Checkpoint

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# Published transformers SAM2 checkpoints carry the video model (its memory modules) and load as both halves.
SAM2_MODEL_TYPES = ("sam2_video",)


@dataclass
class Sam2Config(CheckpointConfig):
    """SAM2 backend options (transformers ``Sam2Model`` / ``Sam2VideoModel``, one checkpoint for both;
    revision, device and dtype: ``CheckpointConfig``). Each number's bounds sit in its field's metadata.

    Attributes:
        model: hub id (downloaded unless HF_HUB_OFFLINE is set) or local folder of a transformers SAM2
            video checkpoint (config.json with model_type "sam2_video"), e.g. facebook/sam2.1-hiera-tiny.
        points_per_side: automatic masks are prompted from a points_per_side x points_per_side grid.
        points_per_batch: grid prompts decoded per forward pass (memory vs speed).
        pred_iou_thresh: keep automatic masks whose predicted IoU is at least this.
        mask_threshold: logit threshold of the mask heads.
        dedupe_iou: an automatic mask overlapping a better-scoring kept one by this IoU is dropped.
        min_mask_area: automatic masks smaller than this fraction of the image are dropped.
        max_proposals: at most this many automatic masks per frame (the best-scoring ones); bounds the
            cost of tracking, which grows with the number of tracks.
        skip_covered: grid points are taken in a spread-out order and a point inside a mask already kept is
            not decoded (it would give that mask again); decoding every point is what costs on a CPU.
        vision_cache: frames whose image encodings the video session keeps (each a few MB at 1024 px).
    """

    option: ClassVar[str] = "sam2"

    model: str = "facebook/sam2.1-hiera-tiny"
    points_per_side: int = field(default=16, metadata={"lo": 1})
    points_per_batch: int = field(default=64, metadata={"lo": 1})
    # Thresholds may be any finite number (a NaN would silently keep no mask, or every duplicate).
    pred_iou_thresh: float = 0.7
    mask_threshold: float = 0.0
    dedupe_iou: float = field(default=0.7, metadata={"lo": 0})
    min_mask_area: float = field(default=0.001, metadata={"lo": 0, "hi": 1})
    max_proposals: int = field(default=24, metadata={"lo": 1})
    skip_covered: bool = True
    vision_cache: int = field(default=6, metadata={"lo": 1})

    def __post_init__(self) -> None:
        from saaf.pipeline import check_fields, option_name

        super().__post_init__()
        check_fields(self, lambda name: option_name(f"sam2.{name}"))


def _input_size(model) -> int:
    return int(model.config.prompt_encoder_config.image_size)


def pixel_values(image: np.ndarray, size: int) -> torch.Tensor:
    """[H, W, 3] float RGB in [0, 1] -> [3, size, size] normalised model input."""
    import torch

    x = torch.from_numpy(np.ascontiguousarray(image, np.float32)).permute(2, 0, 1)[None]
    x = torch.nn.functional.interpolate(
        x, size=(size, size), mode="bilinear", align_corners=False, antialias=True
    )
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return ((x - mean) / std)[0]


def _upsample(logits: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """[N, s, s] mask logits -> [N, H, W] at the frame's resolution."""
    import torch

    return torch.nn.functional.interpolate(
        logits[:, None], size=(height, width), mode="bilinear", align_corners=False
    )[:, 0]


def _exclusive(logits: torch.Tensor, keep: torch.Tensor, threshold: float) -> list[np.ndarray]:
    """Non-overlapping masks: each pixel goes to the kept mask with the highest logit above threshold.

    logits: [N, H, W]; keep: [N] bool. Returns N [H, W] bool masks (all False for dropped ones).
    """
    import torch

    scores = logits.clone()
    scores[~keep] = -torch.inf
    best = scores.argmax(0)
    on = scores.max(0).values > threshold
    return [((best == k) & on).numpy() for k in range(logits.shape[0])]


class FrameCache:
    """Per-frame results saved as they are made (``work/sam2/*.npz``), so that a rerun after a kill
    replays them instead of recomputing. Keys hash the inputs, so a changed input is never replayed."""

    def __init__(self, folder: Path | None) -> None:
        self.folder = Path(folder) / "sam2" if folder is not None else None

    @staticmethod
    def key(*parts: Any) -> str:
        h = hashlib.sha1()

        def add(p: Any) -> None:
            if isinstance(p, np.ndarray):
                h.update(f"{p.dtype}{p.shape}".encode())
                h.update(np.ascontiguousarray(p).tobytes())
            elif isinstance(p, (tuple, list)):
                for q in p:
                    add(q)
            else:
                h.update(repr(p).encode())

        add(parts)
        return h.hexdigest()[:20]

    def get(self, kind: str, key: str) -> dict[int, np.ndarray] | None:
        if self.folder is None:
            return None
        path = self.folder / f"{kind}-{key}.npz"
        if not path.is_file():
            return None
        try:
            arrays = read_npz(path)
        except SaafError:  # a file cut short by the kill: recompute it
            return None
        shape = tuple(int(v) for v in arrays["shape"])
        return {int(i): np.unpackbits(m)[: shape[0] * shape[1]].reshape(shape).astype(bool)
                for i, m in zip(arrays["ids"], arrays["bits"], strict=True)}  # fmt: skip

    def put(self, kind: str, key: str, masks: dict[int, np.ndarray], shape: tuple[int, int]) -> None:
        if self.folder is None:
            return
        ids = sorted(masks)
        bits = (
            np.stack([np.packbits(masks[i].reshape(-1)) for i in ids]) if ids else np.zeros((0, 0), np.uint8)
        )
        write_npz(self.folder / f"{kind}-{key}.npz", ids=np.asarray(ids, np.int64), bits=bits,
                  shape=np.asarray(shape, np.int64))  # fmt: skip


class Sam2Segmenter(Segmenter):
    """Automatic masks: one positive point per grid cell, de-duplicated, capped, made non-overlapping."""

    name = "sam2"

    def __init__(
        self, model, cfg: Sam2Config, device: str | None = None, cache: FrameCache | None = None
    ) -> None:
        self.device = device or cfg.device
        self.model = model.to(self.device).eval()
        self.cfg = cfg
        self.cache = cache or FrameCache(None)
        self.decoded = 0  # prompts decoded for the last frame segmented

    def propose(
        self, image: np.ndarray, depth: np.ndarray | None = None, camera: Camera | None = None
    ) -> list[np.ndarray]:
        h, w = image.shape[:2]
        key = FrameCache.key(image, self.cfg)
        cached = self.cache.get("proposals", key)
        if cached is not None:
            return [cached[k] for k in sorted(cached)]
        props = self._propose(image)
        self.cache.put("proposals", key, dict(enumerate(props)), (h, w))
        return props

    def _propose(self, image: np.ndarray) -> list[np.ndarray]:
        import torch

        h, w = image.shape[:2]
        size = _input_size(self.model)
        n = self.cfg.points_per_side
        grid = (np.arange(n) + 0.5) / n
        gx, gy = np.meshgrid(grid, grid)
        cells = np.stack([gx.ravel(), gy.ravel()], -1)  # [n*n, 2] in [0, 1]
        if self.cfg.skip_covered:
            # A spread-out order, so that early batches find the large objects and later points that land
            # on them are skipped.
            cells = cells[np.random.default_rng(0).permutation(len(cells))]
        dtype = next(self.model.parameters()).dtype
        thresh = self.cfg.mask_threshold
        kept_logits: list[torch.Tensor] = []
        kept_masks: list[torch.Tensor] = []
        cover = torch.zeros((h, w), dtype=torch.bool)
        self.decoded = 0  # the decoder is the cost: ~0.4 s a prompt with hiera-tiny on one CPU thread
        with torch.no_grad():
            # The image is encoded once; the grid's prompts are decoded in batches against that encoding.
            emb = self.model.get_image_embeddings(pixel_values(image, size)[None].to(self.device, dtype))
            for s in range(0, len(cells), self.cfg.points_per_batch):
                batch = cells[s : s + self.cfg.points_per_batch]
                if self.cfg.skip_covered:
                    px = np.minimum((batch * [w, h]).astype(int), [w - 1, h - 1])
                    batch = batch[~cover.numpy()[px[:, 1], px[:, 0]]]
                if not len(batch):
                    continue
                pts = torch.tensor(batch * size, dtype=torch.float32)[None, :, None]
                out = self.model(
                    image_embeddings=emb,
                    input_points=pts.to(self.device, dtype),
                    input_labels=torch.ones(pts.shape[:3], dtype=torch.long, device=self.device),
                    multimask_output=False,
                )
                self.decoded += len(batch)
                logits = _upsample(out.pred_masks[0, :, 0].float().cpu(), h, w)  # [P, H, W]
                scores = out.iou_scores[0, :, 0].float().cpu()
                for k in torch.argsort(scores, descending=True).tolist():
                    m = logits[k] > thresh
                    if scores[k] < self.cfg.pred_iou_thresh or m.sum() <= self.cfg.min_mask_area * h * w:
                        continue
                    # Grid points on one object give near-identical masks: keep the best-scoring one.
                    if any(_iou(m, j) > self.cfg.dedupe_iou for j in kept_masks):
                        continue
                    kept_logits.append(logits[k])
                    kept_masks.append(m)
                    cover |= m
                    if len(kept_masks) >= self.cfg.max_proposals:
                        break
                if len(kept_masks) >= self.cfg.max_proposals:
                    break
        if not kept_logits:
            return []
        stacked = torch.stack(kept_logits)
        props = [
            m for m in _exclusive(stacked, torch.ones(len(stacked), dtype=torch.bool), thresh) if m.any()
        ]
        props.sort(key=lambda m: -int(m.sum()))
        return props


def _iou(a: torch.Tensor, b: torch.Tensor) -> float:
    inter = (a & b).sum().item()
    union = (a | b).sum().item()
    return inter / union if union else 0.0


class Sam2Propagator(Propagator):
    """Video propagation: every track is conditioned on its mask in the most trusted source frame that
    shows it, then predicted at the target frame once. Each call starts from an empty object memory, so the
    result depends only on its inputs (which is what lets a killed stage replay saved frames)."""

    name = "sam2"

    def __init__(
        self,
        model,
        frames: FrameData,
        cfg: Sam2Config,
        device: str | None = None,
        cache: FrameCache | None = None,
    ) -> None:
        self.device = device or cfg.device
        self.model = model.to(self.device).eval()
        self.frames = frames
        self.cfg = cfg
        self.cache = cache or FrameCache(None)
        self.session = None
        self._slot: dict[int, int] = {}

    def start(self, order: list[int]) -> None:
        import torch
        from transformers import Sam2VideoInferenceSession

        size = _input_size(self.model)
        dtype = next(self.model.parameters()).dtype
        video = torch.stack([pixel_values(self.frames.image(i), size) for i in order])
        cam = self.frames.camera(order[0])
        self._slot = {f: k for k, f in enumerate(order)}
        # dtype must be a torch dtype: the session's default string breaks the tensor casts.
        self.session = Sam2VideoInferenceSession(
            video=video,
            video_height=cam.height,
            video_width=cam.width,
            inference_device=self.device,
            dtype=dtype if isinstance(dtype, torch.dtype) else torch.float32,
            max_vision_features_cache_size=self.cfg.vision_cache,
        )

    def propagate(self, sources: Mapping[int, Masks], target: int) -> Masks:
        if self.session is None:
            raise SaafError("sam2 propagator", "start(order) must be called before propagate")
        origin: dict[int, int] = {}  # track -> the most trusted source frame that shows it
        for s, masks in sources.items():
            for tid, m in masks.items():
                if tid not in origin and m.any():
                    origin[int(tid)] = s
        if not origin:
            return {}
        cam = self.frames.camera(target)
        key = FrameCache.key(target, self.cfg, *[(t, s, sources[s][t]) for t, s in sorted(origin.items())])
        cached = self.cache.get("propagated", key)
        if cached is not None:
            return cached
        result = self._propagate(sources, origin, target, cam)
        self.cache.put("propagated", key, result, (cam.height, cam.width))
        return result

    def _propagate(
        self, sources: Mapping[int, Masks], origin: dict[int, int], target: int, cam: Camera
    ) -> Masks:
        import torch

        size = _input_size(self.model)
        sess = self.session
        ids: list[int] = []
        logit_parts, present_parts = [], []
        for src in dict.fromkeys(origin.values()):
            group = [t for t, s in origin.items() if s == src]
            # Objects of other groups or earlier calls would be re-run on every forward pass: start clean
            # (the frames' image encodings stay cached in the session).
            sess.reset_tracking_data()
            for tid in group:
                m = torch.from_numpy(sources[src][tid].astype(np.float32))[None, None]
                m = torch.nn.functional.interpolate(
                    m, size=(size, size), mode="bilinear", align_corners=False
                )
                sess.add_mask_inputs(sess.obj_id_to_idx(tid), self._slot[src], (m >= 0.5).float())
            sess.obj_with_new_inputs = list(group)
            with torch.no_grad():
                self.model(inference_session=sess, frame_idx=self._slot[src])
                out = self.model(inference_session=sess, frame_idx=self._slot[target])
            ids.extend(int(o) for o in out.object_ids)
            logit_parts.append(_upsample(out.pred_masks[:, 0].float().cpu(), cam.height, cam.width))
            present_parts.append(out.object_score_logits.reshape(-1).float().cpu() > 0)
        logits, present = torch.cat(logit_parts), torch.cat(present_parts)  # [O, H, W], [O]
        result: Masks = {}
        for oid, m in zip(ids, _exclusive(logits, present, self.cfg.mask_threshold), strict=True):
            if m.any():
                result[oid] = m
        return result


def load_sam2(cfg: Sam2Config) -> tuple[Any, Any, Checkpoint]:
    """The image and video models of ``cfg.model``, checked: the device exists, the checkpoint is a SAM2
    video checkpoint and its weights cover both models."""
    from saaf.hub import check_device, load_model, require_model_type, resolve

    check_device(cfg.device, "sam2.device")
    try:
        from transformers import Sam2Model, Sam2VideoModel
    except ImportError as e:
        raise SaafError("transformers", f"has no SAM2 models ({e}); install transformers >= 5") from None
    ckpt = resolve(cfg.model, cfg.revision, "sam2.model", "SAM2")
    hint = {
        "sam2": "it is an image-only SAM2 checkpoint; tracking needs the video model's memory weights "
        "(a sam2_video checkpoint such as facebook/sam2.1-hiera-tiny)",
        "clip": "it is a CLIP checkpoint: give it as features.clip.model",
    }.get(ckpt.model_type, "give a SAM2 checkpoint in transformers format, e.g. facebook/sam2.1-hiera-tiny")
    require_model_type(ckpt, SAM2_MODEL_TYPES, "sam2.model", "SAM2 video", hint)
    video_model = load_model(Sam2VideoModel, ckpt, "sam2.model", "the SAM2 video model", cfg.dtype)
    image_model = load_model(Sam2Model, ckpt, "sam2.model", "the SAM2 image model", cfg.dtype)
    return image_model, video_model, ckpt


def check_sam2(cfg: Any) -> None:
    """The ``sam2`` tracker's prerequisite check (``TRACKERS``' ``check``), on the tracks stage's config:
    the device exists and ``cfg.sam2`` names a SAM2 video checkpoint whose weights load."""
    load_sam2(cfg.sam2)


def sam2_provenance(cfg: Sam2Config) -> dict[str, Any]:
    """What identifies the SAM2 weights (id, revision, hub commit or content hash), for the stage digest."""
    from saaf.hub import resolve

    return resolve(cfg.model, cfg.revision, "sam2.model", "SAM2").provenance()


class Sam2Backend:
    """Both halves from one checkpoint (the image and video models share SAM2's weights)."""

    def __init__(
        self, image_model, video_model, frames: FrameData, cfg: Sam2Config, work_dir: Path | None = None
    ) -> None:
        cache = FrameCache(work_dir)
        self.segmenter = Sam2Segmenter(image_model, cfg, cfg.device, cache)
        self.propagator = Sam2Propagator(video_model, frames, cfg, cfg.device, cache)

    @classmethod
    def from_config(cls, cfg: Sam2Config, frames: FrameData, work_dir: Path | None = None) -> Sam2Backend:
        """Load the checkpoint ``cfg`` names; ``work_dir`` keeps per-frame results to resume from."""
        image_model, video_model, _ = load_sam2(cfg)
        return cls(image_model, video_model, frames, cfg, work_dir)


def save_random_sam2(path: str | Path, image_size: int = 128, hidden: int = 128, seed: int = 0) -> Path:
    """Write a randomly initialised SAM2 video checkpoint (config + weights) to ``path``.

    For tests and benchmarks only (no weights can be downloaded here): the architecture is SAM2's, the
    masks mean nothing. The video model needs hidden sizes above 64; ~1.2 M parameters at the defaults.
    """
    import torch
    from transformers import Sam2VideoConfig, Sam2VideoModel

    s = int(image_size)
    backbone = dict(
        model_type="sam2_hiera_det_model", hidden_size=12, num_attention_heads=1,
        embed_dim_per_stage=[12, 24, 48, 96], num_attention_heads_per_stage=[1, 1, 1, 1],
        blocks_per_stage=[1, 1, 2, 1], window_size_per_stage=[4, 4, 4, 4], global_attention_blocks=[3],
        image_size=[s, s], patch_kernel_size=[7, 7], patch_stride=[4, 4], patch_padding=[3, 3],
        query_stride=[2, 2], window_positional_embedding_background_size=[2, 2],
    )  # fmt: skip
    vision = dict(
        model_type="sam2_vision_model", backbone_config=backbone, backbone_channel_list=[96, 48, 24, 12],
        backbone_feature_sizes=[[s // 4] * 2, [s // 8] * 2, [s // 16] * 2], fpn_hidden_size=hidden,
    )  # fmt: skip
    config = Sam2VideoConfig(
        vision_config=vision,
        prompt_encoder_config=dict(hidden_size=hidden, image_size=s, patch_size=16, mask_input_channels=8),
        mask_decoder_config=dict(
            hidden_size=hidden, mlp_dim=64, num_hidden_layers=2, num_attention_heads=2, iou_head_hidden_dim=32
        ),
        image_size=s, memory_attention_hidden_size=hidden, memory_attention_num_layers=1,
        memory_attention_feed_forward_hidden_size=64, memory_encoder_hidden_size=hidden,
        mask_downsampler_embed_dim=hidden, memory_fuser_embed_dim=hidden, memory_fuser_intermediate_dim=64,
        memory_attention_rope_feat_sizes=[s // 16, s // 16], num_maskmem=3,
    )  # fmt: skip
    torch.manual_seed(seed)
    path = Path(path)
    Sam2VideoModel(config).eval().save_pretrained(path)
    return path
