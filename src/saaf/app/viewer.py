"""``saaf view RUN``: an interactive web viewer on viser (no hand-written WebGL).

The browser shows the fitted splat and the training cameras (click a frustum to look through it); a text box
sends queries and replies through :class:`saaf.query.Dialogue`, so the viewer asks and narrows exactly as
``saaf chat`` and ``saaf serve`` do. A specific answer highlights its Gaussians, draws its 3D box and centroid
in world coordinates and shows its mask on the current camera's image; an ambiguous query shows the question
and one button per candidate (label and thumbnail crop). Panels list the tracked instances, the session's
history, the ambiguity score against the calibrated threshold and the instance prototypes in 3-D.

Everything a browser sees is added through its own client handle (``client.scene`` / ``client.gui``), never
broadcast: a client that has not given the token (required beyond loopback, as ``saaf serve``) gets nothing
but the token box. The language field loads in the background so that the page is up at once and shows the
progress, or the error (a run without a field), while the splat and the cameras can already be looked at.
"""

from __future__ import annotations

import logging
import secrets
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import typer

from saaf.cli_kit import Flat, RunArg, add_command
from saaf.errors import SaafError
from saaf.query.config import QueryConfig

log = logging.getLogger("saaf.viewer")

HIGHLIGHT = (255, 0, 255)  # the colour saaf's mask overlays use (LanguageField.overlay)
MAX_SLOTS = 8  # candidate buttons kept ready; more candidates are still named in the question
HISTORY_SHOWN = 20


@dataclass
class ViewerConfig:
    """Settings of ``saaf view``.

    Attributes:
        port: TCP port (0: any free one); a busy one is refused, as by 'saaf serve'.
        host: Interface to bind; anything beyond loopback needs a token.
        token: The secret a browser must type before it sees anything (default: $SAAF_TOKEN); required
            beyond loopback.
        view: The camera the page opens in (default: the first held-out view).
        query: How the run is queried (field, autoencoder, decision, retrieval).
        thumb: Side of the thumbnail crops in pixels.
    """

    port: int = 8080
    host: str = "127.0.0.1"
    token: str | None = None
    view: int | None = None
    query: Flat[QueryConfig] = field(default_factory=QueryConfig)
    thumb: int = 96

    def __post_init__(self) -> None:
        if not 0 <= int(self.port) < 65536:
            raise SaafError("--port", f"must be in 0..65535 (0: any free port), got {self.port}")
        if not self.host or not self.host.strip():
            raise SaafError("--host", "empty host")
        if self.token is not None and not self.token.strip():
            raise SaafError("--token", "empty token")
        if self.view is not None and self.view < 0:
            raise SaafError("--view", f"must be >= 0, got {self.view}")
        if not 16 <= int(self.thumb) <= 512:
            raise SaafError("--thumb", f"must be in 16..512 pixels, got {self.thumb}")


# ---- the token rule and the address ---------------------------------------------------------------------
def required_token(host: str, token: str | None) -> str | None:
    """The token browsers must type: ``saaf serve``'s rule (``--token`` or $SAAF_TOKEN, optional on
    loopback, required beyond it), from the server module so that both commands keep one rule."""
    from saaf.app.server import resolve_token

    return resolve_token(host, token)


def free_port(host: str, port: int) -> int:
    """``port`` once it is known to be free on ``host`` (0: a free one), else one SaafError line, as
    ``saaf serve`` gives; viser itself would quietly move to the next port, or retry forever on a host
    that is not this machine's."""
    from saaf.app.server import bind_socket

    if port == 0:
        try:
            family = socket.getaddrinfo(host, 0, type=socket.SOCK_STREAM)[0][0]
        except (socket.gaierror, UnicodeError) as e:
            raise SaafError("--host", f"cannot bind to {host!r}: {e}") from None
        with socket.socket(family, socket.SOCK_STREAM) as s:
            try:
                s.bind((host, 0))
            except OSError as e:
                raise SaafError("--host", f"cannot bind to {host!r}: {e.strerror or e}") from None
            return int(s.getsockname()[1])
    bind_socket(host, port).close()
    return port


# ---- scene geometry for viser ----------------------------------------------------------------------------
def splat_arrays(gaussians: Any) -> dict[str, np.ndarray]:
    """What viser's ``add_gaussian_splats`` takes, from a :class:`saaf.splat.Gaussians`: centers [N, 3],
    covariances [N, 3, 3] = R diag(s^2) R^T, rgbs [N, 3] in 0..1 (the view-independent SH band) and
    opacities [N, 1]."""
    import torch

    from saaf.splat.sh import C0
    from saaf.splat.torch_ref import quat_to_rotmat

    with torch.no_grad():
        a = gaussians.activated()
        R = quat_to_rotmat(a["quats"])
        cov = R @ torch.diag_embed(a["scales"] ** 2) @ R.transpose(-1, -2)
        rgb = (0.5 + C0 * gaussians.sh0[:, 0, :]).clamp(0.0, 1.0)
    return {
        "centers": a["means"].numpy().astype(np.float32),
        "covariances": cov.numpy().astype(np.float32),
        "rgbs": rgb.numpy().astype(np.float32),
        "opacities": a["opacities"].numpy().astype(np.float32)[:, None],
    }


def tinted(rgbs: np.ndarray) -> np.ndarray:
    """Colours [N, 3] in 0..1 moved 40 % towards the highlight colour, as the 2-D mask overlays are."""
    return (0.6 * rgbs + 0.4 * np.asarray(HIGHLIGHT, np.float32) / 255.0).astype(np.float32)


def box_edges(box: np.ndarray) -> np.ndarray:
    """[12, 2, 3] end points of the edges of an axis-aligned box ``[[min], [max]]`` (world)."""
    lo, hi = np.asarray(box, np.float64)
    corners = np.array([[(hi if (k >> a) & 1 else lo)[a] for a in range(3)] for k in range(8)])
    # Corners k and k | (1 << a) differ along axis a only: one edge per (corner without bit a, axis).
    return np.array(
        [[corners[k], corners[k | (1 << a)]] for a in range(3) for k in range(8) if not k >> a & 1]
    )


def camera_pose(camera: Any) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(wxyz, position, vertical fov in radians, aspect) of a saaf camera. viser's frusta and viewport use
    OpenCV axes, as saaf's ``c2w`` does, so the rotation carries over unchanged."""
    from saaf.scene.formats.colmap import rotmat_to_qvec

    c2w = camera.c2w
    fov = 2.0 * float(np.arctan(camera.height / (2.0 * camera.fy)))
    return rotmat_to_qvec(c2w[:3, :3]), c2w[:3, 3].copy(), fov, camera.width / camera.height


def up_direction(cameras: list[Any]) -> np.ndarray:
    """The scene's up: the mean of the cameras' up vectors (-y of OpenCV axes). Captures are taken upright,
    so this holds for scenes whose world is not z-up (COLMAP's often is not)."""
    ups = np.stack([-c.c2w[:3, 1] for c in cameras])
    up = ups.mean(axis=0)
    n = np.linalg.norm(up)
    return up / n if n > 1e-9 else np.array([0.0, 0.0, 1.0])


def prototype_projection(codes: np.ndarray) -> np.ndarray:
    """[d, 3] basis to draw d-dim codes in 3-D: the top right-singular vectors of the prototypes, not
    centred, so that the origin (where ambiguous text lands) stays at the origin. d <= 3 is padded."""
    codes = np.asarray(codes, np.float64)
    d = codes.shape[1]
    if d <= 3:
        return np.eye(d, 3)
    _, _, vt = np.linalg.svd(codes, full_matrices=False)
    return vt[:3].T


def thumbnail(image: np.ndarray, mask: np.ndarray, size: int) -> np.ndarray:
    """[size, size, 3] uint8 crop of ``mask`` in ``image`` (LangSplat-style square crop, black around)."""
    from saaf.features.crops import square_crop

    img = image if image.dtype == np.uint8 else (np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8)
    return square_crop(img, mask, size)


def _fmt_vec(v: np.ndarray | None) -> str:
    return "–" if v is None else "(" + ", ".join(f"{x:+.3f}" for x in np.asarray(v).ravel()) + ")"


def _error_text(exc: BaseException) -> str:
    if isinstance(exc, SaafError):
        return str(exc)
    return f"internal error: {type(exc).__name__}: {exc}"


# ---- the viewer ------------------------------------------------------------------------------------------
class Viewer:
    """One run served to any number of browsers, each with its own dialogue and view.

    ``start()`` binds the server and loads the language field in the background; ``ready`` is set when the
    field is loaded or has failed (``field_error`` then says why). Field computations are serialised by one
    lock, as in ``saaf serve`` (renders and the feature-map cache are not shared safely between threads).
    """

    def __init__(self, run: str | Path, cfg: ViewerConfig | None = None) -> None:
        from saaf.pipeline import Run

        self.cfg = cfg or ViewerConfig()
        self.token = required_token(self.cfg.host, self.cfg.token)
        self.run = Run.open(run)
        self.scene = self.run.scene()
        n = len(self.scene.frames)
        if self.cfg.view is not None and self.cfg.view >= n:
            raise SaafError("--view", f"view {self.cfg.view} out of range; the scene has views 0..{n - 1}")
        held_out = self.scene.split()[1]  # the run's own split (its test_every, or its split files)
        self.start_view = self.cfg.view if self.cfg.view is not None else (held_out[0] if held_out else 0)
        self.cameras = [f.camera for f in self.scene.frames]
        self.up = up_direction(self.cameras)
        centers = np.stack([c.center for c in self.cameras])
        spread = float(np.median(np.linalg.norm(centers - centers.mean(axis=0), axis=1)))
        self.frustum_scale = max(0.08 * spread, 1e-3)
        self.center = centers.mean(axis=0)
        self.lock = threading.Lock()
        self.field: Any = None
        self.field_error: str | None = None
        self.ready = threading.Event()
        self.splat: dict[str, np.ndarray] | None = None
        self.splat_error: str | None = None
        self.tracks: Any = None
        self.track_error: str | None = None
        self.labels: dict[int, str] = {}
        self.thumbs: dict[int, np.ndarray] = {}
        self.frame_thumbs: list[np.ndarray] = []
        self.sessions: dict[int, Session] = {}
        self.server: Any = None
        self._load_static()

    # -- loading ------------------------------------------------------------------------------------------
    def _load_static(self) -> None:
        """The splat, the tracks and their thumbnails: what the page shows before the field is ready. A
        missing part becomes a message in the page, not a refusal to start."""
        from PIL import Image

        from saaf.calibration.labels import most_specific_label
        from saaf.labels import labels_by_track, read_labels
        from saaf.splat import Gaussians
        from saaf.tracks import TrackSet

        try:
            self.splat = splat_arrays(Gaussians.load(self.run.require("splat")))
            self.center = np.median(self.splat["centers"], axis=0)
        except SaafError as e:
            self.splat_error = str(e)
        for i in range(len(self.scene.frames)):
            img = (np.clip(self.scene.load_image(i), 0, 1) * 255 + 0.5).astype(np.uint8)
            w = 96
            h = max(1, round(w * img.shape[0] / img.shape[1]))
            self.frame_thumbs.append(np.asarray(Image.fromarray(img).resize((w, h), Image.BILINEAR)))
        try:
            self.tracks = TrackSet.load(self.run.require("tracks"))
        except SaafError as e:
            self.track_error = str(e)
            return
        labels: dict[int, list[dict[str, str]]] = {}
        labels_dir = self.run.stage_dir("labels")
        if (labels_dir / "labels.json").is_file():
            try:
                labels = labels_by_track(read_labels(labels_dir))
            except SaafError as e:
                self.track_error = str(e)
        for t in self.tracks.tracks:
            self.labels[t.id] = most_specific_label(labels.get(t.id, []), t.id)
            img = self.scene.load_image(t.best_frame)
            mask = self.tracks.mask(t.id, t.best_frame)
            if mask.any():
                self.thumbs[t.id] = thumbnail(img, mask, self.cfg.thumb)

    def _load_field(self) -> None:
        t0 = time.perf_counter()
        try:
            lf = self.cfg.query.setup(self.run)
            # The text encoder's first call loads its weights (~24 s for CLIP on 2 CPUs): made now, so that
            # "ready" means a query is answered at once.
            lf.encode(lf.names[int(lf.track_ids[0])] if len(lf.track_ids) else "object")
            self.field = lf
            self.labels.update({int(t): lf.names[int(t)] for t in lf.track_ids})
            log.info("language field loaded in %.1f s", time.perf_counter() - t0)
        except Exception as e:  # shown in every page; the viewer stays up for the splat and the cameras
            if not isinstance(e, SaafError):
                log.exception("loading the language field failed")
            self.field_error = _error_text(e)
        finally:
            self.ready.set()
        for sess in list(self.sessions.values()):
            sess.safely(sess.field_ready)

    # -- serving ------------------------------------------------------------------------------------------
    def start(self) -> Any:
        """Bind the viser server (returns it) and start loading the field."""
        import viser

        port = free_port(self.cfg.host, self.cfg.port)
        self.server = viser.ViserServer(host=self.cfg.host, port=port, verbose=False)
        # The page opens looking through the start camera (only the pose is broadcast, never the run).
        wxyz, pos, fov, _ = camera_pose(self.cameras[self.start_view])
        forward = self.cameras[self.start_view].c2w[:3, 2]
        ic = self.server.initial_camera
        ic.position, ic.look_at, ic.up, ic.fov = (
            pos,
            pos + forward * self.look_distance(pos, forward),
            self.up,
            fov,
        )
        self.server.gui.configure_theme(control_width="large", dark_mode=False, show_logo=False)
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(lambda client: self.sessions.pop(client.client_id, None))
        threading.Thread(target=self._load_field, name="saaf-view-load", daemon=True).start()
        return self.server

    def look_distance(self, pos: np.ndarray, forward: np.ndarray) -> float:
        """Depth of the scene's centre along a camera's axis: the orbit point after a jump, so that dragging
        turns about the objects rather than about the camera."""
        dist = float(np.dot(self.center - pos, forward))
        return dist if dist > 1e-6 else self.frustum_scale / 0.08

    @property
    def port(self) -> int:
        return int(self.server.get_port())

    def url(self) -> str:
        host = self.cfg.host
        shown = "127.0.0.1" if host in ("0.0.0.0", "::") else (f"[{host}]" if ":" in host else host)
        return f"http://{shown}:{self.port}/"

    def _connect(self, client: Any) -> None:
        sess = Session(self, client)
        self.sessions[client.client_id] = sess
        sess.safely(sess.open)

    def stop(self) -> None:
        if self.server is not None:
            self.server.stop()


class Session:
    """One browser: its token gate, panels, dialogue, current view and history."""

    def __init__(self, viewer: Viewer, client: Any) -> None:
        self.v = viewer
        self.client = client
        self.view = viewer.start_view
        self.dialogue: Any = None
        self.result: Any = None  # the QueryResult on display
        self.history: list[tuple[str, str]] = []
        self.scores: list[tuple[str, float, bool]] = []
        self.built = False
        self.selection: list[Any] = []  # scene handles of the answer or the question on display
        self.failures = 0
        self._gui_lock = threading.RLock()

    # -- errors ---------------------------------------------------------------------------------------------
    def safely(self, fn: Any, *args: Any) -> None:
        """Run a callback, one at a time per browser (viser calls them from a thread pool, and two quick
        clicks must not interleave one dialogue); a failure is shown in the page (and logged when
        unexpected), never lost."""
        with self._gui_lock:
            try:
                fn(*args)
            except Exception as e:
                if not isinstance(e, SaafError):
                    log.exception("viewer callback failed")
                self.show_error(_error_text(e))

    def show_error(self, text: str) -> None:
        if self.built:
            self.error_md.content = f"**error:** {text}"
            self.error_md.visible = True
            self.busy.visible = False
        self.client.add_notification("error", text, color="red", auto_close_seconds=12.0)

    def _clear_error(self) -> None:
        self.error_md.visible = False

    # -- opening --------------------------------------------------------------------------------------------
    def open(self) -> None:
        if self.v.token is None:
            self.build()
            return
        gui = self.client.gui
        self.gate_md = gui.add_markdown("This viewer needs the token it was started with.")
        self.gate_text = gui.add_text("token", "")
        self.gate_btn = gui.add_button("Unlock")
        self.gate_btn.on_click(lambda _: self.safely(self._unlock))

    def _unlock(self) -> None:
        given = self.gate_text.value.strip()
        if not secrets.compare_digest(given.encode(), str(self.v.token).encode()):
            self.failures += 1
            time.sleep(min(self.failures, 5))  # slows guessing; each browser has its own thread
            raise SaafError("token", "wrong token")
        for h in (self.gate_md, self.gate_text, self.gate_btn):
            h.remove()
        self.build()

    def build(self) -> None:
        """Scene and panels of this browser."""
        v, gui, scene = self.v, self.client.gui, self.client.scene
        with self._gui_lock:
            scene.set_up_direction(tuple(float(x) for x in v.up))
            if v.splat is not None:
                scene.add_gaussian_splats("/splat", **v.splat)
            for i, cam in enumerate(v.cameras):
                wxyz, pos, fov, aspect = camera_pose(cam)
                fr = scene.add_camera_frustum(
                    f"/cameras/view_{i:03d}", fov=fov, aspect=aspect, scale=v.frustum_scale,
                    thickness=0.05 * v.frustum_scale, color=(40, 90, 200), image=v.frame_thumbs[i],
                    wxyz=wxyz, position=pos,
                )  # fmt: skip
                fr.on_click(lambda _, i=i: self.safely(self.jump, i))

            run_name = v.run.path.name
            self.title_md = gui.add_markdown(f"**saaf view** · run `{run_name}` · {len(v.cameras)} views")
            self.error_md = gui.add_markdown("", visible=False)
            self.status_md = gui.add_markdown("")
            self.busy = gui.add_progress_bar(100.0, animated=True, visible=False)
            tabs = gui.add_tab_group()
            with tabs.add_tab("Ask"):
                self.text = gui.add_text("query or reply", "", hint="e.g. 'the green apple', then a reply")
                self.send = gui.add_button("Send", disabled=True)
                self.send.on_click(lambda _: self.safely(self.on_send))
                self.answer_md = gui.add_markdown("")
                self.slots = []
                for _ in range(MAX_SLOTS):
                    img = gui.add_image(np.zeros((8, 8, 3), np.uint8), visible=False)
                    btn = gui.add_button("candidate", visible=False)
                    self.slots.append((img, btn))
                for k, (_, btn) in enumerate(self.slots, 1):
                    btn.on_click(lambda _, k=k: self.safely(self.on_say, str(k)))
                self.result_md = gui.add_markdown("")
                self.view_img = gui.add_image(self._view_image(None), label=f"view {self.view}")
                with gui.add_folder("History"):
                    self.history_md = gui.add_markdown("*nothing asked yet*")
            with tabs.add_tab("Instances"):
                self._instance_panel()
            with tabs.add_tab("Feature space"):
                self.score_plot = gui.add_plotly(self._score_figure(), aspect=1.4)
                self.space_plot = gui.add_plotly(self._space_figure(), aspect=1.0)
            self.built = True
        errors = [e for e in (v.splat_error, v.track_error) if e]
        if errors:
            self.show_error(" · ".join(errors))
        self.jump(self.view)
        if v.ready.is_set():
            self.field_ready()
        else:
            self.status_md.content = "loading the language field (encoder, feature space, features)…"
            self.busy.visible = True

    def _instance_panel(self) -> None:
        v, gui = self.v, self.client.gui
        if v.tracks is None:
            gui.add_markdown(f"no tracks: {v.track_error}")
            return
        gui.add_markdown(f"{len(v.tracks.tracks)} tracked instances · click one to show it")
        for t in v.tracks.tracks:
            label = v.labels.get(t.id, f"object {t.id}")
            if t.id in v.thumbs:
                gui.add_image(v.thumbs[t.id], label=f"{label} · track {t.id}")
            kind = ", background" if v.tracks.kind(t.id) == "background" else ""
            btn = gui.add_button(
                f"show {label} (track {t.id}, {t.num_frames} frames, best {t.best_frame}{kind})"
            )
            btn.on_click(lambda _, tid=t.id: self.safely(self.on_instance, tid))

    def field_ready(self) -> None:
        if not self.built:
            return
        v = self.v
        self.busy.visible = False
        if v.field is None:
            self.status_md.content = "queries unavailable: the language field did not load"
            self.show_error(str(v.field_error))
            return
        from saaf.query import Dialogue

        lf = v.field
        self.dialogue = Dialogue(lf, view=self.view)
        note = (
            " · image encoder **simulated** (offline preset)"
            if getattr(lf.encoder, "simulated", False)
            else ""
        )
        self.status_md.content = (
            f"ready · {len(lf.features)} Gaussians · {len(lf.track_ids)} instances · "
            f"decision {lf.decision.rule} ({lf.decision.name}, threshold {lf.decision.cut:.3f}){note}"
        )
        self.send.disabled = False
        self.space_plot.figure = self._space_figure()

    # -- actions ------------------------------------------------------------------------------------------
    def on_send(self) -> None:
        text = self.text.value.strip()
        if not text:
            raise SaafError("query", "type a query or a reply first")
        self.on_say(text)
        self.text.value = ""

    def on_say(self, text: str) -> None:
        """One utterance through the dialogue: a query, a typed reply, or a candidate button's number."""
        if self.dialogue is None:
            raise SaafError("query", self.v.field_error or "the language field is still loading")
        t0 = time.perf_counter()
        self._clear_error()
        self.busy.visible = True
        try:
            with self.v.lock:
                turn = self.dialogue.say(text)
        finally:
            self.busy.visible = False
        self.history.append((text, turn.text))
        res = turn.result
        if res is not None and res.text and turn.kind != "none":
            self.scores.append((res.text, float(res.score), bool(res.ambiguous)))
        self.answer_md.content = f"**saaf:** {turn.text}"
        ans = getattr(turn, "answer", None)
        if ans is not None and not ans.parse.plain:  # the parse the answer followed (docs/QUERIES.md)
            p = ans.parse
            rels = ", ".join(r.describe() for r in p.relations) or "–"
            self.answer_md.content += (
                f"  \nparse: head **{p.head or 'any object'}** · {p.quantifier} · relation {rels}"
                + (f" · not {', '.join(p.negations)}" if p.negations else "")
            )
        if turn.kind == "question":
            self._show_question(turn)
        else:
            self._hide_slots()
            many = ans.instances if ans is not None and len(ans.instances) > 1 else None
            self._show_result(res if turn.kind == "answer" else None, instances=many)
        self._refresh_panels()
        log.info("%r answered in %.0f ms: %s", text, (time.perf_counter() - t0) * 1e3, turn.text)

    def on_instance(self, track_id: int) -> None:
        if self.v.field is None:
            raise SaafError("instance", self.v.field_error or "the language field is still loading")
        self._clear_error()
        with self.v.lock:
            res = self.v.field.query_instance(track_id, view=self.view)
        self.history.append((f"[show track {track_id}]", f"shown: {res.text} (track {track_id})"))
        self.answer_md.content = f"**shown:** {res.text} (track {track_id})"
        self._hide_slots()
        self._show_result(res)
        self._refresh_panels()

    def jump(self, view: int) -> None:
        """Look through camera ``view`` and show the current answer's mask in it."""
        cam = self.v.cameras[view]
        wxyz, pos, fov, _ = camera_pose(cam)
        forward = cam.c2w[:3, 2]
        # The browser reports its camera just after connecting; viser's setters need that state first.
        t0 = time.monotonic()
        while self.client.camera.update_timestamp == 0.0 and time.monotonic() - t0 < 10.0:
            time.sleep(0.05)
        dist = self.v.look_distance(pos, forward)
        with self.client.atomic():
            self.client.camera.fov = fov
            self.client.camera.up_direction = tuple(float(x) for x in self.v.up)
            self.client.camera.position = pos
            self.client.camera.look_at = pos + forward * dist
            self.client.camera.wxyz = wxyz
        self.view = view
        if self.dialogue is not None:
            self.dialogue.view = view
        mask = None
        if self.result is not None and self.v.field is not None:
            with self.v.lock:
                res = self.result
                mask = res.mask if res.view == view else self.v.field.query_code(res.code, view).mask
        if self.built:
            self.view_img.image = self._view_image(mask)
            self.view_img.label = f"view {view}" + ("" if mask is None else f" · mask {int(mask.sum())} px")

    # -- display ------------------------------------------------------------------------------------------
    def _view_image(self, mask: np.ndarray | None) -> np.ndarray:
        v = self.v
        if v.field is not None:
            with v.lock:
                return v.field.overlay(self.view, mask)
        return (np.clip(v.scene.load_image(self.view), 0, 1) * 255 + 0.5).astype(np.uint8)

    def _hide_slots(self) -> None:
        for img, btn in self.slots:
            img.visible = False
            btn.visible = False

    def _show_question(self, turn: Any) -> None:
        self._hide_slots()
        for k, cand in enumerate(turn.candidates[:MAX_SLOTS]):
            img, btn = self.slots[k]
            btn.label = f"{k + 1}. {cand.label} (track {cand.track_id})"
            btn.visible = True
            if cand.track_id in self.v.thumbs:
                img.image = self.v.thumbs[cand.track_id]
                img.label = f"{k + 1}. {cand.label}"
                img.visible = True
        # The candidates' own boxes, so that the question can be answered by looking at the scene.
        self._clear_selection()
        with self.v.lock:
            located = [(c, self.v.field.query_instance(c.track_id)) for c in turn.candidates]
        for k, (cand, r) in enumerate(located, 1):
            if r.box is not None:
                self._draw_box(f"/selection/candidate_{k}", r.box, (255, 170, 0), f"{k}. {cand.label}")
        self.result = None
        self.result_md.content = (
            f"ambiguous (score {turn.result.score:.3f} > threshold {turn.result.threshold:.3f}, "
            f"{turn.result.scorer}): "
            "pick a candidate or type a reply"
        )
        self.view_img.image = self._view_image(None)
        self.view_img.label = f"view {self.view}"

    def _clear_selection(self) -> None:
        for h in self.selection:
            h.remove()
        self.selection = []

    def _draw_box(self, name: str, box: np.ndarray, color: tuple[int, int, int], text: str) -> None:
        lo, hi = np.asarray(box[0]), np.asarray(box[1])
        scene = self.client.scene
        above = (lo + hi) / 2 + np.asarray(self.v.up) * float((hi - lo).max())
        self.selection += [
            scene.add_box(
                name, color=color, dimensions=tuple(hi - lo), wireframe=True, position=(lo + hi) / 2
            ),
            scene.add_label(f"{name}_label", text, position=above),
        ]

    def _show_result(self, res: Any, instances: list[Any] | None = None) -> None:
        """Tint the answer's Gaussians and draw its box and centroid; an answer of several ``instances``
        (a plural, a count) draws one box per instance instead of the box around them all."""
        v = self.v
        self._clear_selection()
        self.result = res
        if res is None:
            self.result_md.content = "nothing selected"
            self.view_img.image = self._view_image(None)
            self.view_img.label = f"view {self.view}"
            return
        if v.splat is not None and len(v.splat["centers"]) == len(v.field.features) and len(res.gaussians):
            # A tinted copy of the selected Gaussians over the splat: a few hundred Gaussians to send, where
            # recolouring the whole splat costs the browser a full re-upload and re-sort per answer.
            sel = {k: a[res.gaussians] for k, a in v.splat.items()}
            sel["rgbs"] = tinted(sel["rgbs"])
            self.selection.append(self.client.scene.add_gaussian_splats("/selection/gaussians", **sel))
        for k, inst in enumerate(instances or [], 1):
            if inst.result.box is not None:
                self._draw_box(f"/selection/instance_{k}", inst.result.box, HIGHLIGHT, f"{k}. {inst.label}")
        if res.box is not None and not instances:
            self._draw_box("/selection/box", res.box, HIGHLIGHT, f"{v.labels.get(res.track_id, res.text)}")
            radius = max(float(np.max(res.box[1] - res.box[0])) * 0.06, 1e-3)
            self.selection.append(
                self.client.scene.add_icosphere(
                    "/selection/centroid", radius=radius, color=(255, 255, 0), position=res.centroid
                )
            )
        if res.view == self.view:
            mask = res.mask
        else:
            with v.lock:
                mask = v.field.query_code(res.code, self.view).mask
        pixels = "–" if mask is None else f"{int(mask.sum())} px in view {self.view}"
        lo, hi = (None, None) if res.box is None else res.box
        self.result_md.content = "\n".join(
            [
                f"**track {res.track_id}** · {v.labels.get(res.track_id, res.text)} · "
                f"ambiguity {res.score:.3f} (threshold {res.threshold:.3f}, {res.scorer})",
                "",
                f"- box min {_fmt_vec(lo)} m",
                f"- box max {_fmt_vec(hi)} m",
                f"- centroid {_fmt_vec(res.centroid)} m",
                f"- {len(res.gaussians)} Gaussians · mask {pixels}",
                "- ms: " + ", ".join(f"{k} {t:.1f}" for k, t in res.timings.items()),
            ]
        )
        self.view_img.image = self._view_image(mask)
        self.view_img.label = f"view {self.view}" + ("" if mask is None else f" · mask {int(mask.sum())} px")

    def _refresh_panels(self) -> None:
        lines = [f"{k}. **you:** {u}  \n   **saaf:** {s}" for k, (u, s) in enumerate(self.history, 1)]
        self.history_md.content = "\n".join(lines[-HISTORY_SHOWN:])
        self.score_plot.figure = self._score_figure()
        self.space_plot.figure = self._space_figure()

    def _score_figure(self) -> Any:
        import plotly.graph_objects as go

        fig = go.Figure()
        lf = self.v.field
        shown = self.scores[-12:]
        if shown:
            fig.add_bar(
                x=[f"{k}. {t[:18]}" for k, (t, _, _) in enumerate(shown, len(self.scores) - len(shown) + 1)],
                y=[s for _, s, _ in shown],
                marker_color=["#e07b00" if a else "#2a7ab9" for _, _, a in shown],
            )
        if lf is not None:
            # The cut of the decision the scores were made by (0 for the fused score, not the scorer's).
            fig.add_hline(
                y=lf.decision.cut, line_dash="dash", annotation_text=f"threshold ({lf.decision.name})"
            )
        fig.update_layout(
            title="ambiguity score (orange: ambiguous)", margin=dict(l=30, r=10, t=40, b=60),
            showlegend=False, height=300,
        )  # fmt: skip
        return fig

    def _space_figure(self) -> Any:
        import plotly.graph_objects as go

        fig = go.Figure()
        lf = self.v.field
        if lf is not None:
            basis = prototype_projection(lf.prototypes)
            p = lf.prototypes @ basis
            fig.add_scatter3d(
                x=p[:, 0], y=p[:, 1], z=p[:, 2], mode="markers+text", name="instances",
                text=[f"{lf.names[int(t)]} ({int(t)})" for t in lf.track_ids], marker=dict(size=4),
            )  # fmt: skip
            fig.add_scatter3d(x=[0], y=[0], z=[0], mode="markers", name="origin",
                              marker=dict(size=3, color="black", symbol="cross"))  # fmt: skip
            if self.result is not None or (self.dialogue is not None and self.dialogue.pending is not None):
                res = self.result if self.result is not None else self.dialogue.pending
                q = np.asarray(res.code, np.float64) @ basis
                marker = dict(size=6, color="#d000d0", symbol="diamond")
                fig.add_scatter3d(
                    x=[q[0]], y=[q[1]], z=[q[2]], mode="markers+text", name="query", text=[res.text],
                    marker=marker,
                )  # fmt: skip
        fig.update_layout(
            title="instance prototypes (codes, 3 principal axes)", margin=dict(l=0, r=0, t=40, b=0),
            showlegend=False, height=360,
        )  # fmt: skip
        return fig


# ---- the command -----------------------------------------------------------------------------------------
def serve_viewer(run: str | Path, cfg: ViewerConfig) -> None:
    """Start the viewer, print its address, and serve until interrupted."""
    viewer = Viewer(run, cfg)
    viewer.start()
    typer.echo(f"saaf view: {viewer.url()}  (Ctrl-C stops)", err=False)
    if viewer.token is not None:
        typer.echo("note: browsers must type the token before they see the run", err=True)
    for problem in (viewer.splat_error, viewer.track_error):  # the page says it too; so does the terminal
        if problem:
            typer.echo(f"warning: {problem}", err=True)
    try:
        viewer.ready.wait()
        if viewer.field_error:
            typer.echo(f"warning: queries are off: {viewer.field_error}", err=True)
        while True:
            time.sleep(3600)
    finally:
        viewer.stop()


def view(run: RunArg, /, config: Flat[ViewerConfig] = ViewerConfig()) -> None:
    """Web viewer on viser: the splat, the cameras, queries with clarification, instances, the space.

    Args:
        run: Run folder (a fitted splat at least; queries need the field).
        config: The viewer's settings.
    """
    serve_viewer(run, config)


def register(app: typer.Typer) -> None:
    add_command(app, "view", view)
