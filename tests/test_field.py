"""The field stage on the small run: artifacts, fit to the targets, skip when unchanged, exact resume."""

from __future__ import annotations

import pytest
import torch

import saaf.field.train as field_train
from saaf.field import FieldConfig, run_field
from saaf.io import read_torch
from saaf.pipeline import Run


def test_field_artifact_and_fit(small_run):
    run = Run.open(small_run)
    state = read_torch(run.stage_dir("field") / "language.pt")
    n = read_torch(run.stage_dir("splat") / "checkpoint.pt")["means"].shape[0]
    assert state["features"].shape[0] == n
    assert state["targets"] == "best-frame"
    assert torch.isfinite(state["features"]).all()
    summary = run.manifest("field")["summary"]
    assert summary["train_cosine"] > 0.9, summary
    # Gaussians that no supervised pixel covers keep their zero start.
    assert (state["features"].norm(dim=1) == 0).any()


def test_resume_after_crash_matches_uninterrupted(small_run, monkeypatch):
    run = Run.open(small_run)
    real = field_train.render_rows
    calls = {"n": 0, "crash_at": None}

    def counting(*a, **kw):
        calls["n"] += 1
        if calls["n"] == calls["crash_at"]:
            raise KeyboardInterrupt
        return real(*a, **kw)

    monkeypatch.setattr(field_train, "render_rows", counting)
    straight = run_field(run, FieldConfig(steps=24, checkpoint_every=8, out_name="field_t_straight"))
    assert not straight.skipped
    renders_straight = calls["n"]
    again = run_field(run, FieldConfig(steps=24, checkpoint_every=8, out_name="field_t_straight"))
    assert again.skipped and calls["n"] == renders_straight

    cfg = FieldConfig(steps=24, checkpoint_every=8, out_name="field_t_resume")
    calls.update(n=0, crash_at=13)  # dies in step 12, after the checkpoint of step 8
    with pytest.raises(KeyboardInterrupt):
        run_field(run, cfg)
    assert (run.work_dir("field_t_resume") / "checkpoint.pt").exists()
    assert not run.stage_dir("field_t_resume").exists()
    calls.update(n=0, crash_at=None)
    run_field(run, cfg)
    assert calls["n"] == renders_straight - 8  # the first 8 steps came from the checkpoint
    a = read_torch(run.stage_dir("field_t_straight") / "language.pt")["features"]
    b = read_torch(run.stage_dir("field_t_resume") / "language.pt")["features"]
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
