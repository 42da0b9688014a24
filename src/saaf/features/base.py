"""The encoder interface shared by every backend: images (masked crops) and texts into one space."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from saaf.arrays import l2_normalise

__all__ = ["Crop", "Encoder", "l2_normalise"]


@dataclass
class Crop:
    """One instance in one view.

    image:       [H, W, 3] uint8 RGB of the whole frame.
    mask:        [H, W] bool, the instance's pixels.
    frame_index: scene frame index the image came from (the simulated encoder reads ground truth by it).
    """

    image: np.ndarray
    mask: np.ndarray
    frame_index: int


class Encoder(ABC):
    """Maps masked crops and texts into one L2-normalised ``dim``-dimensional space."""

    name: str = ""
    dim: int = 0
    simulated: bool = False

    @abstractmethod
    def encode_images(self, crops: list[Crop]) -> np.ndarray:
        """[N, D] float32 L2-normalised features of ``N`` crops."""

    @abstractmethod
    def encode_texts(self, texts: list[str]) -> np.ndarray:
        """[M, D] float32 L2-normalised features of ``M`` texts."""

    def options(self) -> dict:
        """JSON-serialisable options that rebuild this encoder with ``get_encoder(name, **options)``."""
        return {}
