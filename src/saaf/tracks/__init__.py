"""Instance tracking with stable ids across views (SaaF §III-A), with camera-aware propagation: the loop
(``loop``), the background surfaces (``surfaces``), the ``tracks/`` artifacts (``trackset``) and the
stage (``stage``)."""

from saaf.tracks.config import TracksConfig
from saaf.tracks.stage import run_tracks, track_scene
from saaf.tracks.trackset import Track, TrackSet

__all__ = ["Track", "TrackSet", "TracksConfig", "run_tracks", "track_scene"]
