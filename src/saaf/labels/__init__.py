"""Text labels per instance at several ambiguity levels: a VLM over the OpenAI API, or offline."""

from saaf.labels.base import (
    LEVELS,
    Label,
    Labeller,
    TrackViews,
    label_texts,
    labels_by_track,
    part_roots,
    read_labels,
)
from saaf.labels.stage import LabelsConfig, get_labeller, run_labels

__all__ = [
    "LEVELS",
    "Label",
    "LabelsConfig",
    "Labeller",
    "TrackViews",
    "get_labeller",
    "label_texts",
    "labels_by_track",
    "part_roots",
    "read_labels",
    "run_labels",
]
