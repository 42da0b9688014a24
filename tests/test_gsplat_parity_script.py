"""benchmarks/gsplat_parity.py's NeRF fit (lego on a GPU), run on the CPU on the built-in scene at a
quarter of its size for a few steps: the prepared script's fit path works before a GPU ever runs it."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch

from saaf.scene.synth import builtin_scene

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "gsplat_parity.py"


def load_script():
    spec = importlib.util.spec_from_file_location("gsplat_parity", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_nerf_fit_writes_a_curve_of_held_out_psnr(capsys):
    torch.set_num_threads(1)
    script = load_script()
    row = script.fit_nerf(builtin_scene(), 80, steps=6, device="cpu", probe_every=3)
    assert row["size"] == 80 and row["steps"] == 6 and row["sh_degree"] == 3
    assert [p["step"] for p in row["curve"]] == [3, 6]
    assert all(p["psnr"] > 5 for p in row["curve"])
    assert row["fit_s"] <= row["wall_s"]
    assert '"size": 80' in capsys.readouterr().out  # each probe is printed as it comes


def test_nerf_size_that_does_not_divide_the_images_is_refused():
    with pytest.raises(SystemExit, match="do not scale to 77"):
        load_script().fit_nerf(builtin_scene(), 77, steps=2, device="cpu")
