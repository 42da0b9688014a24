"""Encoders: crops, the simulated encoder (ground-truth simulator) and the features stage on a tiny scene."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from saaf.features import Crop, FeaturesConfig, get_encoder, load_encoder_for, run_features
from saaf.features.crops import square_crop
from saaf.io import write_json, write_png
from saaf.pipeline import Run
from saaf.scene.load import SceneSpec

W, H, FRAMES = 64, 48, 10
OBJECTS = [
    {"id": 1, "label": "red apple", "category": "apple", "supercategories": ["fruit", "food"],
     "color": "red", "description": "a shiny red apple", "aabb_world": [[0, 0, 0], [0.08, 0.08, 0.08]]},
    {"id": 2, "label": "green apple", "category": "apple", "supercategories": ["fruit", "food"],
     "color": "green", "description": "a shiny green apple", "aabb_world": [[0.2, 0, 0], [0.28, 0.08, 0.08]]},
    {"id": 3, "label": "blue mug", "category": "mug", "supercategories": ["cup", "kitchenware"],
     "color": "blue", "description": "a blue ceramic coffee mug",
     "aabb_world": [[0, 0.2, 0], [0.09, 0.28, 0.1]]},
    {"id": 4, "label": "wooden table", "category": "table", "supercategories": ["furniture"],
     "color": "brown", "description": "a wooden table top", "kind": "background",
     "aabb_world": [[-0.5, -0.5, -0.05], [0.5, 0.5, 0]]},
]  # fmt: skip
COLOURS = {1: (200, 20, 20), 2: (40, 190, 40), 3: (30, 60, 200), 4: (120, 80, 40)}


def gt_map(f: int) -> np.ndarray:
    """[H, W] instance ids of frame ``f``: the table below, two apples and a mug that move and shrink."""
    yy, xx = np.mgrid[0:H, 0:W]
    m = np.zeros((H, W), np.int32)
    m[30:, :] = 4
    r1 = 9 - 0.6 * f  # the red apple shrinks from view to view: low visibility late in the sequence
    m[(yy - 22) ** 2 + (xx - 14) ** 2 < r1**2] = 1
    m[(yy - 22) ** 2 + (xx - (34 + f)) ** 2 < 49] = 2
    m[14 + f // 3 : 34, 48:60] = 3
    return m


def make_scene(root: Path) -> Path:
    """A tiny scene folder (transforms.json, images, instance maps, scene.json) with ground truth."""
    frames = []
    for f in range(FRAMES):
        m = gt_map(f)
        img = np.full((H, W, 3), 230, np.uint8)
        for i, c in COLOURS.items():
            img[m == i] = c
        write_png(root / "images" / f"frame_{f:03d}.png", img)
        write_png(root / "instance" / f"frame_{f:03d}.png", m.astype(np.uint16))
        c2w = np.eye(4)
        c2w[:3, 3] = [0.1 * f, 0.0, 1.0]
        frames.append(
            {
                "file_path": f"images/frame_{f:03d}.png",
                "instance_mask_path": f"instance/frame_{f:03d}.png",
                "transform_matrix": c2w.tolist(),
            }
        )
    write_json(
        root / "transforms.json",
        {"fl_x": 60.0, "fl_y": 60.0, "cx": W / 2, "cy": H / 2, "w": W, "h": H, "camera_model": "PINHOLE",
         "frames": frames},
    )  # fmt: skip
    write_json(root / "scene.json", {"background_id": 0, "instances": OBJECTS})
    return root


def make_run(
    tmp: Path, track_of_gt: dict[int, int] | None = None, leak: bool = False, test_every: int = 8
) -> Run:
    """A run of the tiny scene whose tracks stage holds the ground-truth maps under other ids.

    ``track_of_gt`` renames GT ids to track ids; ``leak`` merges the mug's pixels into the green apple's
    track in every frame (a leaky mask whose dominant object is still the apple).
    """
    from saaf.tracks import TrackSet

    scene_root = make_scene(tmp / "scene")
    run = Run.create(tmp / "run", SceneSpec(scene_root, test_every=test_every))
    track_of_gt = track_of_gt or {1: 7, 2: 3, 3: 5, 4: 9}

    def build(out: Path, work: Path) -> dict:
        maps = {}
        for f in range(FRAMES):
            g = gt_map(f)
            t = np.zeros_like(g)
            for gid, tid in track_of_gt.items():
                t[g == gid] = tid
            if leak:
                t[(g == 3) & (np.arange(W)[None, :] < 54)] = track_of_gt[2]
            maps[f] = t.astype(np.uint16)
        TrackSet.from_maps(maps, backend="ground-truth").save(out)
        return {}

    run.run_stage("tracks", {"gt": True, "leak": leak}, ["scene"], build)
    return run


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from saaf.scene.load import load_scene

    return load_scene(make_scene(tmp_path_factory.mktemp("enc") / "scene"))


@pytest.fixture(scope="module")
def sim(scene, tmp_path_factory):
    return get_encoder("simulated", scene=scene)


def test_square_crop_blacks_out_pads_and_resizes():
    img = np.full((20, 30, 3), 200, np.uint8)
    mask = np.zeros((20, 30), bool)
    mask[5:9, 10:22] = True  # a 4 x 12 box
    mask[5, 10] = False
    out = square_crop(img, mask)
    assert out.shape == (12, 12, 3)
    # content centred vertically: 4 rows of content start at row (12 - 4) // 2 = 4
    assert out[:4].max() == 0 and out[8:].max() == 0
    assert out[4, 0].max() == 0 and out[4, 1].min() == 200 and out[5:8].min() == 200
    assert square_crop(img, mask, 224).shape == (224, 224, 3)


def test_simulated_is_deterministic_and_normalised(sim, scene):
    m = scene.load_instance(2) == 1
    a = sim.encode_images([Crop(np.zeros((H, W, 3), np.uint8), m, 2)])
    b = sim.encode_images([Crop(np.zeros((H, W, 3), np.uint8), m, 2)])
    np.testing.assert_array_equal(a, b)
    assert a.shape == (1, 384) and abs(float(np.linalg.norm(a)) - 1.0) < 1e-5
    m2 = m.copy()
    m2[np.argwhere(m)[0][0], np.argwhere(m)[0][1]] = False  # another mask: other noise
    c = sim.encode_images([Crop(np.zeros((H, W, 3), np.uint8), m2, 2)])
    assert not np.allclose(a, c) and float(a[0] @ c[0]) > 0.7
    assert sim.simulated and sim.name == "simulated"


def _crop(scene, f, ids):
    return Crop(np.zeros((H, W, 3), np.uint8), np.isin(scene.load_instance(f), ids), f)


def test_simulated_modality_gap_figures(sim, scene):
    """Matching image-text ~0.3, non-matching lower, two views of one object ~0.8-0.9 (defaults)."""
    texts = sim.encode_texts([o["description"] for o in OBJECTS])
    img = {i: sim.encode_images([_crop(scene, f, [i]) for f in (1, 2, 3)]) for i in (1, 2, 3, 4)}
    match = np.mean([img[i] @ texts[i - 1] for i in img])
    other = np.mean([img[i] @ texts[j - 1] for i in img for j in img if j != i])
    views = np.mean([float(img[i][0] @ img[i][1]) for i in img])
    cross = np.mean([float(img[i][0] @ img[j][1]) for i in img for j in img if i != j])
    assert 0.22 < match < 0.4, match
    assert 0.08 < other < match - 0.05, other
    assert 0.78 < views < 0.93, views
    assert cross < views - 0.15, cross


def test_simulated_leaky_mask_mixes_and_small_view_drifts_to_category(sim, scene):
    t = sim.encode_texts(["a shiny red apple", "a blue ceramic coffee mug", "apple"])
    red = sim.encode_images([_crop(scene, 1, [1])])[0]
    both = sim.encode_images([_crop(scene, 1, [1, 3])])[0]
    assert both @ t[1] > red @ t[1] + 0.03  # the leak towards the mug shows in the feature
    vis = sim.visibility(9)[1]
    assert vis < 0.3  # frame 9 shows the red apple at radius 3.6 of 9
    far = sim.encode_images([_crop(scene, 9, [1])])[0]
    # relative to its description, the small view is closer to the category than the best view is
    assert (far @ t[2] - far @ t[0]) > (red @ t[2] - red @ t[0]) + 0.02


def test_simulated_unnamed_background_counts_by_pixel_share(tmp_path):
    """Table as id 0 with no scene.json entry (as other tools write it): a crop of the table with the red
    apple on it is mostly table, so it reads as background, not as the apple (the encoder once dropped
    id-0 pixels and encoded such a crop as the apple alone)."""
    from saaf.scene.load import load_scene

    root = make_scene(tmp_path / "scene")
    write_json(root / "scene.json", {"background_id": 0, "instances": [o for o in OBJECTS if o["id"] != 4]})
    for f in range(FRAMES):
        write_png(
            root / "instance" / f"frame_{f:03d}.png", np.where(gt_map(f) == 4, 0, gt_map(f)).astype(np.uint16)
        )
    bg0 = load_scene(root)
    enc = get_encoder("simulated", scene=bg0)
    g = gt_map(0)
    table = (g == 4) & (np.arange(W)[None, :] < 40)  # 18 x 40 = 720 px of table
    apple = g == 1  # ~250 px
    f_mix, f_table, f_apple = enc.encode_images(
        [Crop(np.zeros((H, W, 3), np.uint8), m, 0) for m in (table | apple, table, apple)]
    )
    assert f_mix @ f_table > 0.8 and f_mix @ f_table > f_mix @ f_apple + 0.2
    t = enc.encode_texts([enc.settings.background_text, "a shiny red apple"])
    assert f_mix @ t[0] > f_apple @ t[0] + 0.1  # measured 0.26 vs 0.04: the surface's text shows


def test_paraphrase_closer_than_unrelated(sim):
    t = sim.encode_texts(
        ["red apple", "crimson apple", "blue mug", "coffee cup", "rubber duck", "yellow duck"]
    )
    assert t[0] @ t[1] > t[0] @ t[2] + 0.2
    assert t[2] @ t[3] > t[2] @ t[0]
    assert t[4] @ t[5] > t[4] @ t[3]


def test_features_stage_writes_artifacts_and_reloads(tmp_path):
    from saaf.labels import LabelsConfig, run_labels

    run = make_run(tmp_path, test_every=4)
    run_labels(run, LabelsConfig(backend="offline"))
    res = run_features(run, FeaturesConfig(encoder="simulated", batch_size=5))
    assert not res.skipped and res.summary["simulated"] is True
    img = np.load(run.path / "features" / "image.npz")
    txt = np.load(run.path / "features" / "text.npz")
    meta = json.loads((run.path / "features" / "features.json").read_text())
    assert meta["encoder"] == "simulated" and meta["simulated"] is True and meta["dim"] == 384
    assert set(img["frame_idx"].tolist()) == {1, 2, 3, 5, 6, 7, 9}  # 0, 4, 8 held out
    assert set(img["track_ids"].tolist()) == {3, 5, 7, 9}
    assert len(img["feats"]) == 7 * 4 and img["feats"].dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(img["feats"], axis=1), 1.0, atol=1e-5)
    labels = json.loads((run.path / "labels" / "labels.json").read_text())
    all_texts = {lab["text"] for i in labels["instances"] for lab in i["labels"]}
    assert set(txt["texts"].tolist()) == all_texts and len(txt["texts"]) == len(txt["feats"])
    # a rebuilt encoder puts texts where the stage put them
    enc = load_encoder_for(run)
    k = 5
    np.testing.assert_allclose(enc.encode_texts([str(txt["texts"][k])])[0], txt["feats"][k], atol=1e-6)
    # rows of one track's image features: its own labels score higher than another track's
    row = int(np.flatnonzero(img["track_ids"] == 7)[0])
    own = [lab["text"] for i in labels["instances"] if i["track_id"] == 7 for lab in i["labels"]]
    mug = [lab["text"] for i in labels["instances"] if i["track_id"] == 5 for lab in i["labels"]]
    idx = {t: n for n, t in enumerate(txt["texts"].tolist())}
    f = img["feats"][row]
    assert f @ txt["feats"][idx["red apple"]] > f @ txt["feats"][idx["blue mug"]]
    assert own and mug
    assert run_features(run, FeaturesConfig(encoder="simulated", batch_size=5)).skipped


def test_features_cli_with_simulated_options(tmp_path):
    from typer.testing import CliRunner

    from saaf.app.cli import app
    from saaf.errors import SaafError
    from saaf.labels import LabelsConfig, run_labels

    run = make_run(tmp_path)
    run_labels(run, LabelsConfig(backend="offline"))
    r = CliRunner().invoke(
        app, ["features", str(run.path), "--encoder", "simulated", "--simulated", "noise", "1.5"]
    )
    assert r.exit_code == 0, r.output
    assert "SIMULATED" in r.output
    meta = json.loads((run.path / "features" / "features.json").read_text())
    assert meta["options"]["noise"] == 1.5 and meta["simulated"] is True
    r = CliRunner().invoke(
        app, ["features", str(run.path), "--encoder", "simulated", "--simulated", "nois", "1"]
    )
    assert isinstance(r.exception, SaafError) and "--sim" in str(r.exception)


class ConstantEncoder:
    """A third encoder for the registry test: every crop and text maps to the same unit vector."""

    name, dim, simulated = "constant", 4, False

    def __init__(self, value: float = 1.0) -> None:
        self.value = value

    def encode_images(self, crops):
        return np.tile(np.float32([1, 0, 0, 0]), (len(crops), 1))

    def encode_texts(self, texts):
        return np.tile(np.float32([1, 0, 0, 0]), (len(texts), 1))

    def options(self) -> dict:
        return {"value": self.value}


def test_a_registered_encoder_runs_the_stage_and_answers_query_texts(tmp_path, monkeypatch):
    """A new encoder is its module plus one registration line: the stage builds it by name, records its
    options, and load_encoder_for rebuilds it; an unknown name lists the registered ones."""
    from saaf.errors import SaafError
    from saaf.features.stage import ENCODERS
    from saaf.labels import LabelsConfig, run_labels
    from saaf.registry import Backend

    monkeypatch.setitem(
        ENCODERS, "constant", Backend(f"{__name__}:ConstantEncoder", lambda cfg: {"value": 2.0})
    )
    run = make_run(tmp_path)
    run_labels(run, LabelsConfig(backend="offline"))
    res = run_features(run, FeaturesConfig(encoder="constant"))
    meta = json.loads((res.dir / "features.json").read_text())
    assert meta["encoder"] == "constant" and meta["options"] == {"value": 2.0}
    assert meta["num_image"] > 0 and meta["dim"] == 4
    again = load_encoder_for(run)
    assert isinstance(again, ConstantEncoder) and again.value == 2.0
    with pytest.raises(SaafError, match="unknown encoder 'nope'; choose one of clip, simulated, constant"):
        FeaturesConfig(encoder="nope")


def test_simulated_settings_are_declared_once_with_their_ranges():
    """The simulator's settings, defaults and ranges live in SimulatedSettings: FeaturesConfig checks
    ``--simulated`` through it and features.json records it as the encoder's options (same keys as ever)."""
    from saaf.errors import SaafError
    from saaf.features.simulated import SimulatedSettings

    assert list(dataclasses.asdict(SimulatedSettings())) == [
        "seed", "text_weight", "gap_weight", "gap_text_share", "visual_weight", "noise", "full_visibility",
        "text_cache", "background_text",
    ]  # fmt: skip
    assert SimulatedSettings.of({"noise": 2, "seed": 3}).noise == 2.0  # one spelling per value
    FeaturesConfig(encoder="simulated", simulated={"gap_text_share": -0.5, "full_visibility": 1.0})
    for bad, where in (
        ({"gap_text_share": 1.5}, "--simulated gap_text_share"),
        ({"full_visibility": 0.0}, "--simulated full_visibility"),
        ({"noise": -1.0}, "--simulated noise"),
        ({"noise": float("nan")}, "--simulated noise"),
        ({"nois": 1.0}, "unknown setting.*nois.*choose from seed"),
    ):
        with pytest.raises(SaafError, match=where):
            FeaturesConfig(encoder="simulated", simulated=bad)


# ---- the shared text cache (saaf.features.text_cache) ----------------------------------------------------


class _FakeMiniLM:
    """Deterministic stand-in for MiniLM (a unit vector seeded by the text), counting its calls."""

    calls = 0

    def encode(self, texts, **_):
        _FakeMiniLM.calls += len(texts)
        seed = int.from_bytes(texts[0].encode("utf-8")[:8].ljust(8, b"\0"), "little")
        return np.random.default_rng(seed).normal(size=(1, 384)).astype(np.float32)


@pytest.fixture
def fake_minilm(monkeypatch):
    from saaf.features import text_cache

    monkeypatch.setattr(text_cache, "_model", lambda: _FakeMiniLM())
    _FakeMiniLM.calls = 0
    return _FakeMiniLM


def _put_many(path: str, prefix: str, n: int, barrier) -> None:
    from saaf.features.text_cache import TextStore

    store = TextStore(path)
    barrier.wait()
    for i in range(n):  # one transaction per text: the two processes interleave row by row
        store.put({f"{prefix}{i}": np.full(384, i, np.float32)})


def test_text_cache_is_one_row_per_text_and_persists_across_processes(tmp_path, fake_minilm):
    import sqlite3

    from saaf.features.text_cache import TextEmbedder

    db = tmp_path / "texts.sqlite"
    a = TextEmbedder(db).embed(["a red apple", "a blue mug", "a red apple"])
    assert a.shape == (3, 384) and np.allclose(a[0], a[2]) and fake_minilm.calls == 2
    assert np.allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-6)
    b = TextEmbedder(db).embed(["a blue mug"])  # a new process's embedder: read from disk, no model
    assert fake_minilm.calls == 2 and np.array_equal(b[0], a[1])
    con = sqlite3.connect(db)
    assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert con.execute("SELECT count(*) FROM text_embedding").fetchone()[0] == 2
    con.close()


def test_text_cache_two_processes_writing_at_once_lose_nothing(tmp_path):
    import multiprocessing

    from saaf.features.text_cache import TextStore

    db = str(tmp_path / "texts.sqlite")
    ctx = multiprocessing.get_context("fork")
    barrier = ctx.Barrier(2)
    procs = [ctx.Process(target=_put_many, args=(db, p, 150, barrier)) for p in ("x", "y")]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
    assert [p.exitcode for p in procs] == [0, 0]
    store = TextStore(db)
    assert len(store) == 300
    got = store.get([f"x{i}" for i in range(150)] + [f"y{i}" for i in range(150)])
    assert len(got) == 300 and float(got["y149"][0]) == 149.0


def test_a_corrupt_text_cache_is_rebuilt_and_queries_still_work(tmp_path, fake_minilm):
    from saaf.features.text_cache import TextEmbedder

    db = tmp_path / "texts.sqlite"
    db.write_bytes(b"this is no database " * 500)
    v = TextEmbedder(db).embed(["a green apple"])
    assert v.shape == (1, 384) and fake_minilm.calls == 1
    assert (tmp_path / "texts.sqlite.corrupt").read_bytes().startswith(b"this is no database")
    again = TextEmbedder(db).embed(["a green apple"])  # the rebuilt store holds it
    assert fake_minilm.calls == 1 and np.array_equal(again, v)
    # corruption inside the pages of a real database (header intact) is found at read time, too
    TextEmbedder(db).embed([f"text {i}" for i in range(200)])
    raw = bytearray(db.read_bytes())
    raw[4096:] = b"\xff" * (len(raw) - 4096)
    db.write_bytes(bytes(raw))
    Path(f"{db}-wal").unlink(missing_ok=True)
    out = TextEmbedder(db)
    assert out.embed(["text 7", "text 8"]).shape == (2, 384)
    assert len(out.store) == 2  # rebuilt: the 200 rows are gone, the two asked for are back


def test_text_cache_is_bounded_least_recently_used_first(tmp_path, fake_minilm):
    from saaf.features.text_cache import TextEmbedder, _key

    db = tmp_path / "texts.sqlite"
    emb = TextEmbedder(db, max_entries=5)
    for i in range(5):
        emb.embed([f"t{i}"])
    TextEmbedder(db, max_entries=5).embed(["t0"])  # t0 read again: now the most recently used
    emb.embed(["t5", "t6"])
    assert len(emb.store) == 5
    kept = {t for t in (f"t{i}" for i in range(7)) if emb.store.get([_key(t)])}
    assert kept == {"t0", "t3", "t4", "t5", "t6"}


def test_the_former_npz_text_cache_is_migrated_once(tmp_path, fake_minilm):
    from saaf.features.text_cache import TextEmbedder, _key
    from saaf.io import write_npz

    vec = np.eye(384, dtype=np.float32)[3]
    write_npz(tmp_path / "minilm_text.npz", **{_key("an old text"): vec})
    emb = TextEmbedder(tmp_path / "minilm_text.npz")  # the old option value names the new store
    assert emb.cache_file == tmp_path / "minilm_text.sqlite"
    assert np.array_equal(emb.embed(["an old text"])[0], vec) and fake_minilm.calls == 0
    assert not (tmp_path / "minilm_text.npz").exists()
