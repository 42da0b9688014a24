"""The pipeline's stages in order: the one table that ``saaf fit``'s order, the presets' config tree, the
prerequisites, the fleet's progress and the stage commands are built from. It sits at the app layer, the
one that may import every stage package; each stage describes itself in ``saaf.<stage>.stage.STAGE``."""

from __future__ import annotations

from saaf.autoencoder.stage import STAGE as AUTOENCODER
from saaf.calibration.stage import STAGE as CALIBRATION
from saaf.errors import SaafError
from saaf.features.stage import STAGE as FEATURES
from saaf.field.stage import STAGE as FIELD
from saaf.labels.stage import STAGE as LABELS
from saaf.pipeline import Stage
from saaf.splat.stage import STAGE as SPLAT
from saaf.tracks.stage import STAGE as TRACKS

STAGES: tuple[Stage, ...] = (SPLAT, TRACKS, LABELS, FEATURES, AUTOENCODER, CALIBRATION, FIELD)
NAMES: tuple[str, ...] = tuple(s.name for s in STAGES)
BY_NAME: dict[str, Stage] = {s.name: s for s in STAGES}
# Commands renamed when each stage got one name: the old name runs the new command after a note.
RENAMED = {"track": "tracks", "label": "labels"}

for _k, _s in enumerate(STAGES):  # a stage reads only stages before it: the order is the pipeline's
    assert all(u == "scene" or NAMES.index(u) < _k for u in _s.upstream), _s.name


def stage(name: str) -> Stage:
    """The stage called ``name``, else a SaafError listing the stages."""
    if name not in BY_NAME:
        raise SaafError(name, f"unknown stage; stages are {', '.join(NAMES)}")
    return BY_NAME[name]
