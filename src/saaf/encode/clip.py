"""CLIP through ``transformers`` (CLIPModel + tokenizer + the PIL image processor; no torchvision)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from saaf.encode.base import Crop, Encoder, l2_normalise
from saaf.encode.crops import square_crop
from saaf.errors import SaafError

# The LangSplat-equivalent OpenCLIP ViT-B/16 LAION-2B checkpoint in transformers format.
DEFAULT_CLIP_MODEL = "laion/CLIP-ViT-B-16-laion2B-s34B-b88K"
_DTYPES = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16}


def _crop_size(processor) -> int:
    size = getattr(processor, "crop_size", None) or getattr(processor, "size", None) or {}
    if isinstance(size, dict):
        return int(size.get("height") or size.get("shortest_edge") or 224)
    return int(getattr(size, "height", None) or getattr(size, "shortest_edge", None) or 224)


class ClipEncoder(Encoder):
    """CLIP image and text features (dim = the checkpoint's projection size, 512 for ViT-B/16).

    model:      hub id or a local folder with the model, tokenizer and image-processor files.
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
    ) -> None:
        from transformers import CLIPImageProcessorPil, CLIPModel, CLIPTokenizer

        if dtype not in _DTYPES:
            raise SaafError("--dtype", f"unknown dtype '{dtype}'; choose one of {', '.join(_DTYPES)}")
        if batch_size < 1:
            raise SaafError("--batch-size", "must be at least 1")
        self.model_id = str(model)
        self.device = str(device)
        self.dtype = dtype
        self.batch_size = int(batch_size)
        try:
            self.model = CLIPModel.from_pretrained(self.model_id, dtype=_DTYPES[dtype]).to(self.device).eval()
            self.tokenizer = CLIPTokenizer.from_pretrained(self.model_id)
            self.processor = CLIPImageProcessorPil.from_pretrained(self.model_id)
        except (OSError, ValueError) as e:
            where = "a local folder" if Path(self.model_id).is_dir() else "a hub id not in the local cache"
            raise SaafError(
                self.model_id,
                f"cannot load the CLIP checkpoint from {where} ({type(e).__name__}); model weights cannot be "
                "downloaded offline: pass --model with a local folder holding config.json, the weights, "
                "tokenizer and preprocessor files",
            ) from None
        self.dim = int(self.model.config.projection_dim)
        self.input_size = _crop_size(self.processor)

    def options(self) -> dict:
        return {
            "model": self.model_id,
            "device": self.device,
            "dtype": self.dtype,
            "batch_size": self.batch_size,
        }

    def preprocess(self, crops: list[Crop]) -> torch.Tensor:
        """[N, 3, S, S] pixel values of LangSplat-style square crops (S = the model's input size)."""
        squares = [square_crop(c.image, c.mask, self.input_size) for c in crops]
        px = self.processor(images=squares, return_tensors="pt")["pixel_values"]
        return px.to(self.device, _DTYPES[self.dtype])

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
