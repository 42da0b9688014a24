"""The SAM2 backend through ``transformers``: automatic masks from a point grid (``Sam2Model``) and
mask propagation with the video model's memory (``Sam2VideoModel`` + ``Sam2VideoInferenceSession``).

``Sam2Processor`` needs torchvision, which does not import beside our torch, so resizing, normalisation
and point scaling are done here by hand with the processor's conventions (square input of
``image_size``, ImageNet mean/std, points in input pixels).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np

from saaf.errors import SaafError
from saaf.scene.camera import Camera
from saaf.track.base import FrameData, Masks, Propagator, Segmenter

if TYPE_CHECKING:
    import torch

    from saaf.track.tracker import Sam2Config

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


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


class Sam2Segmenter(Segmenter):
    """Automatic masks: one positive point per grid cell, de-duplicated, made non-overlapping."""

    name = "sam2"

    def __init__(self, model, cfg: Sam2Config, device: str = "cpu") -> None:
        self.model = model.to(device).eval()
        self.cfg = cfg
        self.device = device

    def propose(
        self, image: np.ndarray, depth: np.ndarray | None = None, camera: Camera | None = None
    ) -> list[np.ndarray]:
        import torch

        h, w = image.shape[:2]
        size = _input_size(self.model)
        n = self.cfg.points_per_side
        grid = (np.arange(n) + 0.5) / n
        gx, gy = np.meshgrid(grid * size, grid * size)
        points = torch.tensor(np.stack([gx.ravel(), gy.ravel()], -1), dtype=torch.float32)[None, :, None]
        labels = torch.ones(points.shape[:3], dtype=torch.long)
        with torch.no_grad():
            out = self.model(
                pixel_values=pixel_values(image, size)[None].to(self.device),
                input_points=points.to(self.device),
                input_labels=labels.to(self.device),
                multimask_output=False,
            )
        logits = _upsample(out.pred_masks[0, :, 0].float().cpu(), h, w)  # [P, H, W]
        scores = out.iou_scores[0, :, 0].float().cpu()
        masks = logits > self.cfg.mask_threshold
        keep = torch.zeros(len(scores), dtype=torch.bool)
        kept: list[int] = []
        for k in torch.argsort(scores, descending=True).tolist():
            if scores[k] < self.cfg.pred_iou_thresh or not masks[k].any():
                continue
            # Grid points on one object give near-identical masks: keep the best-scoring one.
            if any(_iou(masks[k], masks[j]) > 0.7 for j in kept):
                continue
            kept.append(k)
            keep[k] = True
        props = [m for m in _exclusive(logits, keep, self.cfg.mask_threshold) if m.any()]
        props.sort(key=lambda m: -int(m.sum()))
        return props


def _iou(a: torch.Tensor, b: torch.Tensor) -> float:
    inter = (a & b).sum().item()
    union = (a | b).sum().item()
    return inter / union if union else 0.0


class Sam2Propagator(Propagator):
    """Video propagation: the tracker's masks at the most trusted source frame condition the session's
    memory, then the model predicts every track at the target frame."""

    name = "sam2"

    def __init__(self, model, frames: FrameData, cfg: Sam2Config, device: str = "cpu") -> None:
        self.model = model.to(device).eval()
        self.frames = frames
        self.cfg = cfg
        self.device = device
        self.session = None
        self._slot: dict[int, int] = {}

    def start(self, order: list[int]) -> None:
        import torch
        from transformers import Sam2VideoInferenceSession

        size = _input_size(self.model)
        video = torch.stack([pixel_values(self.frames.image(i), size) for i in order])
        cam = self.frames.camera(order[0])
        self._slot = {f: k for k, f in enumerate(order)}
        # dtype must be a torch dtype: the session's default string breaks the tensor casts.
        self.session = Sam2VideoInferenceSession(
            video=video,
            video_height=cam.height,
            video_width=cam.width,
            inference_device=self.device,
            dtype=torch.float32,
        )

    def propagate(self, sources: Mapping[int, Masks], target: int) -> Masks:
        import torch

        if self.session is None:
            raise SaafError("sam2 propagator", "start(order) must be called before propagate")
        src, masks = next(((s, m) for s, m in sources.items() if m), (None, None))
        if src is None:
            return {}
        size = _input_size(self.model)
        sess = self.session
        ids = sorted(masks)
        for tid in ids:
            m = torch.from_numpy(masks[tid].astype(np.float32))[None, None]
            m = torch.nn.functional.interpolate(m, size=(size, size), mode="bilinear", align_corners=False)
            idx = sess.obj_id_to_idx(tid)
            sess.add_mask_inputs(idx, self._slot[src], (m >= 0.5).float())
            sess.remove_point_inputs(idx, self._slot[src])
        sess.obj_with_new_inputs = list(ids)
        cam = self.frames.camera(target)
        with torch.no_grad():
            self.model(inference_session=sess, frame_idx=self._slot[src])
            out = self.model(inference_session=sess, frame_idx=self._slot[target])
        logits = _upsample(out.pred_masks[:, 0].float().cpu(), cam.height, cam.width)  # [O, H, W]
        present = out.object_score_logits.reshape(-1).float().cpu() > 0
        result: Masks = {}
        for oid, m in zip(out.object_ids, _exclusive(logits, present, self.cfg.mask_threshold), strict=True):
            if m.any():
                result[int(oid)] = m
        return result


class Sam2Backend:
    """Both halves from one checkpoint (the image and video models share SAM2's weights)."""

    def __init__(self, image_model, video_model, frames: FrameData, cfg: Sam2Config) -> None:
        self.segmenter = Sam2Segmenter(image_model, cfg, cfg.device)
        self.propagator = Sam2Propagator(video_model, frames, cfg, cfg.device)

    @classmethod
    def from_config(cls, cfg: Sam2Config, frames: FrameData) -> Sam2Backend:
        try:
            from transformers import Sam2Model, Sam2VideoModel
        except ImportError as e:
            raise SaafError("transformers", f"has no SAM2 models ({e}); install transformers >= 5") from None
        try:
            image_model = Sam2Model.from_pretrained(cfg.model)
            video_model = Sam2VideoModel.from_pretrained(cfg.model)
        except OSError as e:
            raise SaafError(
                "--sam2-model",
                f"cannot load SAM2 weights '{cfg.model}' ({str(e).splitlines()[0]}); give a local folder "
                "with a transformers SAM2 checkpoint, or use --backend offline",
            ) from None
        return cls(image_model, video_model, frames, cfg)
