"""Shared test setup: one thread, offline hub, and the small synthetic scene built once per session."""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

torch.set_num_threads(1)


import pytest  # noqa: E402


@pytest.fixture(scope="session")
def small_scene():
    """Path of the built-in synthetic scene (7 objects, 24 views, 320x240), built once and cached."""
    from saaf.scene.synth import builtin_scene

    return builtin_scene()


@pytest.fixture(scope="session")
def small_run(small_scene, tmp_path_factory):
    """Path of a run folder with every stage of ``saaf fit --fast`` (offline preset) on ``small_scene``,
    fitted once per session. Tests may add stages (eval, baselines) but should not change existing ones."""
    from saaf.app.fit import fit

    out = tmp_path_factory.mktemp("small_run") / "run"
    fit(small_scene, out, preset="offline", fast=True)
    return out
