"""Splats in and out in the standard 3DGS PLY layout: the default ``RUN/splat/gaussians.ply`` reads with a
reference INRIA-style loader, and a PLY written by another tool (here a hand-written INRIA-layout writer:
shuffled property order, ascii or big-endian binary, SH degree 1 or 3) runs through ``saaf fit
--splat.from`` to a query, is checked against the scene's cameras, and when written in another frame
(y/z flipped, nerfstudio's normalised one) is refused with the frame named, then imported with it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from tiny_runs import run_cli, tiny_scene

pytestmark = pytest.mark.timeout(600)

# The tiny fit (tests/tiny_runs.py) as options of saaf fit.
TINY = ["--fast", "--test-every", "4", "--downscale", "1", "--splat.steps", "40",
        "--splat.init-points", "600", "--splat.strategy.max-gaussians", "1200", "--tracks.min-frames", "2",
        "--autoencoder.epochs", "10", "--field.steps", "40"]  # fmt: skip
SCENE_OPTIONS = ["--test-every", "4", "--downscale", "1"]


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    return tiny_scene(tmp_path_factory.mktemp("scene") / "tiny", 1)


@pytest.fixture(scope="module")
def fitted(scene, tmp_path_factory) -> Path:
    """A tiny run fitted by saaf itself: the source of the 'foreign' splats."""
    from saaf.app.fit import fit
    from saaf.scene.load import SceneSpec
    from tiny_runs import tiny_config

    out = tmp_path_factory.mktemp("runs") / "own"
    fit(SceneSpec(scene, test_every=4, downscale=1), out, config=tiny_config())
    return out


# ---- a foreign tool's writer and a reference loader, written from the INRIA layout, not from saaf's ----
def _inria_columns(g) -> dict[str, np.ndarray]:
    """INRIA gaussian_model.py ``save_ply``'s columns: features_rest [N, K, 3] stored channel-major."""
    n = len(g)
    cols = {k: g.means[:, i].numpy() for i, k in enumerate("xyz")}
    cols.update({f"n{k}": np.zeros(n, np.float32) for k in "xyz"})
    cols.update({f"f_dc_{c}": g.sh0[:, 0, c].numpy() for c in range(3)})
    rest = g.shN.transpose(1, 2).reshape(n, -1).numpy()
    cols.update({f"f_rest_{i}": rest[:, i] for i in range(rest.shape[1])})
    cols["opacity"] = g.opacities.numpy()
    cols.update({f"scale_{i}": g.scales[:, i].numpy() for i in range(3)})
    cols.update({f"rot_{i}": g.quats[:, i].numpy() for i in range(4)})
    return cols


def write_foreign_ply(path: Path, g, fmt: str, seed: int = 0) -> None:
    """A 3DGS PLY as another tool writes it: the INRIA properties in a shuffled order, in ``fmt``
    ("ascii", "binary_little_endian" or "binary_big_endian"), with no saaf comments; written by hand
    (header, then rows)."""
    cols = _inria_columns(g)
    names = list(cols)
    np.random.default_rng(seed).shuffle(names)
    n = len(g)
    header = ["ply", f"format {fmt} 1.0", "comment written by a foreign tool", f"element vertex {n}"]
    header += [f"property float {k}" for k in names] + ["end_header"]
    data = np.stack([np.asarray(cols[k], np.float32) for k in names], axis=1)
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        if fmt == "ascii":
            for row in data:
                f.write((" ".join(repr(float(x)) for x in row) + "\n").encode("ascii"))
        else:
            f.write(data.astype(">f4" if fmt == "binary_big_endian" else "<f4").tobytes())


def inria_load_ply(path: Path) -> dict[str, np.ndarray]:
    """INRIA gaussian_model.py ``load_ply``: every property read by name, f_rest sorted by index and
    reshaped [N, 3, K] (channel-major), max_sh_degree 3 asserting 45 f_rest."""
    from plyfile import PlyData

    el = PlyData.read(str(path)).elements[0]
    xyz = np.stack([np.asarray(el[k]) for k in ("x", "y", "z")], axis=1)
    opacities = np.asarray(el["opacity"])[..., None]
    dc = np.stack([np.asarray(el[f"f_dc_{i}"]) for i in range(3)], axis=1)[:, :, None]
    extra = sorted((p.name for p in el.properties if p.name.startswith("f_rest_")), key=lambda x: int(x[7:]))
    assert len(extra) == 3 * (3 + 1) ** 2 - 3
    rest = np.stack([np.asarray(el[k]) for k in extra], axis=1).reshape(len(xyz), 3, -1)
    scale = sorted((p.name for p in el.properties if p.name.startswith("scale_")), key=lambda x: int(x[6:]))
    rot = sorted((p.name for p in el.properties if p.name.startswith("rot")), key=lambda x: int(x[4:]))
    return {
        "xyz": xyz,
        "features_dc": dc.transpose(0, 2, 1),  # [N, 1, 3]
        "features_rest": rest.transpose(0, 2, 1),  # [N, 15, 3]
        "opacity": opacities,
        "scaling": np.stack([np.asarray(el[k]) for k in scale], axis=1),
        "rotation": np.stack([np.asarray(el[k]) for k in rot], axis=1),
    }


def test_default_ply_loads_with_a_reference_inria_loader(fitted):
    from saaf.splat.gaussians import Gaussians

    ref = inria_load_ply(fitted / "splat" / "gaussians.ply")
    g = Gaussians.load(fitted / "splat")  # checkpoint.pt
    np.testing.assert_array_equal(ref["xyz"], g.means.numpy())
    np.testing.assert_array_equal(ref["features_dc"], g.sh0.numpy())
    K = g.shN.shape[1]
    np.testing.assert_array_equal(ref["features_rest"][:, :K], g.shN.numpy())
    assert not ref["features_rest"][:, K:].any()  # the degrees not fitted are zeros
    np.testing.assert_array_equal(ref["opacity"][:, 0], g.opacities.numpy())
    np.testing.assert_array_equal(ref["scaling"], g.scales.numpy())
    np.testing.assert_array_equal(ref["rotation"], g.quats.numpy())


def with_sh(g, degree: int, seed: int = 0):
    """``g`` with random view-dependent colour of ``degree`` (a foreign splat is rarely degree 0)."""
    from saaf.splat.gaussians import Gaussians

    gen = torch.Generator().manual_seed(seed)
    shN = torch.randn(len(g), (degree + 1) ** 2 - 1, 3, generator=gen) * 0.15
    return Gaussians(g.means, g.quats, g.scales, g.opacities, g.sh0, shN, sh_degree=degree)


def test_foreign_ascii_ply_runs_through_fit_to_a_query(fitted, scene, tmp_path, capsys):
    """An ascii PLY of SH degree 1 in a shuffled property order: ``saaf fit --splat.from`` imports it
    (held-out PSNR printed, as good as the fitted splat it came from), then every stage runs to a query."""
    from saaf.io import read_json
    from saaf.splat.gaussians import Gaussians

    own = read_json(fitted / "splat" / "metrics.json")
    g = with_sh(Gaussians.load(fitted / "splat"), 1)
    ply = tmp_path / "from_elsewhere.ply"
    write_foreign_ply(ply, g, "ascii")
    out = tmp_path / "run"
    code, stdout, err = run_cli(
        ["fit", str(scene), "--out", str(out), *TINY, "--splat.from", str(ply)], capsys
    )
    assert code == 0, err
    m = read_json(out / "splat" / "metrics.json")
    assert m["source"] == str(ply.resolve()) and m["frame"] == "scene" and m["steps"] == 0
    assert m["n_gaussians"] == len(g) and m["sh_degree"] == 1
    assert abs(m["test_psnr"] - own["test_psnr"]) < 1.5  # the same Gaussians, plus some view-dependence
    back = Gaussians.load(out / "splat")
    torch.testing.assert_close(back.shN, g.shN)
    torch.testing.assert_close(back.means, g.means)
    assert back.background == Gaussians.load(fitted / "splat").background  # the scene's, not black
    # The query finds the duck where the run fitted by saaf finds it.
    answers = []
    for r in (fitted, out):
        code, stdout, err = run_cli(["query", str(r), "duck", "--json"], capsys)
        assert code == 0, err
        answers.append(json.loads(stdout))
    own_answer, answer = answers
    assert answer["kind"] == "answer" and "duck" in answer["candidates"][0]["label"]
    assert answer["num_gaussians"] > 0
    lo, hi = np.asarray(own_answer["box"]) + [[-0.02], [0.02]]
    assert ((lo <= answer["centroid"]) & (answer["centroid"] <= hi)).all(), (answer["centroid"], lo, hi)
    # The digest holds the file's contents: the same file again skips, another file reruns.
    code, stdout, err = run_cli(
        ["splat", str(scene), "--out", str(out), *SCENE_OPTIONS, "--from", str(ply)], capsys
    )
    assert code == 0 and "unchanged, skipped" in stdout, err


def flip_yz(g):
    """``g`` written in a frame with y and z negated (a 180 degree turn about x), done from first
    principles: means and rotations turn, and each SH coefficient whose basis function is odd in (y, z)
    changes sign (saaf.splat.sh's order: y z x | xy yz zz xz xx-yy | y.. xyz y.. z.. x.. z.. x..)."""
    from saaf.splat.gaussians import Gaussians

    means = g.means * torch.tensor([1.0, -1.0, -1.0])
    w, x, y, z = g.quats.unbind(1)
    quats = torch.stack([-x, w, -z, y], dim=1)  # (0, 1, 0, 0) * q
    signs = torch.tensor([-1, -1, 1, -1, 1, 1, -1, 1, -1, 1, -1, -1, 1, -1, 1], dtype=torch.float32)
    shN = g.shN * signs[: g.shN.shape[1], None]
    return Gaussians(means, quats, g.scales, g.opacities, g.sh0, shN, sh_degree=g.sh_degree)


def test_a_ply_in_another_frame_is_named_then_imported_with_it(fitted, scene, tmp_path, capsys):
    """A big-endian binary PLY of SH degree 3 written with y and z flipped: the splat stage refuses it
    naming the frame, and with ``--from-frame flip-yz`` renders as the splat it came from."""
    from saaf.scene.load import SceneSpec
    from saaf.splat.fit import load_views
    from saaf.splat.gaussians import Gaussians

    g = with_sh(Gaussians.load(fitted / "splat"), 3, seed=1)
    ply = tmp_path / "flipped.ply"
    write_foreign_ply(ply, flip_yz(g), "binary_big_endian", seed=3)
    out = tmp_path / "run"
    code, stdout, err = run_cli(
        ["splat", str(scene), "--out", str(out), *SCENE_OPTIONS, "--from", str(ply)], capsys
    )
    assert code == 2
    assert f"error: {ply}: the PLY looks like it is in a frame with y and z flipped" in err
    assert "--from-frame flip-yz" in err and not out.exists()  # a refused splat leaves no run folder
    code, _, err = run_cli(
        ["fit", str(scene), "--out", str(out), *SCENE_OPTIONS, "--splat.from", str(ply)], capsys
    )
    assert code == 2 and "flip-yz" in err and not out.exists()  # nor does 'saaf fit' refused at its splat
    code, stdout, err = run_cli(
        [
            "splat",
            str(scene),
            "--out",
            str(out),
            *SCENE_OPTIONS,
            "--from",
            str(ply),
            "--from-frame",
            "flip-yz",
        ],
        capsys,
    )
    assert code == 0, err
    assert "held-out PSNR" in stdout and "(frame flip-yz)" in stdout
    back = Gaussians.load(out / "splat")
    s = SceneSpec(scene, test_every=4, downscale=1).load()
    view = load_views(s, s.split()[1][:1], 1)[0]
    a = back.render(view.camera, background=(1.0, 1.0, 1.0))["rgb"]
    b = g.render(view.camera, background=(1.0, 1.0, 1.0))["rgb"]
    assert float((a - b).abs().max()) < 2e-3  # SH bands turned with the Gaussians


def test_nerfstudio_frame_is_named_and_is_nerfstudios(fitted, scene, tmp_path, capsys):
    """nerfstudio's dataparser frame as computed from the scene's cameras (centred on the cameras, their
    mean up along +z, inside the unit cube), and a splat written in it is named as such."""
    from saaf.scene.load import SceneSpec
    from saaf.splat.frames import frame, to_scene
    from saaf.splat.gaussians import Gaussians

    s = SceneSpec(scene, test_every=4, downscale=1).load()
    fr = frame("nerfstudio", s)
    M = fr.matrix()
    c2w = np.stack([f.camera.c2w_gl for f in s.frames])
    centres = c2w[:, :3, 3] @ M[:3, :3].T + M[:3, 3]
    np.testing.assert_allclose(centres.mean(0), 0, atol=1e-9)
    assert abs(np.abs(centres).max() - 1) < 1e-9
    up = (fr.rotation @ c2w[:, :3, 1].mean(0)) / np.linalg.norm(c2w[:, :3, 1].mean(0))
    np.testing.assert_allclose(up, [0, 0, 1], atol=1e-9)

    g = Gaussians.load(fitted / "splat")
    # Written in nerfstudio's frame: the inverse of bringing a nerfstudio splat into the scene.
    inv = type(fr)("x", "", 1 / fr.scale, fr.rotation.T, -fr.rotation.T @ fr.translation / fr.scale)
    ply = tmp_path / "ns.ply"
    write_foreign_ply(ply, to_scene(g, inv), "binary_little_endian")  # as INRIA's save_ply writes
    code, _, err = run_cli(
        ["splat", str(scene), "--out", str(tmp_path / "r"), *SCENE_OPTIONS, "--from", str(ply)], capsys
    )
    assert code == 2 and "nerfstudio's dataparser frame" in err and "--from-frame nerfstudio " in err


def test_a_splat_of_something_else_is_refused(scene, tmp_path, capsys):
    """Gaussians far from anything the cameras see: one error saying how little of it is in view."""
    from saaf.splat.gaussians import Gaussians

    n = 500
    gen = torch.Generator().manual_seed(0)
    g = Gaussians(
        means=torch.randn(n, 3, generator=gen) + torch.tensor([40.0, -60.0, 25.0]),
        quats=torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1), scales=torch.full((n, 3), -3.0),
        opacities=torch.zeros(n), sh0=torch.rand(n, 1, 3, generator=gen), shN=torch.zeros(n, 0, 3),
    )  # fmt: skip
    ply = tmp_path / "elsewhere.ply"
    write_foreign_ply(ply, g, "ascii")
    (tmp_path / "r").mkdir()  # an empty folder given as the run stays, empty
    code, _, err = run_cli(
        ["splat", str(scene), "--out", str(tmp_path / "r"), *SCENE_OPTIONS, "--from", str(ply)], capsys
    )
    assert code == 2
    assert "does not fit the scene's cameras in any known frame" in err and "% of its Gaussians" in err
    assert list((tmp_path / "r").iterdir()) == []


def test_bad_from_options_are_refused_before_the_run(scene, tmp_path, capsys):
    out = tmp_path / "r"
    code, _, err = run_cli(
        ["splat", str(scene), "--out", str(out), "--from", str(tmp_path / "no.ply")], capsys
    )
    assert code == 2 and "--from" in err and "PLY file not found" in err and not out.exists()
    code, _, err = run_cli(["fit", str(scene), "--out", str(out), "--splat.from-frame", "y-up"], capsys)
    assert code == 2 and "--splat.from-frame: applies to a --from PLY only" in err and not out.exists()
    code, _, err = run_cli(["splat", str(scene), "--out", str(out), "--from-frame", "sideways"], capsys)
    assert code == 2 and "unknown frame 'sideways'" in err


def test_a_turned_splat_renders_the_same_from_the_turned_cameras(fitted):
    """``to_scene`` with a general rotation and offset (not a sign flip): the Gaussians brought back from
    the frame, seen from the cameras brought back alike, render what they rendered before (view-dependent
    colour of degree 3 included: the SH bands turn with them). A scale is left out here: it moves camera
    depths across the rasterizer's near plane (the nerfstudio test renders a scaled frame)."""
    from scipy.spatial.transform import Rotation

    from saaf.pipeline import Run
    from saaf.scene.camera import Camera
    from saaf.splat.frames import Frame, to_scene
    from saaf.splat.gaussians import Gaussians

    g = with_sh(Gaussians.load(fitted / "splat"), 3, seed=2)
    g.background = (1.0, 1.0, 1.0)
    R = Rotation.from_rotvec([0.4, -0.9, 0.3]).as_matrix()
    fr = Frame("test", "", 1.0, R, np.array([0.3, -0.2, 0.5]))  # x_g = R x_back + t
    back = to_scene(g, fr)
    S = fr.matrix()
    for f in Run.open(fitted).scene().frames[:3]:
        c = f.camera
        # A point x of ``back`` is where the camera sees S x.
        a = back.render(Camera(K=c.K, w2c=c.w2c @ S, width=c.width, height=c.height))["rgb"]
        b = g.render(c)["rgb"]
        assert float((a - b).abs().max()) < 2e-3
