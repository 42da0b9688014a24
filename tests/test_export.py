"""``saaf export RUN``: the language field as a 3DGS PLY (the standard properties, per-Gaussian instance,
label_index and code), read back with plyfile; its instances sit where their tracks are, and the
``--colour instance`` variant colours each instance for a plain splat viewer."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from tiny_runs import run_cli, tiny_config, tiny_scene

pytestmark = pytest.mark.timeout(600)


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    from saaf.app.fit import fit
    from saaf.scene.load import SceneSpec

    root = tmp_path_factory.mktemp("export")
    scene = tiny_scene(root / "tiny", 1)
    fit(SceneSpec(scene, test_every=4, downscale=1), root / "run", config=tiny_config())
    return root / "run"


def test_export_reads_back_with_plyfile(run, capsys):
    from plyfile import PlyData

    from saaf.io import read_json, read_torch
    from saaf.splat.gaussians import Gaussians
    from saaf.tracks import TrackSet

    code, out, err = run_cli(["export", str(run)], capsys)
    assert code == 0, err
    ply = run / "export" / "language.ply"
    assert f"-> {ply}" in out
    el = PlyData.read(str(ply))["vertex"]
    names = [p.name for p in el.properties]
    standard = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", *(f"f_rest_{i}" for i in range(45)), "opacity"]
    standard += [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)]
    assert set(standard) <= set(names)
    feats = read_torch(run / "field" / "language.pt")["features"].numpy()
    d = feats.shape[1]
    assert [n for n in names if n.startswith("lang_")] == [f"lang_{k}" for k in range(d)]
    np.testing.assert_array_equal(np.stack([el[f"lang_{k}"] for k in range(d)], 1), feats)

    # The standard part is the splat, unchanged (a splat viewer shows the scene).
    g, back = Gaussians.load(run / "splat"), Gaussians.load(ply)
    for k in ("means", "quats", "scales", "opacities", "sh0", "shN"):
        torch.testing.assert_close(getattr(back, k), getattr(g, k))

    table = read_json(run / "export" / "language.labels.json")
    tracks = TrackSet.load(run / "tracks")
    instance, label_index = np.asarray(el["instance"]), np.asarray(el["label_index"])
    ids = {i["track_id"] for i in table["instances"]}
    assert set(np.unique(instance)) <= ids | {-1}
    header = {
        int(c.split()[2]): c.split(" ", 3)[3]
        for c in PlyData.read(str(ply)).comments
        if c.startswith("saaf label ")
    }
    assert header == dict(enumerate(table["labels"]))
    for inst in table["instances"]:
        mine = instance == inst["track_id"]
        assert inst["gaussians"] == int(mine.sum())
        assert (label_index[mine] == inst["label_index"]).all()
        if inst["label"] is not None:
            assert table["labels"][inst["label_index"]] == inst["label"]
    assert (label_index[instance == -1] == -1).all() and table["unassigned"] == int((instance == -1).sum())

    # Each object instance's Gaussians lie on its track's mask in the track's best frame.
    from saaf.pipeline import Run

    scene = Run.open(run).scene()
    objects = [i for i in table["instances"] if i["kind"] == "object" and i["gaussians"] >= 10]
    assert objects
    for inst in objects:
        t = inst["track_id"]
        f = tracks.track(t).best_frame
        ids_map = tracks.id_map(f)
        cam = scene.frames[f].camera.scaled(ids_map.shape[1] / scene.frames[f].camera.width)
        p = g.means.numpy()[instance == t] @ cam.w2c[:3, :3].T + cam.w2c[:3, 3]
        u = np.floor(cam.fx * p[:, 0] / p[:, 2] + cam.cx).astype(int)
        v = np.floor(cam.fy * p[:, 1] / p[:, 2] + cam.cy).astype(int)
        inside = (u >= 0) & (u < ids_map.shape[1]) & (v >= 0) & (v < ids_map.shape[0]) & (p[:, 2] > 0)
        on = ids_map[v[inside], u[inside]] == t
        assert on.mean() > 0.5, (t, on.mean())


def test_instance_colours_and_bad_options(run, tmp_path, capsys):
    from plyfile import PlyData

    from saaf.io import read_json
    from saaf.splat.sh import rgb_to_sh0

    out = tmp_path / "seg.ply"
    code, _, err = run_cli(["export", str(run), "--out", str(out), "--colour", "instance"], capsys)
    assert code == 0, err
    el = PlyData.read(str(out))["vertex"]
    table = read_json(tmp_path / "seg.labels.json")
    instance = np.asarray(el["instance"])
    dc = np.stack([el[f"f_dc_{c}"] for c in range(3)], 1)
    assert not any(np.asarray(el[f"f_rest_{i}"]).any() for i in range(45))
    for inst in table["instances"]:
        if inst["gaussians"]:
            want = rgb_to_sh0(torch.tensor(inst["rgb"], dtype=torch.float32)).numpy()
            np.testing.assert_allclose(
                dc[instance == inst["track_id"]], np.broadcast_to(want, (inst["gaussians"], 3)), atol=1e-4
            )
    grey = rgb_to_sh0(torch.tensor([0.5, 0.5, 0.5])).numpy()
    np.testing.assert_allclose(
        dc[instance == -1], np.broadcast_to(grey, ((instance == -1).sum(), 3)), atol=1e-6
    )
    rgbs = {tuple(i["rgb"]) for i in table["instances"]}
    assert len(rgbs) == len(table["instances"])  # one colour per instance

    code, _, err = run_cli(["export", str(run), "--out", str(tmp_path / "x.txt")], capsys)
    assert code == 2 and "--out: must name a .ply file" in err
    code, _, err = run_cli(["export", str(tmp_path / "nothing")], capsys)
    assert code == 2 and "run folder not found" in err
    code, _, err = run_cli(["export", str(run), "--field", "field_nope"], capsys)
    assert code == 2 and "field_nope" in err and "has not run yet" in err
