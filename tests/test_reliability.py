"""The error contract, case by case: every bad input to the CLI exits 2 with exactly one ``error:`` line
(no traceback, no ``note:`` before it) and leaves every file of the scene and the run as it was.

Cases cover each category (missing, empty, truncated, wrong size, NaN/Inf, wrong type, non-UTF-8, huge)
and every case of issue 12. The CLI runs in this process (``saaf.app.cli.main`` with ``sys.argv`` set),
on a tiny synthetic scene and one small run fitted once for the module; a case that corrupts something
corrupts a copy.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import shutil
import socket
import struct
import sys
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch

from saaf.errors import SaafError

pytestmark = pytest.mark.timeout(300)


# ---- the module's scene and run ---------------------------------------------------------------------
def _shrunk(cfg, **changes):
    """``cfg`` with those of ``changes`` that it has (configs gain and lose fields as stages evolve)."""
    names = {f.name for f in dataclasses.fields(cfg)}
    return dataclasses.replace(cfg, **{k: v for k, v in changes.items() if k in names})


@pytest.fixture(scope="module")
def prepared(tmp_path_factory) -> tuple[Path, Path]:
    """(scene, run): 3 objects (two apples: an ambiguous query exists), 8 views of 64x48, all stages."""
    from saaf.app.fit import fit
    from saaf.app.presets import preset_config
    from saaf.scene.synth.generate import synthesize

    root = tmp_path_factory.mktemp("reliability")
    scene = synthesize(
        root / "scene", seed=5, objects=["red_apple", "green_apple", "duck"], views=8, size=(64, 48),
        supersample=1, points=800, progress=False,
    )  # fmt: skip
    cfg = preset_config("offline", fast_mode=True)
    held = {"test_every": 4}
    cfg = dataclasses.replace(
        cfg,
        splat=_shrunk(cfg.splat, steps=40, init_points=600, max_gaussians=1200, refine_start=1000,
                      downscale_factor=1, **held),
        tracks=_shrunk(cfg.tracks, min_frames=2, **held),
        labels=_shrunk(cfg.labels, **held),
        features=_shrunk(cfg.features, **held),
        autoencoder=_shrunk(cfg.autoencoder, epochs=10, **held),
        field=_shrunk(cfg.field, steps=20, **held),
    )  # fmt: skip
    target = scene
    try:  # a run may record how it reads its scene (split and resolution) in a SceneSpec
        from saaf.scene.load import SceneSpec

        target = _shrunk(SceneSpec(scene), test_every=4, downscale=1)
    except ImportError:
        pass
    fit(target, root / "run", config=cfg)
    return scene, root / "run"


def tree_hashes(*roots: Path) -> dict[str, str]:
    out = {}
    for root in roots:
        for p in sorted(Path(root).rglob("*")):
            if p.is_file():
                out[str(p)] = hashlib.sha1(p.read_bytes()).hexdigest()
    return out


def run_cli(args: list[str], capsys) -> tuple[int, str, str]:
    """``saaf ARGS`` in this process: (exit code, stdout, stderr)."""
    from saaf.app.cli import main

    capsys.readouterr()
    old = sys.argv
    sys.argv = ["saaf", *args]
    try:
        main()
        code = 0
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    finally:
        sys.argv = old
    out, err = capsys.readouterr()
    return code, out, err


# ---- helpers that corrupt copies ---------------------------------------------------------------------
@dataclass
class Ctx:
    scene: Path
    run: Path
    tmp: Path

    def scene_copy(self) -> Path:
        dst = self.tmp / "scene"
        shutil.copytree(self.scene, dst)
        return dst

    def colmap_copy(self, binary: bool = False) -> Path:
        """A copy whose cameras come from COLMAP (transforms.json removed), binary if asked."""
        from saaf.scene.formats.colmap import read_model, write_model

        s = self.scene_copy()
        (s / "transforms.json").unlink()
        if binary:
            sparse = s / "sparse" / "0"
            model = read_model(sparse)
            for f in sparse.iterdir():
                f.unlink()
            write_model(model, sparse, binary=True)
        return s

    def run_copy(self) -> Path:
        dst = self.tmp / "run"
        shutil.copytree(self.run, dst)
        return dst


def truncate(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def garble(path: Path) -> None:
    """Same size, different bytes in the middle (a size check alone cannot see it)."""
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 64] = bytes((b ^ 0x5A) for b in data[mid : mid + 64])
    path.write_bytes(bytes(data))


def png_header_only(path: Path, width: int, height: int) -> None:
    """A PNG whose header claims width x height and holds no pixel data (a decompression bomb's shape)."""

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IEND", b""))


def edit_json(path: Path, fn: Callable) -> None:
    path.write_text(json.dumps(fn(json.loads(path.read_text()))))


def first_image(scene: Path) -> Path:
    return sorted((scene / "images").glob("*.png"))[0]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _images_txt_edit(fn: Callable[[list[str]], list[str]]) -> Callable[[Ctx], list[str]]:
    def make(c: Ctx) -> list[str]:
        s = c.colmap_copy()
        p = s / "sparse" / "0" / "images.txt"
        lines = p.read_text().splitlines()
        k = next(i for i, ln in enumerate(lines) if ln and not ln.startswith("#"))
        lines[k] = " ".join(fn(lines[k].split()))
        p.write_text("\n".join(lines) + "\n")
        return ["scene", "info", str(s)]

    return make


def _points_txt(line: str) -> Callable[[Ctx], list[str]]:
    def make(c: Ctx) -> list[str]:
        s = c.scene_copy()  # transforms.json gives the cameras, COLMAP the points: both are read
        (s / "sparse" / "0" / "points3D.txt").write_text(line + "\n")
        return ["scene", "info", str(s)]

    return make


def _bin_count(name: str, count: int) -> Callable[[Ctx], list[str]]:
    def make(c: Ctx) -> list[str]:
        s = c.colmap_copy(binary=True)
        p = s / "sparse" / "0" / name
        p.write_bytes(struct.pack("<Q", count) + p.read_bytes()[8:])
        return ["scene", "info", str(s)]

    return make


def _transforms(fn: Callable) -> Callable[[Ctx], list[str]]:
    def make(c: Ctx) -> list[str]:
        s = c.scene_copy()
        edit_json(s / "transforms.json", fn)
        return ["scene", "check", str(s)]

    return make


def _frame0(**changes):
    def fn(meta):
        meta["frames"][0].update(changes)
        return meta

    return fn


def _run_file(rel: str, damage: Callable[[Path], None], cmd: str = "query") -> Callable[[Ctx], list[str]]:
    def make(c: Ctx) -> list[str]:
        r = c.run_copy()
        damage(r / rel)
        if cmd == "query":
            return ["query", str(r), "apple", "--view", "1"]
        return [cmd, str(r)]

    return make


def _write(data: bytes) -> Callable[[Path], None]:
    return lambda p: p.write_bytes(data)


def _scene_file(rel: str, damage: Callable[[Path], None], cmd: str = "check") -> Callable[[Ctx], list[str]]:
    def make(c: Ctx) -> list[str]:
        s = c.scene_copy()
        damage(s / rel if rel != "<first image>" else first_image(s))
        return ["scene", cmd, str(s)]

    return make


def _busy_port(c: Ctx) -> list[str]:
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen(1)
    _HELD.append(sock)  # held until the module ends
    return ["serve", str(c.run), "--port", str(sock.getsockname()[1])]


_HELD: list[socket.socket] = []


def _distorted(c: Ctx) -> list[str]:
    s = c.scene_copy()
    # Distorted cameras are undistorted (issue 26); a lens that folds over cannot be, and is refused
    # before the run folder exists: it lies inside the checked trees, so none may be left behind.
    edit_json(s / "transforms.json", lambda m: {**m, "camera_model": "OPENCV", "k1": -9.0, "k2": 0.0})
    return ["splat", str(s), "--out", str(c.tmp / "newrun")]


def _symlink_loop(c: Ctx) -> list[str]:
    s = c.scene_copy()
    img = first_image(s)
    img.unlink()
    img.symlink_to(img.name)  # frame_000.png -> frame_000.png
    return ["scene", "check", str(s)]


def _truncated_depth_splat(c: Ctx) -> list[str]:
    s = c.scene_copy()
    truncate(s / "depth" / "frame_000.png")
    # Refused before the run folder exists (inside the checked trees: none may be left behind).
    return ["splat", str(s), "--out", str(c.tmp / "newrun"), "--steps", "5"]


def _foreign_folder(c: Ctx) -> list[str]:
    out = c.tmp / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    return ["splat", str(c.scene), "--out", str(out)]


def _synth_over_user_files(c: Ctx) -> list[str]:
    s = c.scene_copy()
    (s / "notes.txt").write_text("keep me")
    return ["synth", str(s), "--seed", "1", "--views", "4"]


def _chat_stdin(c: Ctx) -> list[str]:
    sys.stdin = io.TextIOWrapper(io.BytesIO(b"\xff\xfe apple\n"), encoding="utf-8", errors="strict")
    return ["chat", str(c.run), "--history", str(c.tmp / "hist")]


def _chat_history_dir(c: Ctx) -> list[str]:
    (c.tmp / "histdir").mkdir()
    return ["chat", str(c.run), "--history", str(c.tmp / "histdir")]


def _query_out_dir(c: Ctx) -> list[str]:
    (c.tmp / "outdir").mkdir()
    return ["query", str(c.run), "red apple", "--view", "1", "--out", str(c.tmp / "outdir")]


def _not_a_run(c: Ctx) -> list[str]:
    (c.tmp / "plain").mkdir()
    (c.tmp / "plain" / "a.txt").write_text("x")
    return ["query", str(c.tmp / "plain"), "apple"]


def _plain(*args: str) -> Callable[[Ctx], list[str]]:
    """A command on the shared scene/run: ``{run}`` and ``{scene}`` are filled in."""

    def make(c: Ctx) -> list[str]:
        return [a.format(run=c.run, scene=c.scene, tmp=c.tmp) for a in args]

    return make


# (case id, make(ctx) -> argv, a substring the error line must hold: the case hits what it means to)
CASES: list[tuple[str, Callable[[Ctx], list[str]], str]] = [
    # --- data loss: output folder names, degenerate values -------------------------------------
    ("autoencoder-out-name-parent", _plain("autoencoder", "{run}", "--out-name", "../victim"), "--out-name"),
    ("autoencoder-out-name-stage", _plain("autoencoder", "{run}", "--out-name", "features"), "--out-name"),
    ("autoencoder-out-name-empty", _plain("autoencoder", "{run}", "--out-name", ""), "--out-name"),
    ("autoencoder-out-name-slash", _plain("autoencoder", "{run}", "--out-name", "autoencoder/x"), "out-name"),
    ("field-out-name-splat", _plain("field", "{run}", "--out-name", "splat"), "--out-name"),
    ("field-out-name-dotdot", _plain("field", "{run}", "--out-name", ".."), "--out-name"),
    ("field-autoencoder-other-stage", _plain("field", "{run}", "--autoencoder", "tracks"), "--autoencoder"),
    ("features-noise-nan", _plain("features", "{run}", "--simulated", "noise", "nan"), "nan"),
    ("features-noise-inf", _plain("features", "{run}", "--simulated", "noise", "inf"), "inf"),
    ("features-noise-negative", _plain("features", "{run}", "--simulated", "noise", "-1"), "noise"),
    ("features-batch-zero", _plain("features", "{run}", "--batch-size", "0"), "--batch-size"),
    # --- registry names: an unknown one lists the registered ones ------------------------------
    ("features-encoder-unknown", _plain("features", "{run}", "--encoder", "nope"), "choose one of clip"),
    ("label-backend-unknown", _plain("labels", "{run}", "--backend", "nope"), "choose one of offline"),
    ("splat-format-unknown", _plain("splat", "{scene}", "--out", "{tmp}/r", "--format", "nope"), "--format"),
    ("label-max-labels-negative", _plain("labels", "{run}", "--max-labels", "-1"), "--max-labels"),
    ("label-mislabel-out-of-range", _plain("labels", "{run}", "--mislabel", "1.5"), "--mislabel"),
    ("track-min-frames-iou", _plain("tracks", "{run}", "--min-frames", "-1", "--new-track-iou", "5"), "--"),
    ("track-merge-voxel-zero", _plain("tracks", "{run}", "--merge-voxel", "0"), "--merge-voxel"),
    ("autoencoder-lr-nan", _plain("autoencoder", "{run}", "--lr", "nan"), "--lr"),
    ("autoencoder-lr-inf", _plain("autoencoder", "{run}", "--lr", "inf"), "--lr"),
    ("autoencoder-epochs-zero", _plain("autoencoder", "{run}", "--epochs", "0"), "--epochs"),
    ("calibration-tau-huge", _plain("calibration", "{run}", "--tau", "1e300"), "--tau"),
    # A fitted splat that later stages read is kept unless --force (issue 25: --steps 0 replaced it).
    ("splat-over-fitted-run", _plain("splat", "{scene}", "--out", "{run}", "--steps", "0"), "--force"),
    ("splat-over-run-split", _plain("splat", "{scene}", "--out", "{run}", "--test-every", "3"), "--force"),
    ("scene-check-neighbours", _plain("scene", "check", "{scene}", "--neighbours", "-1"), "--neighbours"),
    ("field-steps-negative", _plain("field", "{run}", "--steps", "-3"), "--steps"),
    ("field-lr-nan", _plain("field", "{run}", "--lr", "nan"), "--lr"),
    ("splat-steps-negative", _plain("splat", "{scene}", "--out", "{tmp}/r", "--steps", "-1"), "--steps"),
    ("splat-ssim-out-of-range", _plain("splat", "{scene}", "--out", "{tmp}/r", "--ssim-lambda", "2"), "ssim"),
    ("splat-device-cuda", _plain("splat", "{scene}", "--out", "{tmp}/r", "--device", "cuda"), "--device"),
    ("splat-device-bogus", _plain("splat", "{scene}", "--out", "{tmp}/r", "--device", "tpu"), "--device"),
    ("splat-into-foreign-folder", _foreign_folder, "mine"),
    ("splat-missing-scene", _plain("splat", "{tmp}/nothing", "--out", "{tmp}/r"), "nothing"),
    ("splat-distorted-cameras", _distorted, "cannot be undistorted"),
    ("synth-over-user-files", _synth_over_user_files, "--force"),
    # --- serve ---------------------------------------------------------------------------------------
    ("serve-session-ttl-negative", _plain("serve", "{run}", "--session-ttl", "-5"), "--session-ttl"),
    ("serve-port-out-of-range", _plain("serve", "{run}", "--port", "70000"), "--port"),
    ("serve-port-busy", _busy_port, "--port"),
    ("serve-bad-host", _plain("serve", "{run}", "--host", "nohost.invalid", "--token", "t"), "cannot bind"),
    ("serve-public-without-token", _plain("serve", "{run}", "--host", "0.0.0.0"), "SAAF_TOKEN"),
    ("serve-wrong-type-port", _plain("serve", "{run}", "--port", "eighty"), "--port"),
    # --- query / chat --------------------------------------------------------------------------------
    ("query-non-utf8-text", _plain("query", "{run}", "red \udcff apple"), "UTF-8"),
    ("query-view-out-of-range", _plain("query", "{run}", "apple", "--view", "99"), "99"),
    ("query-view-negative", _plain("query", "{run}", "apple", "--view", "-1"), "-1"),
    ("query-view-wrong-type", _plain("query", "{run}", "apple", "--view", "one"), "--view"),
    ("query-out-is-folder", _query_out_dir, "folder"),
    ("query-out-without-view", _plain("query", "{run}", "apple", "--out", "{tmp}/x.png"), "--view"),
    ("query-missing-run", _plain("query", "{tmp}/nothing", "apple"), "nothing"),
    ("query-not-a-run", _not_a_run, "run.json"),
    ("query-missing-field", _plain("query", "{run}", "apple", "--field", "field_nope"), "field_nope"),
    ("chat-history-is-folder", _chat_history_dir, "histdir"),
    ("chat-view-out-of-range", _plain("chat", "{run}", "--view", "99", "--history", "{tmp}/h"), "--view"),
    ("chat-non-utf8-stdin", _chat_stdin, "UTF-8"),
    # --- a run's artifacts: missing, empty, truncated, garbled ----------------------------------------
    ("ply-truncated", _run_file("splat/gaussians.ply", truncate), "gaussians.ply"),
    ("ply-garbled-same-size", _run_file("splat/gaussians.ply", garble), "gaussians.ply"),
    ("checkpoint-truncated", _run_file("splat/checkpoint.pt", truncate), "checkpoint.pt"),
    ("checkpoint-missing", _run_file("splat/checkpoint.pt", Path.unlink), "checkpoint.pt"),
    ("language-garbage", _run_file("field/language.pt", _write(b"not a checkpoint")), "language.pt"),
    ("labels-empty", _run_file("labels/labels.json", _write(b"")), "labels.json"),
    ("text-npz-truncated", _run_file("features/text.npz", truncate), "text.npz"),
    ("model-missing", _run_file("autoencoder/model.pt", Path.unlink), "model.pt"),
    ("run-json-garbage", _run_file("run.json", _write(b"{not json")), "run.json"),
    ("run-json-empty", _run_file("run.json", _write(b"")), "run.json"),
    ("run-json-non-utf8", _run_file("run.json", _write(b'{"scene": "\xff"}')), "run.json"),
    ("field-on-truncated-splat", _run_file("splat/checkpoint.pt", truncate, cmd="field"), "checkpoint.pt"),
    # --- scene files ----------------------------------------------------------------------------------
    ("scene-missing", _plain("scene", "check", "{tmp}/nothing"), "nothing"),
    ("scene-symlink-loop", _symlink_loop, "symlink loop"),
    ("scene-info-test-every-neg", _plain("scene", "info", "{scene}", "--test-every", "-3"), "test-every"),
    ("scene-check-neighbours-neg", _plain("scene", "check", "{scene}", "--neighbours", "-1"), "neighbours"),
    ("scene-check-tolerance-neg", _plain("scene", "check", "{scene}", "--tolerance", "-1"), "--tolerance"),
    ("depth-truncated", _scene_file("depth/frame_000.png", truncate), "depth/frame_000.png"),
    ("depth-truncated-before-splat", _truncated_depth_splat, "depth/frame_000.png"),
    ("scene-empty-folder", _plain("scene", "check", "{tmp}"), "case"),
    ("scene-is-an-image-file", _plain("scene", "check", "{scene}/images/frame_000.png"), "frame_000"),
    ("png-truncated", _scene_file("<first image>", truncate), "frame_000"),
    ("png-garbled", _scene_file("<first image>", garble), "frame_000"),
    ("png-empty", _scene_file("<first image>", _write(b"")), "frame_000"),
    ("png-wrong-size", _scene_file("<first image>", lambda p: png_like(p, 10, 10)), "does not match"),
    ("png-huge-header", _scene_file("<first image>", lambda p: png_header_only(p, 10**5, 10**5)), "frame_0"),
    ("depth-wrong-mode", _scene_file("depth/frame_000.png", lambda p: png_like(p, 64, 48)), "single-channel"),
    ("transforms-empty", _scene_file("transforms.json", _write(b"")), "transforms.json"),
    ("transforms-non-utf8", _scene_file("transforms.json", _write(b"\xff\xfe{}")), "transforms.json"),
    ("transforms-truncated", _scene_file("transforms.json", truncate), "transforms.json"),
    ("transforms-wrong-type", _scene_file("transforms.json", _write(b"[1, 2]")), "transforms.json"),
    ("transforms-matrix-nan", _transforms(_frame0(transform_matrix=[[float("nan")] * 4] * 4)), "transform_"),
    ("transforms-fl-wrong-type", _transforms(lambda m: {**m, "fl_x": "wide"}), "fl_x"),
    ("transforms-fl-inf", _transforms(lambda m: {**m, "fl_x": 1e400}), "fl_x"),
    ("transforms-huge-size", _transforms(lambda m: {**m, "w": 10**9, "h": 10**9}), "does not match"),
    ("scene-json-garbage", _scene_file("scene.json", _write(b"{oops")), "scene.json"),
    ("queries-json-wrong-type", _scene_file("queries.json", _write(b'{"text": 5}')), "queries.json"),
    ("colmap-zero-quaternion", _images_txt_edit(lambda el: [el[0], "0", "0", "0", "0", *el[5:]]), "quatern"),
    ("colmap-nan-translation", _images_txt_edit(lambda el: [*el[:5], "nan", *el[6:]]), "images.txt"),
    ("colmap-points-colour-300", _points_txt("1 0.1 0.2 0.3 300 0 0 0.5"), "0..255"),
    ("colmap-points-too-few-fields", _points_txt("1 0.1 0.2"), "points3D.txt"),
    ("colmap-points-bin-1e12", _bin_count("points3D.bin", 10**12), "points3D.bin"),
    ("colmap-images-bin-huge-count", _bin_count("images.bin", 2**40), "images.bin"),
    ("colmap-cameras-bin-truncated", lambda c: _truncate_bin(c, "cameras.bin"), "cameras.bin"),
]  # fmt: skip


def png_like(path: Path, w: int, h: int) -> None:
    from PIL import Image

    Image.fromarray(np.zeros((h, w, 3), np.uint8)).save(path, format="PNG")


def _truncate_bin(c: Ctx, name: str) -> list[str]:
    s = c.colmap_copy(binary=True)
    truncate(s / "sparse" / "0" / name, 0.6)
    return ["scene", "info", str(s)]


def test_enough_cases():
    assert len(CASES) >= 60 and len({cid for cid, _, _ in CASES}) == len(CASES)


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_bad_input(case, prepared, tmp_path, capsys, monkeypatch):
    cid, make, needle = case
    if cid == "splat-device-cuda" and torch.cuda.is_available():
        pytest.skip("CUDA is available here")
    monkeypatch.delenv("SAAF_TOKEN", raising=False)
    monkeypatch.setattr(sys, "stdin", sys.stdin)  # restored after cases that replace it
    scene, run = prepared
    work = tmp_path / "case"
    work.mkdir()
    argv = make(Ctx(scene, run, work))
    before = tree_hashes(scene, run, work)
    code, out, err = run_cli(argv, capsys)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    errors = [i for i, ln in enumerate(lines) if ln.startswith("error:")]
    assert code == 2, f"exit {code}\nstdout: {out[-2000:]}\nstderr: {err[-3000:]}"
    assert len(errors) == 1, err[-3000:]
    assert "Traceback" not in err
    assert not any(ln.startswith("note:") for ln in lines[: errors[0]]), err
    assert needle in lines[errors[0]], lines[errors[0]]
    assert tree_hashes(scene, run, work) == before, "a bad input changed files"
    sys.__stdout__.write(f"\n{cid}: {lines[errors[0]][:160]}") if "SAAF_SHOW_ERRORS" in os.environ else None


def test_a_corrupted_artifact_is_rebuilt_not_skipped(tmp_path):
    """``run_stage`` skips a stage only while its artifacts hash as written: a truncated or garbled file
    makes the stage run again (what ``fit`` relies on), and ``require`` names the file meanwhile."""
    from saaf.pipeline import Run

    scene = tmp_path / "scene"
    scene.mkdir()
    (scene / "transforms.json").write_text("{}")
    run = Run.create(tmp_path / "run", scene) if _takes_path(Run.create) else None
    if run is None:
        pytest.skip("Run.create changed its signature")
    calls = []

    def build(out: Path, work: Path) -> dict:
        calls.append(1)
        (out / "data.bin").write_bytes(b"x" * 1000)
        return {}

    assert not run.run_stage("splat", {"a": 1}, [], build).skipped
    assert run.run_stage("splat", {"a": 1}, [], build).skipped and len(calls) == 1
    garble(run.stage_dir("splat") / "data.bin")
    with pytest.raises(SaafError, match="data.bin"):
        run.require("splat")
    res = run.run_stage("splat", {"a": 1}, [], build)
    assert not res.skipped and len(calls) == 2
    assert (run.stage_dir("splat") / "data.bin").read_bytes() == b"x" * 1000
    run.require("splat")  # intact again


def _takes_path(fn) -> bool:
    try:
        import inspect

        inspect.signature(fn).bind(Path("r"), Path("s"))
        return True
    except TypeError:
        return False


# ---- interop ----------------------------------------------------------------------------------------
def _gaussians(n: int = 20, degree: int = 0):
    from saaf.splat.gaussians import Gaussians

    g = torch.Generator().manual_seed(0)
    K = (degree + 1) ** 2 - 1
    return Gaussians(
        means=torch.randn(n, 3, generator=g), quats=torch.randn(n, 4, generator=g),
        scales=torch.randn(n, 3, generator=g) - 3, opacities=torch.randn(n, generator=g),
        sh0=torch.randn(n, 1, 3, generator=g), shN=torch.randn(n, K, 3, generator=g) * 0.1,
        sh_degree=degree, background=(0.25, 0.5, 1.0),
    )  # fmt: skip


def _reference_layout_check(path: Path) -> None:
    """What the reference 3DGS loader (graphdeco-inria gaussian_model.py, ``load_ply``) asserts and reads."""
    from plyfile import PlyData

    v = PlyData.read(str(path)).elements[0]
    names = [p.name for p in v.properties]
    extra = sorted((n for n in names if n.startswith("f_rest_")), key=lambda x: int(x.split("_")[-1]))
    assert len(extra) == 3 * (3 + 1) ** 2 - 3  # max_sh_degree 3: 45
    for n in ["x", "y", "z", "opacity", "f_dc_0", "f_dc_1", "f_dc_2"]:
        assert n in names
    assert sum(n.startswith("scale_") for n in names) == 3 and sum(n.startswith("rot") for n in names) == 4


@pytest.mark.parametrize("degree", [0, 1, 3])
def test_ply_has_45_f_rest_and_round_trips_degree_and_background(tmp_path, degree):
    from saaf.splat.gaussians import Gaussians

    g = _gaussians(degree=degree)
    g.to_ply(tmp_path / "g.ply")
    _reference_layout_check(tmp_path / "g.ply")
    back = Gaussians.load(tmp_path / "g.ply")
    assert back.sh_degree == degree and back.background == (0.25, 0.5, 1.0)
    for k in ("means", "quats", "scales", "opacities", "sh0", "shN"):
        torch.testing.assert_close(getattr(back, k), getattr(g, k))


def test_foreign_ply_with_uchar_and_extra_columns_loads(tmp_path):
    """Another tool's PLY: uchar colours, an extra float, reordered columns, big-endian, degree 1."""
    from plyfile import PlyData, PlyElement

    from saaf.splat.gaussians import Gaussians

    n = 7
    rng = np.random.default_rng(0)
    cols = [("red", "u1"), ("x", "f4"), ("y", "f4"), ("z", "f4"), ("green", "u1"), ("blue", "u1")]
    cols += [(f"f_dc_{i}", "f4") for i in range(3)] + [(f"f_rest_{i}", "f4") for i in range(9)]
    cols += [("opacity", "f4"), ("confidence", "f8")] + [(f"scale_{i}", "f4") for i in range(3)]
    cols += [(f"rot_{i}", "f4") for i in range(4)]
    v = np.empty(n, dtype=[(k, ">" + t if t != "u1" else t) for k, t in cols])
    for k, t in cols:
        v[k] = rng.integers(0, 255, n) if t == "u1" else rng.normal(size=n)
    PlyData([PlyElement.describe(v, "vertex")], byte_order=">").write(str(tmp_path / "foreign.ply"))
    g = Gaussians.load(tmp_path / "foreign.ply")
    assert len(g) == n and g.sh_degree == 1 and g.background == (0.0, 0.0, 0.0)
    np.testing.assert_allclose(g.means[:, 1].numpy(), v["y"].astype(np.float32))
    np.testing.assert_allclose(g.shN[:, 2, 0].numpy(), v["f_rest_2"].astype(np.float32))  # channel-major
    np.testing.assert_allclose(g.shN[:, 0, 1].numpy(), v["f_rest_3"].astype(np.float32))
    np.testing.assert_allclose(g.opacities.numpy(), v["opacity"].astype(np.float32))


def test_split_file_without_test_frames_applies_test_every(tmp_path, caplog):
    from saaf.scene.load import load_scene

    root = tmp_path / "s"
    (root / "train").mkdir(parents=True)
    from PIL import Image

    frames = []
    for i in range(5):
        Image.fromarray(np.zeros((6, 8, 3), np.uint8)).save(root / "train" / f"r_{i}.png")
        frames.append({"file_path": f"./train/r_{i}", "transform_matrix": np.eye(4).tolist()})
    (root / "transforms_train.json").write_text(json.dumps({"camera_angle_x": 0.7, "frames": frames}))
    with caplog.at_level("WARNING"):
        scene = load_scene(root)
    assert "split" not in scene.extra
    assert any("--test-every" in r.getMessage() for r in caplog.records)
    train, test = scene.split(2)
    assert test == [0, 2, 4] and train == [1, 3]


def test_files_follow_the_umask(tmp_path):
    import os

    from saaf.io import make_temp_dir, write_json

    old = os.umask(0o027)
    try:
        write_json(tmp_path / "a.json", {"x": 1})
        d = make_temp_dir(tmp_path, ".t")
    finally:
        os.umask(old)
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o640
    assert d.stat().st_mode & 0o777 == 0o750


def test_scene_digest_sees_a_garbled_image_of_the_same_size(prepared, tmp_path):
    """A stage fitted to a scene is redone when an image's bytes change, even at the same size."""
    from saaf.pipeline import scene_digest
    from saaf.scene.load import load_scene

    s = Ctx(*prepared, tmp_path).scene_copy()
    before = scene_digest(load_scene(s))
    img = first_image(s)
    size = img.stat().st_size
    garble(img)
    assert img.stat().st_size == size and scene_digest(load_scene(s)) != before
