"""Readers and writers of scene-folder formats; each returns the uniform ``saaf.scene.Scene``."""
