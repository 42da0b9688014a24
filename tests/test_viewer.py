"""``saaf view``: the geometry handed to viser, the option and token rules, and the page itself driven from
headless Chromium on the small run ("apple" -> question with both apples -> "the green one" -> the green
apple's track and 3D box), plus a run without a field behind a token (the gate, then the error in the page).
"""

from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from saaf.app.viewer import (
    Viewer,
    ViewerConfig,
    box_edges,
    camera_pose,
    free_port,
    prototype_projection,
    required_token,
    splat_arrays,
    tinted,
    up_direction,
)
from saaf.errors import SaafError
from saaf.scene.camera import Camera, look_at_gl

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
WAIT_S = 420  # software WebGL on a loaded 2-core machine makes the page slow, never wrong
# A browser test makes a dozen waits of up to WAIT_S: beside a CPU hog on both cores (load ~5, 2026-12-22) the
# dialogue test ran past pytest's 600 s default while every step was still making progress (SwiftShader
# draws the splat on the CPU at every animation frame), so the browser tests get a budget of their own.
BROWSER_TEST_S = 1800


# ---- geometry and rules (no run, no browser) ------------------------------------------------------------
def _gaussians(quats, scales, rgb):
    from saaf.splat import Gaussians
    from saaf.splat.sh import rgb_to_sh0

    n = len(quats)
    return Gaussians(
        means=torch.arange(n * 3, dtype=torch.float32).reshape(n, 3),
        quats=torch.tensor(quats, dtype=torch.float32),
        scales=torch.log(torch.tensor(scales, dtype=torch.float32)),
        opacities=torch.logit(torch.full((n,), 0.8)),
        sh0=rgb_to_sh0(torch.tensor(rgb, dtype=torch.float32))[:, None, :],
        shN=torch.zeros(n, 0, 3),
    )


def test_splat_arrays_covariance_colour_opacity():
    s = np.sqrt(0.5)
    g = _gaussians([[1, 0, 0, 0], [s, 0, 0, s]], [[1.0, 2.0, 3.0], [1.0, 2.0, 3.0]], [[0.2, 0.5, 0.9]] * 2)
    a = splat_arrays(g)
    assert a["centers"].shape == (2, 3) and a["opacities"].shape == (2, 1)
    np.testing.assert_allclose(a["covariances"][0], np.diag([1.0, 4.0, 9.0]), atol=1e-5)
    # 90 degrees about z swaps the x and y extents.
    np.testing.assert_allclose(a["covariances"][1], np.diag([4.0, 1.0, 9.0]), atol=1e-5)
    np.testing.assert_allclose(a["rgbs"], [[0.2, 0.5, 0.9]] * 2, atol=1e-6)
    np.testing.assert_allclose(a["opacities"], 0.8, atol=1e-6)
    np.testing.assert_allclose(tinted(np.zeros((1, 3), np.float32)), [[0.4, 0.0, 0.4]], atol=1e-6)


def test_box_edges():
    e = box_edges(np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]]))
    assert e.shape == (12, 2, 3)
    lengths = np.sort(np.linalg.norm(e[:, 1] - e[:, 0], axis=1))
    np.testing.assert_allclose(lengths, [1.0] * 4 + [2.0] * 4 + [3.0] * 4)
    assert len({tuple(sorted(map(tuple, seg))) for seg in e.tolist()}) == 12  # no edge twice


def _ring(n=6, radius=1.0, height=0.6):
    K = Camera.intrinsics(100.0, 100.0, 80.0, 60.0)
    cams = []
    for k in range(n):
        t = 2 * np.pi * k / n
        eye = np.array([radius * np.cos(t), radius * np.sin(t), height])
        cams.append(Camera.from_c2w_gl(look_at_gl(eye), K, 160, 120))
    return cams


def test_camera_pose_and_up_direction():
    from saaf.scene.formats.colmap import qvec_to_rotmat

    cams = _ring()
    for cam in cams:
        wxyz, pos, fov, aspect = camera_pose(cam)
        np.testing.assert_allclose(qvec_to_rotmat(wxyz), cam.c2w[:3, :3], atol=1e-9)
        np.testing.assert_allclose(pos, cam.center, atol=1e-12)
        assert fov == pytest.approx(2 * np.arctan(60 / 100)) and aspect == pytest.approx(160 / 120)
    # Cameras on a ring looking down at the origin of a z-up world: their ups average to +z.
    np.testing.assert_allclose(up_direction(cams), [0.0, 0.0, 1.0], atol=1e-9)


def test_prototype_projection_keeps_the_origin_and_norms():
    rng = np.random.default_rng(0)
    basis = np.linalg.qr(rng.normal(size=(8, 3)))[0]  # codes lying in a 3-d subspace of 8-d
    codes = rng.normal(size=(7, 3)) @ basis.T
    p = codes @ prototype_projection(codes)
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), np.linalg.norm(codes, axis=1), atol=1e-9)
    assert np.allclose(np.zeros(8) @ prototype_projection(codes), 0.0)
    np.testing.assert_allclose(prototype_projection(np.eye(2)), np.eye(2, 3))


def test_config_and_token_rules(monkeypatch):
    for bad in (dict(port=-1), dict(port=70000), dict(host=" "), dict(token=" "), dict(thumb=4)):
        with pytest.raises(SaafError):
            ViewerConfig(**bad)
    monkeypatch.delenv("SAAF_TOKEN", raising=False)
    assert required_token("127.0.0.1", None) is None and required_token("localhost", None) is None
    with pytest.raises(SaafError, match="--host"):
        required_token("0.0.0.0", None)
    assert required_token("0.0.0.0", "abc") == "abc"
    monkeypatch.setenv("SAAF_TOKEN", "from-env")
    assert required_token("0.0.0.0", None) == "from-env"


def test_free_port_refuses_busy_port_and_bad_host():
    assert 0 < free_port("127.0.0.1", 0) < 65536
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        busy = s.getsockname()[1]
        with pytest.raises(SaafError, match="--port"):
            free_port("127.0.0.1", busy)
    with pytest.raises(SaafError, match="--host"):
        free_port("no-such-host.invalid", 0)


def _saaf(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    env.pop("SAAF_TOKEN", None)
    cmd = [sys.executable, "-m", "saaf.app.cli", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)


def test_cli_bad_input_is_one_error_line(tmp_path):
    out = _saaf("view", str(tmp_path / "nothing"), "--port", "0")
    assert out.returncode == 2, out.stderr
    assert [ln for ln in out.stderr.splitlines() if ln.startswith("error:")] == out.stderr.splitlines()[-1:]


# ---- the page in headless Chromium ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    if CHROMIUM is None or CHROMEDRIVER is None:
        pytest.skip("chromium and chromedriver not installed (Debian packages chromium, chromium-driver)")
    webdriver = pytest.importorskip("selenium.webdriver")
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    profile = tmp_path_factory.mktemp("chromium-profile")
    flags = [
        "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run", f"--user-data-dir={profile}",
        # WebGL in software (SwiftShader) so that the splat is drawn without a GPU; a small window keeps
        # its per-frame cost low on a shared CPU.
        "--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--window-size=1100,720",
        "--force-device-scale-factor=1",
    ]  # fmt: skip
    for f in flags:
        opts.add_argument(f)
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    # Each WebDriver command waits for chromium's answer up to urllib3's 120 s; beside a CPU hog on both
    # cores a click on the software-WebGL page took longer (2026-12-22). Chrome() takes no ClientConfig,
    # so its connection's is raised here (every request reads it).
    driver.command_executor._client_config.timeout = WAIT_S
    # Selenium's checks (is_displayed, clickable) run as scripts in the page, cut at 30 s by default: the
    # page's main thread, busy drawing each frame in software, took longer beside the hog (load ~7).
    driver.set_script_timeout(WAIT_S)
    driver.set_page_load_timeout(WAIT_S)
    yield driver
    driver.quit()


def _body(d) -> str:
    from selenium.webdriver.common.by import By

    return d.find_element(By.TAG_NAME, "body").text


def _wait(d, what, timeout: float = WAIT_S) -> str:
    """Wait until ``what(body text)`` holds; returns the body text."""
    from selenium.webdriver.support.ui import WebDriverWait

    WebDriverWait(d, timeout, poll_frequency=1.0).until(lambda _: what(_body(d)))
    return _body(d)


def _type(d, label: str, text: str) -> None:
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support import expected_conditions as ec
    from selenium.webdriver.support.ui import WebDriverWait

    where = (By.XPATH, f"//label[normalize-space()='{label}']/ancestor::div[1]/following-sibling::div//input")
    box = WebDriverWait(d, WAIT_S, poll_frequency=0.5).until(ec.element_to_be_clickable(where))
    box.clear()
    box.send_keys(text)


def _click(d, text: str, contains: bool = False, role: str = "button") -> None:
    """Click the button (or ``role="tab"``) labelled ``text`` once it is there (a tab's content renders
    after the tab is chosen)."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support import expected_conditions as ec
    from selenium.webdriver.support.ui import WebDriverWait

    test = f"contains(normalize-space(), '{text}')" if contains else f"normalize-space()='{text}'"
    where = (By.XPATH, f"//button[{test}]" if role == "button" else f"//*[@role='{role}'][{test}]")
    WebDriverWait(d, WAIT_S, poll_frequency=0.5).until(ec.element_to_be_clickable(where)).click()


def _until(what, timeout: float = WAIT_S) -> None:
    """Wait until ``what()`` holds (server-side state the browser's actions reach over the websocket)."""
    done = threading.Event()
    deadline = time.monotonic() + timeout
    while not what():
        assert time.monotonic() < deadline, "condition not reached"
        done.wait(0.1)


def _typed(viewer, handle: str, text: str) -> bool:
    """Whether the text box ``handle`` of some session holds ``text`` on the server."""
    return any(getattr(s, handle, None) is not None and getattr(s, handle).value == text
               for s in list(viewer.sessions.values()))  # fmt: skip


def _send(d, viewer, text: str) -> None:
    _type(d, "query or reply", text)
    _until(lambda: _typed(viewer, "text", text))  # the click must not overtake the input's value
    _click(d, "Send")


def _floats(text: str, key: str) -> np.ndarray:
    m = re.search(re.escape(key) + r" \(([-+0-9., ]+)\)", text)
    assert m, f"no {key!r} in the page:\n{text}"
    return np.array([float(x) for x in m.group(1).split(",")])


def _not_blank(png: Path) -> None:
    from PIL import Image

    img = np.asarray(Image.open(png).convert("RGB")).astype(np.float32)
    assert img.shape[0] > 300 and img.shape[1] > 600
    assert img.std() > 20.0
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 1000
    # The 3-D view (left of the panel) is drawn too, not only the panel.
    scene_part = img[:, : img.shape[1] // 3]
    assert scene_part.std() > 10.0 and len(np.unique(scene_part.reshape(-1, 3), axis=0)) > 300


@pytest.fixture(scope="module")
def expected(small_run):
    """What the dialogue answers on the viewer's start view, computed here through the Python API."""
    from saaf.eval.protocol import track_to_gt
    from saaf.pipeline import Run
    from saaf.query import Dialogue, LanguageField
    from saaf.tracks import TrackSet

    run = Run.open(small_run)
    lf = LanguageField.load(run)
    view = lf.scene.split()[1][0]  # the run's split, as the viewer's start view
    mapping = track_to_gt(lf.scene, TrackSet.load(run.stage_dir("tracks")))
    gt = {i.label: i for i in lf.scene.instances}
    d = Dialogue(lf, view=view)
    question = d.say("apple")
    answer = d.say("the green one")
    return {
        "view": view,
        "candidates": {c.track_id for c in question.candidates},
        "track": answer.result.track_id,
        "box": answer.result.box,
        "green_tracks": {t for t, g in mapping.items() if g == gt["green apple"].id},
        "red_tracks": {t for t, g in mapping.items() if g == gt["red apple"].id},
        "green_aabb": np.asarray(gt["green apple"].aabb_world),
    }


@pytest.fixture(scope="module")
def served(small_run, monkeypatch_module):
    """The viewer ``saaf view RUN --port 0`` starts, in this process so that the tests can wait on its
    state; yields it."""
    monkeypatch_module.delenv("SAAF_TOKEN", raising=False)
    viewer = Viewer(small_run, ViewerConfig(port=0))
    viewer.start()
    try:
        yield viewer
    finally:
        viewer.stop()


@pytest.fixture(scope="module")
def monkeypatch_module():
    with pytest.MonkeyPatch.context() as mp:
        yield mp


@pytest.mark.timeout(BROWSER_TEST_S)
def test_view_asks_and_narrows_in_the_browser(browser, served, expected, tmp_path):
    d = browser
    d.get(served.url())
    page = _wait(d, lambda b: "ready ·" in b)
    assert f"view {expected['view']}" in page
    # "ready" comes after the text encoder's first call, and names the decision actually applied.
    assert served.field is not None and "decision fused" in page and "threshold 0.000" in page

    _send(d, served, "apple")
    page = _wait(d, lambda b: "which one" in b)
    assert "> threshold 0.000, " in page  # the fused score against the fused decision's own cut
    shown = {int(t) for t in re.findall(r"\d+\. [^\n]+ \(track (\d+)\)", page)}
    assert shown == expected["candidates"]
    assert shown & expected["green_tracks"] and shown & expected["red_tracks"]  # both apples offered
    assert "green apple" in page and "red apple" in page

    _send(d, served, "the green one")
    page = _wait(d, lambda b: "box min" in b)
    track = int(re.search(r"track (\d+) · [^\n]* · ambiguity", page).group(1))
    assert track == expected["track"] and track in expected["green_tracks"]
    lo, hi, centroid = _floats(page, "box min"), _floats(page, "box max"), _floats(page, "centroid")
    np.testing.assert_allclose(lo, expected["box"][0], atol=6e-4)
    np.testing.assert_allclose(hi, expected["box"][1], atol=6e-4)
    aabb = expected["green_aabb"]
    assert np.all(centroid >= aabb[0] - 0.01) and np.all(centroid <= aabb[1] + 0.01)
    assert "you: apple" in page and "you: the green one" in page
    assert "Here is a green apple." in page

    # The highlight and the box are in the 3-D scene of the session (server side) before the screenshot.
    _until(lambda: any(len(s.selection) >= 3 for s in list(served.sessions.values())))
    shot = tmp_path / "viewer.png"
    d.save_screenshot(str(shot))
    print(f"viewer screenshot: {shot}")
    _not_blank(shot)

    # The instance panel shows any tracked instance on request.
    red = min(expected["red_tracks"])
    _click(d, "Instances", role="tab")
    _click(d, f"(track {red},", contains=True)
    _click(d, "Ask", role="tab")
    page = _wait(d, lambda b: f"shown: red apple (track {red})" in b or "error:" in b)
    assert f"track {red} · red apple" in page, page

    # A plural is answered at once, every instance with a box of its own in the 3-D scene.
    def instance_boxes() -> int:
        names = [getattr(h, "name", "") for s in list(served.sessions.values()) for h in s.selection]
        return sum(n.startswith("/selection/instance_") and not n.endswith("_label") for n in names)

    _send(d, served, "all the apples")
    _until(lambda: instance_boxes() >= 2)


@pytest.mark.timeout(BROWSER_TEST_S)
def test_view_token_gate_and_missing_field_error(browser, small_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(small_run, run, ignore=lambda d, names: ["field"] if Path(d) == Path(small_run) else [])
    viewer = Viewer(run, ViewerConfig(port=0, token="s3cret-token"))
    viewer.start()
    try:
        d = browser
        d.get(viewer.url())
        page = _wait(d, lambda b: "needs the token" in b)
        assert "saaf view ·" not in page and "Instances" not in page  # nothing of the run before the token
        _type(d, "token", "wrong")
        _until(lambda: _typed(viewer, "gate_text", "wrong"))
        _click(d, "Unlock")
        _wait(d, lambda b: "wrong token" in b)
        _type(d, "token", "s3cret-token")
        _until(lambda: _typed(viewer, "gate_text", "s3cret-token"))
        _click(d, "Unlock")
        page = _wait(d, lambda b: "queries unavailable" in b)
        assert "error:" in page and "field" in page
        assert viewer.field is None and "field" in viewer.field_error
        assert "Instances" in page  # the splat, cameras and tracks still served

        # What a click on frustum 3 runs: the browser's camera moves into view 3 and the image follows.
        sess = next(iter(viewer.sessions.values()))
        sess.safely(sess.jump, 3)
        np.testing.assert_allclose(sess.client.camera.position, viewer.cameras[3].center, atol=1e-6)
        assert sess.view == 3
        _wait(d, lambda b: "view 3" in b)
    finally:
        viewer.stop()
