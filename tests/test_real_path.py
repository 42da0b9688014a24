"""The real preset as a user with weights runs it, on tiny random CLIP and SAM2 checkpoints saved locally and
a local stand-in for an OpenAI-compatible VLM: every stage end to end through ``saaf fit`` with the model
and endpoint options (the same config through the Python API finds every stage unchanged), a tracking
stage killed part-way resumes from its saved frames, a rerun checks only what it will run, and a wrong
checkpoint stops the fit before the splat with one error line. Recognition quality cannot be tested with
random weights."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest

from saaf.errors import SaafError
from saaf.labels.vlm import HttpConfig

VIEWS, SIZE = 6, (64, 48)
SAAF = str(Path(sys.executable).with_name("saaf"))


class VlmStandIn(BaseHTTPRequestHandler):
    """OpenAI chat completions: labels that differ per collage (a specific one named by the image's hash,
    shared ones for every track), and a one-token answer to the probe."""

    def log_message(self, *args) -> None:
        pass

    def do_POST(self) -> None:
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        self.server.requests.append({"path": self.path, "body": body})
        if body.get("max_tokens") == 1:
            content = "OK"
        else:
            url = body["messages"][-1]["content"][1]["image_url"]["url"]
            h = hashlib.sha1(url.encode()).hexdigest()[:6]
            content = json.dumps(
                {
                    "labels": [
                        {"text": f"item {h}", "level": "specific"},
                        {"text": f"the {h} thing", "level": "attribute"},
                        {"text": "object", "level": "supercategory"},
                        {"text": "something on the table", "level": "supercategory"},
                    ]
                }
            )
        msg = {"role": "assistant", "content": content}
        data = json.dumps(
            {"id": "x", "object": "chat.completion", "created": 0, "model": body["model"],
             "choices": [{"index": 0, "finish_reason": "stop", "message": msg}]}
        ).encode()  # fmt: skip
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)


@pytest.fixture(scope="module")
def vlm():
    srv = ThreadingHTTPServer(("127.0.0.1", 0), VlmStandIn)
    srv.requests = []
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    yield f"http://127.0.0.1:{srv.server_address[1]}/v1", srv
    srv.shutdown()
    srv.server_close()


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    from saaf.features.clip import save_random_clip
    from saaf.tracks.sam2 import save_random_sam2

    root = tmp_path_factory.mktemp("models")
    return save_random_clip(root / "clip", seed=0), save_random_sam2(root / "sam2", seed=0)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from test_track_offline import make_toy_scene

    root = tmp_path_factory.mktemp("real_scene") / "scene"
    make_toy_scene(root, views=VIEWS, size=SIZE, depth=False)
    return root


# Small everything: tiny scene, few steps; the SAM2 thresholds accept a random model's masks. The scene has
# no depth (as most captures): a random model's masks never carry over between views, and the 3-D merge
# would fuse them all into one track.
OPTIONS = {
    "splat.steps": 30,
    "tracks.min-frames": 1, "tracks.sam2.points-per-side": 4, "tracks.sam2.pred-iou-thresh": -1e9,
    "tracks.sam2.min-mask-area": 0.01, "tracks.sam2.max-proposals": 3,
    "labels.vlm.model": "stand-in", "labels.vlm.http.timeout": 10, "labels.vlm.http.retries": 0,
    "autoencoder.epochs": 3, "field.steps": 10,
}  # fmt: skip


def _config(clip: Path, sam2: Path, url: str):
    """The PipelineConfig that OPTIONS and the model and endpoint options give on the command line."""
    from saaf.app.presets import preset_config

    cfg = preset_config("real", fast_mode=True)
    return replace(
        cfg,
        splat=replace(cfg.splat, steps=30),
        tracks=replace(
            cfg.tracks,
            min_frames=1,
            sam2=replace(
                cfg.tracks.sam2,
                model=str(sam2),
                points_per_side=4,
                pred_iou_thresh=-1e9,
                min_mask_area=0.01,
                max_proposals=3,
            ),  # fmt: skip
        ),
        labels=replace(
            cfg.labels,
            vlm=replace(
                cfg.labels.vlm, base_url=url, model="stand-in", http=HttpConfig(timeout=10, retries=0)
            ),
        ),
        features=replace(cfg.features, clip=replace(cfg.features.clip, model=str(clip))),
        autoencoder=replace(cfg.autoencoder, epochs=3),
        field=replace(cfg.field, steps=10),
    )


def _cli_args(scene: Path, out: Path, clip: Path, sam2: Path, url: str) -> list[str]:
    args = [SAAF, "fit", str(scene), "--out", str(out), "--preset", "real", "--fast"]
    args += ["--tracks.sam2.model", str(sam2), "--features.clip.model", str(clip)]
    args += ["--labels.vlm.base-url", url]
    for k, v in OPTIONS.items():
        args += [f"--{k}", str(v)]
    return args


def _env() -> dict[str, str]:
    env = dict(os.environ, OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1")
    env.pop("OPENAI_API_KEY", None)  # a local server needs no key
    return env


@pytest.fixture(scope="module")
def real_run(scene, models, vlm, tmp_path_factory):
    """Every real-preset stage run end to end by ``saaf fit`` with the model and endpoint options."""
    out = tmp_path_factory.mktemp("real_run") / "run"
    args = _cli_args(scene, out, *models, vlm[0])
    proc = subprocess.run(args, capture_output=True, text=True, env=_env(), timeout=900)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return out, proc.stdout


def test_every_real_stage_runs_and_records_its_models(real_run, models, vlm):
    out, stdout = real_run
    meta = json.loads((out / "run.json").read_text())["stages"]
    stages = ["splat", "tracks", "labels", "features", "autoencoder", "calibration", "field"]
    assert list(meta) == stages and "skipped" not in stdout
    tracks = json.loads((out / "tracks" / "tracks.json").read_text())
    assert tracks["backend"] == "sam2" and len(tracks["tracks"]) >= 2
    sam2_id = meta["tracks"]["config"]["sam2_checkpoint"]
    assert sam2_id["model_type"] == "sam2_video" and len(sam2_id["sha1"]) == 40
    labels = json.loads((out / "labels" / "labels.json").read_text())
    assert labels["labeller"]["model"] == "stand-in" and labels["labeller"]["base_url"] == vlm[0]
    assert labels["labeller"]["prompts"].startswith("paper-json-") and not labels["simulated"]
    assert len(labels["instances"]) == len(tracks["tracks"]) and "object" in labels["shared"]
    assert meta["labels"]["config"]["vlm_resolved"] == labels["labeller"]
    feats = json.loads((out / "features" / "features.json").read_text())
    assert feats["encoder"] == "clip" and feats["dim"] == 16 and not feats["simulated"]
    assert (
        feats["checkpoint"]["model_type"] == "clip"
        and feats["checkpoint"] == meta["features"]["config"]["clip_checkpoint"]
    )
    image = np.load(out / "features" / "image.npz")
    np.testing.assert_allclose(np.linalg.norm(image["feats"], axis=1), 1.0, atol=1e-5)
    from saaf.eval.report import models_used
    from saaf.pipeline import Run

    named = models_used(Run.open(out))  # what the evaluation report prints
    assert named["tracks"] == f"{sam2_id['model']} @ {sam2_id['sha1'][:12]}"
    assert named["labels"] == f"stand-in at {vlm[0]} (prompts {labels['labeller']['prompts']})"
    assert named["features"].startswith(str(models[0]) + " @ ")
    from saaf.query import LanguageField

    lf = LanguageField.load(out)
    res = lf.query("object", view=1)
    assert res.norm is not None and np.isfinite(res.norm)


def test_the_api_with_the_same_settings_finds_every_stage_unchanged(
    real_run, scene, models, vlm, monkeypatch
):
    """The command line's options make the config that ``saaf.app.fit.fit`` is given here: every stage of
    the CLI's run is skipped as unchanged."""
    from saaf.app.fit import fit
    from saaf.app.stages import NAMES

    out, _ = real_run
    before = json.loads((out / "run.json").read_text())["stages"]
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    results = fit(scene, out, config=_config(*models, vlm[0]))
    assert [r.name for r in results] == list(NAMES)
    assert all(r.skipped for r in results)
    after = json.loads((out / "run.json").read_text())["stages"]
    assert {s: m["digest"] for s, m in after.items()} == {s: m["digest"] for s, m in before.items()}
    assert {s: m["finished"] for s, m in after.items()} == {s: m["finished"] for s, m in before.items()}


def test_killed_tracking_resumes_from_saved_frames(real_run, scene, models, vlm, tmp_path, monkeypatch):
    """``saaf fit`` killed (SIGKILL) during tracking; the rerun (the same command line, in this process so
    that the model calls can be counted) replays every saved frame, runs SAM2 only on the frames not done
    and ends with the same tracks as an uninterrupted run."""
    from saaf.app.cli import app
    from saaf.tracks import sam2 as sam2_mod

    out = tmp_path / "run"
    args = _cli_args(scene, out, *models, vlm[0])
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=_env())
    saved = out / ".work" / "tracks" / "sam2"
    try:
        deadline = time.time() + 500
        while time.time() < deadline and len(list(saved.glob("*.npz"))) < 3 and proc.poll() is None:
            time.sleep(0.05)
        assert proc.poll() is None, "the fit ended before it could be killed during tracking"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=60)
    done = {kind: len(list(saved.glob(f"{kind}-*.npz"))) for kind in ("proposals", "propagated")}
    assert sum(done.values()) >= 3 and done["proposals"] >= 1 and not (out / "tracks").exists()

    replayed = {"proposals": 0, "propagated": 0}
    segmented = []
    get, propose = sam2_mod.FrameCache.get, sam2_mod.Sam2Segmenter._propose

    def counting_get(self, kind, key):
        hit = get(self, kind, key)
        replayed[kind] += hit is not None
        return hit

    monkeypatch.setattr(sam2_mod.FrameCache, "get", counting_get)
    monkeypatch.setattr(
        sam2_mod.Sam2Segmenter, "_propose", lambda self, image: segmented.append(1) or propose(self, image)
    )
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    assert app(args[1:], standalone_mode=False) in (None, 0)
    from saaf.pipeline import Run

    train = len(Run.open(out).scene().split()[0])
    assert replayed == done  # every frame saved before the kill, and nothing else, came from disk
    assert len(segmented) == train - done["proposals"]  # SAM2 ran only on the frames not done
    ref = np.load(real_run[0] / "tracks" / "masks.npz")
    got = np.load(out / "tracks" / "masks.npz")
    assert sorted(ref.files) == sorted(got.files)
    assert all(np.array_equal(ref[k], got[k]) for k in ref.files)  # the replay changed nothing


def test_killed_tracking_replays_instead_of_recomputing(scene, models, tmp_path, monkeypatch):
    """Through the API: an interrupt at the third frame's proposals, then a rerun that segments only the
    frames not done."""
    from saaf.pipeline import Run
    from saaf.tracks import sam2 as sam2_mod
    from saaf.tracks.stage import run_tracks

    cfg = _config(*models, "http://127.0.0.1:9/v1").tracks
    run = Run.create(tmp_path / "run", scene)
    real = sam2_mod.Sam2Segmenter._propose
    calls = []

    def interrupted(self, image):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(self, image)

    monkeypatch.setattr(sam2_mod.Sam2Segmenter, "_propose", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_tracks(run, cfg, progress=False)
    calls.clear()
    monkeypatch.setattr(
        sam2_mod.Sam2Segmenter, "_propose", lambda self, image: calls.append(1) or real(self, image)
    )
    res = run_tracks(run, cfg, progress=False)
    train = len(run.scene().split()[0])
    assert len(calls) == train - 2 and res.summary["tracks"] >= 1


def test_sam2_checkpoint_given_as_clip_fails_before_the_splat(scene, models, vlm, tmp_path):
    from saaf.app.fit import fit

    clip, sam2 = models
    with pytest.raises(SaafError, match="model_type 'sam2_video'.*give it as tracks.sam2.model"):
        fit(scene, tmp_path / "api", config=_config(sam2, sam2, vlm[0]))
    assert not (tmp_path / "api" / "splat").exists()
    args = _cli_args(scene, tmp_path / "cli", sam2, sam2, vlm[0])
    t0 = time.perf_counter()
    proc = subprocess.run(args, capture_output=True, text=True, env=_env(), timeout=300)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: "), proc.stderr[-2000:]
    assert "tracks.sam2.model" in lines[0] and not (tmp_path / "cli" / "splat").exists()
    assert time.perf_counter() - t0 < 120  # stopped before the splat, not after it


def test_prerequisites_name_each_problem(models, vlm, monkeypatch):
    import torch

    from saaf.app.prerequisites import check_prerequisites

    clip, sam2 = models
    cfg = _config(clip, sam2, vlm[0])
    configs = cfg.by_stage()
    check_prerequisites(configs)  # all present: no error
    assert any(r["body"].get("max_tokens") == 1 for r in vlm[1].requests)  # the endpoint was probed
    bad = replace(
        cfg.labels, vlm=replace(cfg.labels.vlm, base_url="http://127.0.0.1:9/v1", http=HttpConfig(timeout=2))
    )
    with pytest.raises(SaafError, match="unreachable"):
        check_prerequisites({"labels": bad})
    monkeypatch.delenv("OPENAI_BASE_URL", raising=False)
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    with pytest.raises(SaafError, match="OPENAI_API_KEY: not set"):
        check_prerequisites({"labels": replace(cfg.labels, vlm=replace(cfg.labels.vlm, base_url=None))})
    with pytest.raises(SaafError, match="local folder not found"):
        check_prerequisites(
            {"tracks": replace(cfg.tracks, sam2=replace(cfg.tracks.sam2, model=str(clip) + "x"))}
        )
    with pytest.raises(SaafError, match="CLIP checkpoint: give it as features.clip.model"):
        check_prerequisites({"tracks": replace(cfg.tracks, sam2=replace(cfg.tracks.sam2, model=str(clip)))})
    if not torch.cuda.is_available():
        with pytest.raises(SaafError, match="(?i)cuda"):  # the config or the check refuses it
            check_prerequisites({"splat": replace(cfg.splat, device="cuda")})
        with pytest.raises(SaafError, match="clip.device: CUDA is not available"):
            check_prerequisites(
                {"features": replace(cfg.features, clip=replace(cfg.features.clip, device="cuda"))}
            )


def test_a_rerun_checks_only_the_stages_that_will_run(real_run, scene, models, vlm, tmp_path, monkeypatch):
    """A finished stage skipped as unchanged needs neither its checkpoint loaded nor its endpoint probed:
    the prerequisites are checked for the stages the rerun will run, predicted from their digests."""
    import shutil

    from saaf.app import prerequisites
    from saaf.app.fit import fit, stages_to_run
    from saaf.pipeline import Run

    out = tmp_path / "run"
    shutil.copytree(real_run[0], out)
    checked: list[list[str]] = []
    real_check = prerequisites.check_prerequisites
    monkeypatch.setattr(
        prerequisites,
        "check_prerequisites",
        lambda configs: checked.append(list(configs)) or real_check(configs),
    )
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    cfg = _config(*models, vlm[0])
    assert stages_to_run(Run.open(out), cfg.by_stage()) == []
    probes = len(vlm[1].requests)
    assert all(r.skipped for r in fit(scene, out, config=cfg))
    assert checked == [[]] and len(vlm[1].requests) == probes  # nothing loaded, nothing asked
    # Only the field's setting changed: only the field reruns, and it needs no model.
    steps = replace(cfg, field=replace(cfg.field, steps=11))
    assert [r.name for r in fit(scene, out, config=steps) if not r.skipped] == ["field"]
    assert checked[-1] == ["field"] and len(vlm[1].requests) == probes
    # Another CLIP batch size: features and what reads them rerun; CLIP is checked, SAM2 and the VLM not.
    batch = replace(steps, features=replace(steps.features, batch_size=7))
    after_features = ["features", "autoencoder", "calibration", "field"]
    assert stages_to_run(Run.open(out), batch.by_stage()) == after_features
    fit(scene, out, config=batch)
    assert checked[-1] == after_features and len(vlm[1].requests) == probes
    # A stage whose artifacts were damaged reruns (with the same digest: what reads it stays current), so
    # its prerequisites are checked again.
    (out / "labels" / "labels.json").write_text("{}")
    assert stages_to_run(Run.open(out), batch.by_stage()) == ["labels"]


def test_device_moves_every_stage_that_has_one(monkeypatch, tmp_path):
    """``saaf fit --device D`` sets the splat's, SAM2's, CLIP's, the autoencoder's and the field's device
    (CUDA pretended here: no GPU is lent to the tests); without CUDA it is one error line before any
    stage."""
    import torch

    from saaf.app.commands import _preset_defaults
    from saaf.app.commands import fit as fit_command
    from saaf.app.presets import device_fields
    from saaf.cli_kit import parse

    if not torch.cuda.is_available():
        args = [
            SAAF,
            "fit",
            str(tmp_path),
            "--out",
            str(tmp_path / "run"),
            "--preset",
            "real",
            "--device",
            "cuda",
        ]
        proc = subprocess.run(args, capture_output=True, text=True, env=_env(), timeout=300)
        lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
        assert proc.returncode == 2 and len(lines) == 1, proc.stderr[-2000:]
        assert lines[0].startswith("error: cuda: --device: CUDA is not available")
        assert not (tmp_path / "run").exists()
        monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
        monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    args = [str(tmp_path), "--out", str(tmp_path / "run"), "--preset", "real", "--device", "cuda:1"]
    _, kw = parse(fit_command, args, "saaf fit", _preset_defaults(args))
    devices = {s: device_fields(c) for s, c in kw["config"].by_stage().items()}
    assert devices == {
        "splat": {"device": "cuda:1"},
        "tracks": {"sam2.device": "cuda:1"},
        "labels": {},
        "features": {"clip.device": "cuda:1"},
        "autoencoder": {"device": "cuda:1"},
        "calibration": {},
        "field": {"device": "cuda:1"},
    }
    _, kw = parse(fit_command, args[:-2], "saaf fit", _preset_defaults(args[:-2]))
    assert {d for c in kw["config"].by_stage().values() for d in device_fields(c).values()} == {"cpu"}


def test_the_text_model_leaves_hub_downloads_allowed(tmp_path):
    """MiniLM (the text cache's model) loads from its package without HF_HUB_OFFLINE and without the
    network: huggingface_hub reads that variable once, so setting it would refuse every later download."""
    script = tmp_path / "t.py"
    script.write_text(
        "import json, os, socket, sys\n"
        "tried = []\n"
        "def refuse(self, *a, **k):\n"
        "    tried.append(1)\n"
        "    raise OSError('no network here')\n"
        "socket.socket.connect = refuse\n"
        "from saaf.features.text_cache import TextEmbedder\n"
        "v = TextEmbedder(cache_file=sys.argv[1]).embed(['a red apple'])\n"
        "import huggingface_hub.constants as c\n"
        "print(json.dumps([list(v.shape), os.environ.get('HF_HUB_OFFLINE'), c.HF_HUB_OFFLINE, len(tried)]))\n"
    )
    env = {k: v for k, v in _env().items() if k not in ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE")}
    proc = subprocess.run(
        [sys.executable, str(script), str(tmp_path / "text.npz")], capture_output=True, text=True, env=env
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert json.loads(proc.stdout.splitlines()[-1]) == [[1, 384], None, False, 0]


def test_extension_cache_is_keyed_by_content_not_by_checkout():
    from saaf.splat.cpu import _SOURCE, load_extension

    ext = load_extension()
    build = Path(ext.__file__).parent
    ninja = (build / "build.ninja").read_text()
    assert str(_SOURCE.parent) not in ninja and str(build / _SOURCE.name) in ninja
    assert (build / _SOURCE.name).read_bytes() == _SOURCE.read_bytes()
