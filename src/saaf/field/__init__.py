"""The language field: a d-dimensional feature per Gaussian of the frozen splat (the paper's best-frame
embedding), trained so that rendered feature maps match the codes of the tracked instances."""

from saaf.field.stage import run_field
from saaf.field.train import FieldConfig, load_splat, render_features

__all__ = ["FieldConfig", "load_splat", "render_features", "run_field"]
