"""The masked crops the encoders see; they live in ``saaf.labels.crops``, the lowest layer that needs them
(the VLM labeller's collage), and are re-exported here for the encoders."""

from saaf.labels.crops import mask_bbox, square_crop

__all__ = ["mask_bbox", "square_crop"]
