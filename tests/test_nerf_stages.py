"""A NeRF-synthetic scene (train/ val/ test/ folders and transforms_{train,val,test}.json, Blender's
``r_<k>`` names without extension) through every stage of the offline preset: the split files are the
split of every stage (no train frame dropped, no val or test frame trained on) and a query is answered."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import pytest

from saaf.app.fit import fit
from saaf.app.presets import preset_config
from saaf.app.stages import NAMES
from saaf.features.stage import read_image_features
from saaf.pipeline import Run
from saaf.scene.synth import synthesize

SPLITS = {"train": [0, 1, 3, 4, 6, 8, 9, 11], "val": [2, 7], "test": [5, 10]}


def nerf_synthetic(src: Path, dst: Path) -> Path:
    """``src`` (a transforms.json scene) rewritten in the NeRF-synthetic layout, each split in its own
    folder with its frames renamed r_0, r_1, ... (names repeat across splits, as Blender writes them)."""
    meta = json.loads((src / "transforms.json").read_text())
    top = {k: v for k, v in meta.items() if k != "frames"}
    for split, idx in SPLITS.items():
        (dst / split).mkdir(parents=True)
        frames = []
        for k, i in enumerate(idx):
            fr = meta["frames"][i]
            for key, suffix in (
                ("file_path", ""),
                ("depth_file_path", "_depth"),
                ("instance_mask_path", "_id"),
            ):
                shutil.copy(src / fr[key], dst / split / f"r_{k}{suffix}.png")
            frames.append(
                {
                    "file_path": f"./{split}/r_{k}",  # no extension: the reader adds .png
                    "depth_file_path": f"./{split}/r_{k}_depth.png",
                    "instance_mask_path": f"./{split}/r_{k}_id.png",
                    "transform_matrix": fr["transform_matrix"],
                }
            )
        (dst / f"transforms_{split}.json").write_text(json.dumps({**top, "frames": frames}))
    for name in ("scene.json", "queries.json"):
        shutil.copy(src / name, dst / name)
    return dst


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("nerf")
    src = synthesize(
        tmp / "src",
        seed=0,
        objects=["red_apple", "green_apple", "duck"],
        views=12,
        size=(96, 72),
        supersample=1,
        points=200,
        progress=False,
    )
    scene = nerf_synthetic(src, tmp / "scene")
    cfg = preset_config("offline", fast_mode=True)
    cfg = replace(
        cfg,
        splat=replace(cfg.splat, steps=150, init_points=3000),
        autoencoder=replace(cfg.autoencoder, epochs=60),
        field=replace(cfg.field, steps=80),
    )
    results = fit(scene, tmp / "run", config=cfg)
    return Run.open(tmp / "run"), results


def test_every_stage_ran_on_the_split_files_split(fitted):
    run, results = fitted
    assert [r.name for r in results] == list(NAMES) and not any(r.skipped for r in results)
    scene = run.scene()
    assert scene.source_format == "nerf-synthetic"
    train, test = scene.split()
    n_train, n_val = len(SPLITS["train"]), len(SPLITS["val"])
    # Frames are train, val, test in that order; test_every (8 by default) plays no part.
    assert train == list(range(n_train))
    assert test == list(range(n_train + n_val, len(scene.frames)))
    image = read_image_features(run.require("features"))
    # Every train frame has image features (frames 0 and 8 included: a `frame % test_every` split once
    # dropped them), and no val or test frame does.
    assert set(image["frame_idx"].tolist()) == set(train)


def test_queries_are_answered_on_held_out_views(fitted):
    """Measured on this scene (150 splat steps, 80 field steps): red / green apple IoU 0.77 / 0.82 on the
    two test views, "apple", "fruit" and "food" flagged with both apples among the candidates."""
    from saaf.eval.checks import query_checks
    from saaf.query import LanguageField
    from saaf.tracks import TrackSet

    run, _ = fitted
    lf = LanguageField.load(run)
    test_views = lf.scene.split()[1]
    checks = query_checks(lf, TrackSet.load(run.require("tracks")), test_views, min_pixels=20)
    rows = {r["text"]: r for r in checks["specific"]}
    for text in ("red apple", "green apple"):
        r = rows[text]
        assert not r["flagged"] and r["target_gt"] == r["ids"][0], r
        assert r["views"] >= 1 and r["mean_iou"] > 0.5, r
    apple = next(r for r in checks["ambiguous"] if r["text"] == "apple")
    assert apple["flagged"] and apple["recall"] == 1.0, apple
