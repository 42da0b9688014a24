"""saaf: ambiguity-aware object retrieval in reconstructed 3D scenes (the SaaF method)."""

__version__ = "0.1.0"
