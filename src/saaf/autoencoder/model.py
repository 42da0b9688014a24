"""The SaaF autoencoder: a small fully connected encoder to a d-dimensional code and a decoder back.

Encoder ``D -> 256 -> 128 -> 64 -> 32 -> d`` and decoder ``d -> 16 -> 32 -> 64 -> 128 -> 256 -> 256 -> D``,
BatchNorm + ReLU after every hidden layer and nothing on the code or the output: SaaF's ambiguity test reads
the code's norm, which a normalisation would erase. The LangSplat-style baseline sets ``normalize_code`` so
its codes lie on the unit sphere, as LangSplat's autoencoder does.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

ENCODER_HIDDEN = (256, 128, 64, 32)
DECODER_HIDDEN = (16, 32, 64, 128, 256, 256)


@dataclass
class ModelConfig:
    """Architecture of the autoencoder (stored next to its weights)."""

    in_dim: int = 512  # feature dimension D (512 for CLIP ViT-B/16, 384 for the simulated encoder)
    code_dim: int = 3  # d; the paper uses 3
    encoder_hidden: tuple[int, ...] = ENCODER_HIDDEN
    decoder_hidden: tuple[int, ...] = DECODER_HIDDEN
    normalize_code: bool = False  # True only for the LangSplat-style baseline

    def to_dict(self) -> dict:
        d = asdict(self)
        d["encoder_hidden"] = list(self.encoder_hidden)
        d["decoder_hidden"] = list(self.decoder_hidden)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        return cls(
            in_dim=int(d["in_dim"]),
            code_dim=int(d["code_dim"]),
            encoder_hidden=tuple(d.get("encoder_hidden", ENCODER_HIDDEN)),
            decoder_hidden=tuple(d.get("decoder_hidden", DECODER_HIDDEN)),
            normalize_code=bool(d.get("normalize_code", False)),
        )


def _mlp(dims: list[int]) -> nn.Sequential:
    """Linear layers through ``dims``; BatchNorm + ReLU after each but the last."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
        layers.append(nn.Linear(a, b))
        if i < len(dims) - 2:
            layers += [nn.BatchNorm1d(b), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class Autoencoder(nn.Module):
    """Features ``[N, D]`` -> codes ``[N, d]`` -> reconstructions ``[N, D]``."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = _mlp([config.in_dim, *config.encoder_hidden, config.code_dim])
        self.decoder = _mlp([config.code_dim, *config.decoder_hidden, config.in_dim])

    def encode(self, feats: torch.Tensor) -> torch.Tensor:
        """``feats [N, D]`` -> ``codes [N, d]`` (unit length only when ``normalize_code``)."""
        z = self.encoder(feats)
        if self.config.normalize_code:
            z = nn.functional.normalize(z, dim=-1)
        return z

    def decode(self, codes: torch.Tensor) -> torch.Tensor:
        """``codes [N, d]`` -> reconstructed features ``[N, D]`` (not normalised)."""
        return self.decoder(codes)

    def forward(self, feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        z = self.encode(feats)
        return z, self.decode(z)
