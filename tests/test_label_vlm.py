"""The vlm labeller against a local stand-in speaking OpenAI's /v1/chat/completions (no network)."""

from __future__ import annotations

import base64
import io
import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest
from PIL import Image

from saaf.errors import SaafError
from saaf.labels.base import TrackViews
from saaf.labels.collage import make_collage, pick_frames
from saaf.labels.prompts import AMBIGUOUS_PROMPT, LABEL_PROMPT
from saaf.labels.vlm import HttpConfig, VlmConfig, VlmLabeller, parse_labels

GOOD = {"labels": [{"text": "red apple", "level": "specific"}, {"text": "fruit", "level": "supercategory"}]}


class StandIn(BaseHTTPRequestHandler):
    """Answers per ``server.script``: a list of modes consumed one request at a time (last one repeats)."""

    def log_message(self, *args) -> None:  # keep pytest output quiet
        pass

    def do_POST(self) -> None:
        srv = self.server
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        srv.requests.append({"path": self.path, "body": body, "auth": self.headers.get("Authorization")})
        mode = srv.script[min(len(srv.requests) - 1, len(srv.script) - 1)]
        if mode == "slow":
            time.sleep(1.5)
            mode = "ok"
        if mode.startswith("429"):  # "429" or "429:SECONDS" (with a Retry-After header)
            _, _, after = mode.partition(":")
            self._send(429, {"error": {"message": "slow down", "type": "x", "code": 429}}, after)
            return
        if mode in ("500", "401", "404", "400"):
            self._send(int(mode), {"error": {"message": f"stand-in {mode}", "type": "x", "code": mode}})
            return
        content = {"ok": json.dumps(GOOD), "fenced": "```json\n" + json.dumps(GOOD) + "\n```"}.get(
            mode, "Sure! Here are some labels: apple, fruit"
        )
        self._send(
            200,
            {
                "id": "x",
                "object": "chat.completion",
                "created": 0,
                "model": body["model"],
                "choices": [
                    {
                        "index": 0,
                        "finish_reason": "stop",
                        "message": {"role": "assistant", "content": content},
                    }
                ],
            },
        )

    def _send(self, code: int, obj: dict, retry_after: str = "") -> None:
        data = json.dumps(obj).encode()
        self.send_response(code)
        self.send_header("Content-Type", "application/json")
        if retry_after:
            self.send_header("Retry-After", retry_after)
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        try:
            self.wfile.write(data)
        except BrokenPipeError:  # the client gave up (the timeout test)
            pass


@pytest.fixture()
def server():
    srv = ThreadingHTTPServer(("127.0.0.1", 0), StandIn)
    srv.requests, srv.script = [], ["ok"]
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    yield srv
    srv.shutdown()
    srv.server_close()


def _views() -> TrackViews:
    rng = np.random.default_rng(0)
    masks, images = {}, {}
    for f in range(10):
        m = np.zeros((30, 40), bool)
        m[5 : 10 + f, 5 : 12 + f] = True
        masks[f] = m
        images[f] = rng.integers(1, 256, (30, 40, 3), dtype=np.uint8)
    areas = {f: int(m.sum()) for f, m in masks.items()}
    return TrackViews(4, areas, masks.__getitem__, images.__getitem__, scene=None)


def _url(srv, path: str = "/v1") -> str:
    return f"http://127.0.0.1:{srv.server_address[1]}{path}"


def _labeller(srv, path: str = "/v1", **http) -> VlmLabeller:
    """A labeller of the stand-in server; ``http``: HttpConfig settings (timeout, retries, ...)."""
    cfg = VlmConfig(base_url=_url(srv, path), model="stand-in", http=HttpConfig(**{"backoff": 0.01, **http}))
    return VlmLabeller(cfg, api_key="k")


def test_success_sends_prompts_and_collage(server):
    labels = _labeller(server, timeout=5).label(_views())
    assert [(x.text, x.level) for x in labels] == [("red apple", "specific"), ("fruit", "supercategory")]
    (req,) = server.requests
    assert req["path"] == "/v1/chat/completions" and req["auth"] == "Bearer k"
    msgs = req["body"]["messages"]
    assert msgs[0] == {"role": "system", "content": LABEL_PROMPT}
    assert msgs[1]["role"] == "system" and msgs[1]["content"].startswith(AMBIGUOUS_PROMPT)
    assert '"labels"' in msgs[1]["content"] and req["body"]["response_format"] == {"type": "json_object"}
    url = msgs[2]["content"][1]["image_url"]["url"]
    assert url.startswith("data:image/png;base64,")
    im = np.asarray(Image.open(io.BytesIO(base64.b64decode(url.split(",", 1)[1]))))
    assert im.shape == (512, 512, 3)  # four 256-px tiles
    assert "Please make about 100 labels" in AMBIGUOUS_PROMPT and "blacked-out silhouettes" in LABEL_PROMPT


def test_retry_after_500_then_success(server):
    server.script = ["500", "fenced"]
    labels = _labeller(server, timeout=5, retries=2).label(_views())
    assert len(labels) == 2 and len(server.requests) == 2


def test_malformed_json_is_a_clear_error_after_retries(server):
    server.script = ["junk"]
    with pytest.raises(SaafError, match="malformed answer: not JSON") as e:
        _labeller(server, timeout=5, retries=2).label(_views())
    assert len(server.requests) == 3 and "stand-in" in str(e.value)


def test_timeout(server):
    server.script = ["slow"]
    with pytest.raises(SaafError, match="timed out"):
        _labeller(server, timeout=0.3, retries=1).label(_views())
    assert len(server.requests) == 2


def test_http_500_and_401(server):
    server.script = ["500"]
    with pytest.raises(SaafError, match="HTTP 500"):
        _labeller(server, timeout=5, retries=1).label(_views())
    assert len(server.requests) == 2
    server.script, server.requests[:] = ["401"], []
    with pytest.raises(SaafError, match="HTTP 401"):
        _labeller(server, timeout=5, retries=3).label(_views())
    assert len(server.requests) == 1  # an auth error is not retried


def test_unreachable_endpoint():
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    lab = VlmLabeller(
        VlmConfig(base_url=f"http://127.0.0.1:{port}/v1", http=HttpConfig(retries=0, timeout=2)), api_key="k"
    )
    with pytest.raises(SaafError, match="unreachable"):
        lab.label(_views())
    with pytest.raises(SaafError, match="unreachable.*is the server running"):
        lab.probe()


def test_strict_parsing():
    assert [x.text for x in parse_labels('```\n{"labels": [{"text": "mug", "level": "category"}]}\n```')] == [
        "mug"
    ]
    for bad in [
        "",
        "[]",
        '{"labels": []}',
        '{"labels": [{"text": "mug", "level": "vague"}]}',
        '{"labels": [{"text": "", "level": "category"}]}',
        '{"labels": [{"text": "mug", "level": "category"}]} trailing',
        '{"names": ["mug"]}',
    ]:
        with pytest.raises(ValueError):
            parse_labels(bad)


def test_collage_frames_random_among_top_and_seeded():
    v = _views()
    a, b = pick_frames(v, 4, 8, seed=0), pick_frames(v, 4, 8, seed=0)
    assert a == b and len(a) == 4 and set(a) <= {9, 8, 7, 6, 5, 4, 3, 2}  # the 8 largest
    assert any(pick_frames(v, 4, 8, seed=s) != a for s in range(1, 6))
    col = make_collage(v, a, tile=64)
    assert col.shape == (128, 128, 3)
    # the tiles keep only masked pixels: a 64-px tile of a non-square mask has black padding rows
    assert col[:2, :64].max() == 0 and col[30:34, 20:40].any(axis=-1).all()


def test_missing_api_key_without_base_url(monkeypatch):
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    monkeypatch.delenv("OPENAI_BASE_URL", raising=False)
    with pytest.raises(SaafError, match="OPENAI_API_KEY"):
        VlmLabeller()
    monkeypatch.setenv("MY_KEY", "k2")
    assert VlmLabeller(VlmConfig(api_key_env="MY_KEY")).client.openai.api_key == "k2"


def test_label_stage_with_vlm_backend(server, tmp_path, monkeypatch):
    from saaf.labels import LabelsConfig, run_labels
    from test_encode import make_run

    monkeypatch.setenv("OPENAI_API_KEY", "secret-key")
    run = make_run(tmp_path)
    url = f"http://127.0.0.1:{server.server_address[1]}/v1"
    res = run_labels(
        run,
        LabelsConfig(
            backend="vlm",
            vlm=VlmConfig(base_url=url, model="stand-in", http=HttpConfig(timeout=5, retries=0)),
            # The stand-in names every track "red apple": touching ones would be merged as one object's
            # parts (tests/test_label_parts.py); here every track stays its own instance.
            merge_parts=False,
        ),
    )
    data = json.loads((run.path / "labels" / "labels.json").read_text())
    assert data["backend"] == "vlm" and data["simulated"] is False and not res.summary["simulated"]
    assert len(server.requests) == 4 and len(data["instances"]) == 4
    assert data["shared"]["red apple"] == [3, 5, 7, 9]  # the stand-in answers the same for every track
    assert "secret-key" not in (run.path / "run.json").read_text()
    assert {r["auth"] for r in server.requests} == {"Bearer secret-key"}


def test_rate_limit_honours_retry_after_without_using_retries(server):
    server.script = ["429:0.3", "429:0.3", "ok"]
    t0 = time.perf_counter()
    labels = _labeller(server, timeout=5, retries=0).label(_views())
    assert len(labels) == 2 and len(server.requests) == 3
    assert time.perf_counter() - t0 >= 0.6  # waited as the server asked, twice
    server.script, server.requests[:] = ["429:0.2"], []
    with pytest.raises(SaafError, match="still rate limited"):
        _labeller(server, timeout=5, retries=5, rate_limit_wait=0.5).label(_views())
    assert len(server.requests) == 3  # 0.2 + 0.2 s waited, a third wait would pass the 0.5 s budget


def test_404_hints_at_v1_and_probe_checks_the_endpoint(server):
    server.script = ["404"]
    with pytest.raises(SaafError, match="HTTP 404.*try --vlm.base-url .*/v1"):
        _labeller(server, path="", retries=2).label(_views())
    assert len(server.requests) == 1 and server.requests[0]["path"] == "/chat/completions"
    with pytest.raises(SaafError, match="one-token request.*/v1"):
        _labeller(server, path="").probe()
    server.script, server.requests[:] = ["401"], []
    with pytest.raises(SaafError, match="HTTP 401 to a one-token request.*api_key_env"):
        _labeller(server).probe()
    server.script = [
        "400"
    ]  # e.g. a model that refuses max_tokens: the endpoint, model and key still answered
    _labeller(server).probe()
    server.script, server.requests[:] = ["ok"], []
    _labeller(server).probe()
    (req,) = server.requests
    assert req["body"]["max_tokens"] == 1 and req["body"]["model"] == "stand-in"


def test_config_checks_and_provenance(monkeypatch):
    monkeypatch.setenv("OPENAI_BASE_URL", "http://example.invalid:9/v1")
    monkeypatch.setenv("SAAF_VLM_MODEL", "qwen2.5-vl")
    prov = VlmConfig().provenance()
    assert prov["base_url"] == "http://example.invalid:9/v1" and prov["model"] == "qwen2.5-vl"
    assert prov["prompts"].startswith("paper-json-")
    assert VlmConfig(model="m", base_url="http://h/v1/").provenance()["base_url"] == "http://h/v1"
    with pytest.raises(SaafError, match="vlm.base-url"):
        VlmConfig(base_url="localhost:8000")
    with pytest.raises(SaafError, match="vlm.num-frames"):
        VlmConfig(num_frames=0)
    # The transport settings are one nested config the client owns, checked and spelled once.
    with pytest.raises(SaafError, match="vlm.http.timeout"):
        HttpConfig(timeout=0)
    with pytest.raises(SaafError, match="vlm.http.retries"):
        HttpConfig(retries=-1)
    assert VlmConfig(http=HttpConfig(timeout=10)).http.timeout == 10.0 and VlmConfig().http.retries == 3


def test_label_stage_saves_each_answer_and_resumes(server, tmp_path, monkeypatch):
    from saaf.labels import LabelsConfig, run_labels
    from test_encode import make_run

    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    run = make_run(tmp_path)
    cfg = LabelsConfig(
        backend="vlm",
        vlm=VlmConfig(base_url=_url(server), model="stand-in", http=HttpConfig(timeout=5, retries=0)),
    )
    server.script = ["ok", "ok", "401"]  # the third track fails: the first two answers must survive
    with pytest.raises(SaafError, match="track 7: HTTP 401"):
        run_labels(run, cfg)
    assert len(server.requests) == 3
    server.script, server.requests[:] = ["ok"], []
    res = run_labels(run, cfg)
    assert len(server.requests) == 2  # only the tracks without an answer are asked again
    data = json.loads((run.path / "labels" / "labels.json").read_text())
    assert [i["track_id"] for i in data["instances"]] == [3, 5, 7, 9]
    prompts = cfg.vlm.provenance()["prompts"]
    assert data["labeller"] == {
        "backend": "vlm",
        "base_url": _url(server),
        "model": "stand-in",
        "prompts": prompts,
    }
    assert not res.skipped and run_labels(run, cfg).skipped
    # The model picked by the environment is part of the digest: another model reruns the stage.
    monkeypatch.setenv("SAAF_VLM_MODEL", "another")
    env_cfg = LabelsConfig(
        backend="vlm", vlm=VlmConfig(base_url=_url(server), http=HttpConfig(timeout=5, retries=0))
    )
    server.requests[:] = []
    assert not run_labels(run, env_cfg).skipped and len(server.requests) == 4
    assert {r["body"]["model"] for r in server.requests} == {"another"}
