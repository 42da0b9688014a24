"""Instance tracking with stable ids across views (SaaF §III-A), with camera-aware propagation."""

from saaf.tracks.tracker import Track, TrackConfig, TrackSet, run_track, track_scene

__all__ = ["Track", "TrackConfig", "TrackSet", "run_track", "track_scene"]
