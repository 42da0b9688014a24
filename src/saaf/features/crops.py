"""The masked crops the encoders see; they live in ``saaf.label.crops``, the lowest layer that needs them
(the VLM labeller's collage), and are re-exported here for the encoders."""

from saaf.label.crops import mask_bbox, square_crop

__all__ = ["mask_bbox", "square_crop"]
