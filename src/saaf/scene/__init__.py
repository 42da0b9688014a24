"""Scene folders (transforms.json, NeRF-synthetic, COLMAP), cameras, and synthetic scenes."""

from saaf.scene.camera import Camera
from saaf.scene.scene import Frame, Instance, Query, Scene

__all__ = ["Camera", "Frame", "Instance", "Query", "Scene"]
