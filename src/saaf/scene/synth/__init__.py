"""Synthetic table-top scenes with ground truth (pybullet physics and CPU rendering).

``synthesize(out_dir, SynthConfig(seed=0, ...))`` or ``synthesize(out_dir, seed=0, views=24, ...)``
writes a scene folder in the docs/SCENE_FORMAT.md layout; ``builtin_scene()`` returns the cached built-in
scene used by the demo and tests. The objects are the rows of ``catalogue.json`` (``CATALOGUE``).
"""

from saaf.scene.synth.catalogue import BUILTIN_OBJECTS, CATALOGUE, ObjectSpec
from saaf.scene.synth.config import SynthConfig
from saaf.scene.synth.generate import builtin_scene, synthesize

__all__ = ["BUILTIN_OBJECTS", "CATALOGUE", "ObjectSpec", "SynthConfig", "builtin_scene", "synthesize"]
