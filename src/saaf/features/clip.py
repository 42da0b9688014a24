"""CLIP through ``transformers`` (CLIPModel + tokenizer + the PIL image processor; no torchvision).

The checkpoint is a local folder or a hub id (downloaded unless ``HF_HUB_OFFLINE`` is set), checked before
any weights load: a folder of another architecture (a SAM2 checkpoint, say) is refused by its model_type,
and weights that would leave CLIP's parameters random are refused by their missing keys.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch

from saaf.errors import SaafError
from saaf.features.base import Crop, Encoder, l2_normalise
from saaf.features.crops import square_crop
from saaf.hub import CheckpointConfig

# ViT-B/16, 512-d, in transformers format. LangSplat's OpenCLIP ViT-B/16 LAION-2B weights
# (laion/CLIP-ViT-B-16-laion2B-s34B-b88K) load only if their repo carries transformers files; saaf checks
# and says so (docs/REAL_MODELS.md).
DEFAULT_CLIP_MODEL = "openai/clip-vit-base-patch16"
CLIP_MODEL_TYPES = ("clip",)


@dataclass
class ClipConfig(CheckpointConfig):
    """The CLIP encoder's checkpoint and where it runs (revision, device, dtype: ``CheckpointConfig``).

    Attributes:
        model: hub id (downloaded unless HF_HUB_OFFLINE is set) or local folder of a transformers CLIP
            checkpoint (config.json with model_type "clip", weights, tokenizer and preprocessor files).
    """

    option: ClassVar[str] = "clip"

    model: str = DEFAULT_CLIP_MODEL


def clip_checkpoint(cfg: ClipConfig):
    """The resolved and architecture-checked checkpoint of ``cfg`` (a ``saaf.hub.Checkpoint``)."""
    from saaf.hub import require_model_type, resolve

    ckpt = resolve(cfg.model, cfg.revision, "clip.model", "CLIP")
    hint = {
        "sam2_video": "it is a SAM2 checkpoint: give it as tracks.sam2.model",
        "sam2": "it is a SAM2 checkpoint: give it as tracks.sam2.model",
        "": "OpenCLIP-only repos (open_clip_config.json) need a transformers conversion",
    }.get(ckpt.model_type, "give a transformers CLIP checkpoint, e.g. openai/clip-vit-base-patch16")
    require_model_type(ckpt, CLIP_MODEL_TYPES, "clip.model", "CLIP", hint)
    return ckpt


class ClipEncoder(Encoder):
    """CLIP image and text features (dim = the checkpoint's projection size, 512 for ViT-B/16).

    model:      hub id or a local folder with the model, tokenizer and image-processor files.
    revision:   hub revision of ``model`` (None: the default branch).
    device:     torch device ("cpu", "cuda", ...).
    dtype:      "float32", "float16" or "bfloat16".
    batch_size: crops or texts per forward pass.
    """

    name = "clip"
    simulated = False

    def __init__(
        self,
        model: str = DEFAULT_CLIP_MODEL,
        device: str = "cpu",
        dtype: str = "float32",
        batch_size: int = 32,
        revision: str | None = None,
    ) -> None:
        from transformers import CLIPImageProcessorPil, CLIPModel, CLIPTokenizer

        from saaf.hub import check_device, load_model

        self.cfg = cfg = ClipConfig(model=str(model), revision=revision, device=str(device), dtype=dtype)
        if batch_size < 1:
            raise SaafError("--batch-size", "must be at least 1")
        check_device(cfg.device, "clip.device")
        self.model_id, self.device, self.dtype = cfg.model, cfg.device, cfg.dtype
        self.batch_size = int(batch_size)
        self.checkpoint = clip_checkpoint(cfg)
        folder = self.checkpoint.folder
        self.model = (
            load_model(CLIPModel, self.checkpoint, "clip.model", "CLIP", cfg.dtype).to(self.device).eval()
        )
        try:
            self.tokenizer = CLIPTokenizer.from_pretrained(folder)
            self.processor = CLIPImageProcessorPil.from_pretrained(folder)
        except (OSError, ValueError, TypeError) as e:
            first = str(e).strip().splitlines()[0][:160] if str(e).strip() else type(e).__name__
            raise SaafError(
                folder,
                f"clip.model: no usable tokenizer or preprocessor files (vocab.json, merges.txt, "
                f"preprocessor_config.json) beside the weights ({first})",
            ) from None
        self.dim = int(self.model.config.projection_dim)
        # The model's own input size: a preprocessor file that says otherwise would make every forward
        # fail on the position embeddings, so crops are made at this size and the processor keeps it.
        self.input_size = int(self.model.config.vision_config.image_size)

    def options(self) -> dict:
        return {**asdict(self.cfg), "batch_size": self.batch_size}

    def provenance(self) -> dict[str, Any]:
        """The weights' id, revision, hub commit or content hash (features.json records it)."""
        return self.checkpoint.provenance()

    def preprocess(self, crops: list[Crop]) -> torch.Tensor:
        """[N, 3, S, S] pixel values of LangSplat-style square crops (S = the model's input size)."""
        s = self.input_size
        squares = [square_crop(c.image, c.mask, s) for c in crops]
        px = self.processor(
            images=squares,
            size={"shortest_edge": s},
            crop_size={"height": s, "width": s},
            return_tensors="pt",
        )["pixel_values"]
        return px.to(self.device, getattr(torch, self.dtype))

    @torch.inference_mode()
    def encode_images(self, crops: list[Crop]) -> np.ndarray:
        """[N, D] L2-normalised CLIP image embeddings of the masked crops."""
        out = [np.zeros((0, self.dim), np.float32)]
        for s in range(0, len(crops), self.batch_size):
            px = self.preprocess(crops[s : s + self.batch_size])
            emb = self.model.get_image_features(pixel_values=px).pooler_output
            out.append(emb.float().cpu().numpy())
        return l2_normalise(np.concatenate(out))

    @torch.inference_mode()
    def encode_texts(self, texts: list[str]) -> np.ndarray:
        """[M, D] L2-normalised CLIP text embeddings."""
        out = [np.zeros((0, self.dim), np.float32)]
        max_len = int(self.model.config.text_config.max_position_embeddings)
        for s in range(0, len(texts), self.batch_size):
            tok = self.tokenizer(
                list(texts[s : s + self.batch_size]),
                padding=True,
                truncation=True,
                max_length=max_len,
                return_tensors="pt",
            ).to(self.device)
            emb = self.model.get_text_features(**tok).pooler_output
            out.append(emb.float().cpu().numpy())
        return l2_normalise(np.concatenate(out))


def save_random_clip(
    path: str | Path,
    hidden_size: int = 32,
    layers: int = 2,
    heads: int = 4,
    intermediate_size: int = 64,
    projection_dim: int = 16,
    image_size: int = 32,
    patch_size: int = 8,
    text_hidden_size: int | None = None,
    text_layers: int | None = None,
    seed: int = 0,
) -> Path:
    """Write a randomly initialised CLIP checkpoint with a byte-level tokenizer to ``path``.

    For tests and benchmarks only (no weights can be downloaded here): the architecture and compute are
    real, the features mean nothing. ViT-B/16 sizes: hidden 768, 12 layers, 12 heads, intermediate 3072,
    projection 512, image 224, patch 16, text hidden 512 with 12 layers.
    """
    from transformers import CLIPConfig, CLIPImageProcessorPil, CLIPModel, CLIPTokenizer
    from transformers.convert_slow_tokenizer import bytes_to_unicode

    path = Path(path)
    chars = list(bytes_to_unicode().values())
    # A byte-level BPE vocabulary without learned merges: every word splits into its bytes.
    tokens = chars + [c + "</w>" for c in chars] + ["<|startoftext|>", "<|endoftext|>"]
    vocab = {t: i for i, t in enumerate(tokens)}
    tokenizer = CLIPTokenizer(vocab=vocab, merges=[])
    th = text_hidden_size or hidden_size
    config = CLIPConfig(
        text_config={
            "vocab_size": len(vocab),
            "hidden_size": th,
            "intermediate_size": 4 * th,
            "num_hidden_layers": text_layers or layers,
            "num_attention_heads": max(1, th // 64) if th >= 64 else heads,
            "max_position_embeddings": 77,
            "bos_token_id": vocab["<|startoftext|>"],
            "eos_token_id": vocab["<|endoftext|>"],
            "pad_token_id": vocab["<|endoftext|>"],
        },
        vision_config={
            "hidden_size": hidden_size,
            "intermediate_size": intermediate_size,
            "num_hidden_layers": layers,
            "num_attention_heads": heads,
            "image_size": image_size,
            "patch_size": patch_size,
        },
        projection_dim=projection_dim,
    )
    torch.manual_seed(seed)
    CLIPModel(config).eval().save_pretrained(path)
    tokenizer.save_pretrained(path)
    CLIPImageProcessorPil(
        size={"shortest_edge": image_size}, crop_size={"height": image_size, "width": image_size}
    ).save_pretrained(path)
    return path
