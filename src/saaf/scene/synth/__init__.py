"""Synthetic table-top scenes with ground truth (pybullet physics and CPU rendering).

``synthesize(out_dir, seed=0, objects=None, views=24, size=(320, 240))`` writes a scene folder in the
docs/SCENE_FORMAT.md layout; ``builtin_scene()`` returns the cached built-in scene used by the demo and tests.
"""

from saaf.scene.synth.catalogue import BUILTIN_OBJECTS, CATALOGUE, ObjectSpec
from saaf.scene.synth.generate import builtin_scene, synthesize

__all__ = ["BUILTIN_OBJECTS", "CATALOGUE", "ObjectSpec", "builtin_scene", "synthesize"]
