"""Labels from a vision-language model over any OpenAI-compatible chat endpoint (GPT-4o as in the paper,
or a local server such as Ollama or vLLM), with the paper's two system prompts and a strict JSON answer."""

from __future__ import annotations

import email.utils
import json
import logging
import os
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

from saaf.errors import SaafError
from saaf.labels.base import LEVELS, Label, Labeller, TrackViews, dedupe
from saaf.labels.collage import make_collage, pick_frames, png_data_url
from saaf.labels.prompts import AMBIGUOUS_PROMPT, JSON_INSTRUCTION, LABEL_PROMPT, PROMPT_VERSION, USER_TEXT
from saaf.pipeline import check_fields, option_name

log = logging.getLogger(__name__)

DEFAULT_VLM_MODEL = "gpt-4o"
OPENAI_BASE_URL = "https://api.openai.com/v1"
_FENCE = re.compile(r"^```(?:json)?\s*(.*?)\s*```$", re.DOTALL)
T = TypeVar("T")


def read_json_answer(content: str | None) -> Any:
    """The JSON value of a chat answer; ValueError when it is empty or not JSON. One enclosing markdown
    code fence is tolerated (many servers add it even when told not to)."""
    if not content or not content.strip():
        raise ValueError("empty answer")
    text = content.strip()
    fenced = _FENCE.match(text)
    if fenced:
        text = fenced.group(1)
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"not JSON ({e.msg} at column {e.colno}): {text[:80]!r}") from None


def parse_labels(content: str | None) -> list[Label]:
    """Parse ``{"labels": [{"text": str, "level": one of LEVELS}, ...]}``; raises ValueError otherwise
    (:func:`read_json_answer`; anything that is not exactly that schema is rejected)."""
    obj = read_json_answer(content)
    if not isinstance(obj, dict) or not isinstance(obj.get("labels"), list):
        raise ValueError('expected an object with a "labels" list')
    out = []
    for k, item in enumerate(obj["labels"]):
        if not isinstance(item, dict) or not isinstance(item.get("text"), str) or not item["text"].strip():
            raise ValueError(f'labels[{k}] has no "text" string')
        if item.get("level") not in LEVELS:
            raise ValueError(f"labels[{k}] has level {item.get('level')!r}, not one of {', '.join(LEVELS)}")
        out.append(Label(item["text"].strip(), item["level"]))
    if not out:
        raise ValueError("no labels")
    return dedupe(out)


@dataclass
class HttpConfig:
    """How the VLM client talks to its endpoint: the time a request gets and what a failure costs. The
    labels do not depend on it; :class:`ChatClient` owns it.

    Attributes:
        timeout: seconds per request.
        retries: retries per instance after transport errors, HTTP 408/409/5xx and malformed answers, with
            exponential backoff from ``backoff`` seconds.
        backoff: see retries.
        rate_limit_wait: seconds an instance may wait in total on HTTP 429 (rate limited), honouring the
            server's Retry-After; 429s do not use up ``retries``.
    """

    timeout: float = field(default=120.0, metadata={"above": 0.0})
    retries: int = 3
    backoff: float = 1.0
    rate_limit_wait: float = 600.0

    def __post_init__(self) -> None:
        # Every number >= 0 unless its field says otherwise; timeout 10 and 10.0 are one digest.
        check_fields(self, lambda name: option_name(f"vlm.http.{name}"), lo=0.0)


@dataclass
class VlmConfig:
    """The VLM labeller's settings (any OpenAI-compatible chat endpoint that takes images).

    Attributes:
        base_url: endpoint, ending in /v1 for most servers (http://localhost:11434/v1 for Ollama,
            http://localhost:8000/v1 for vLLM); None reads $OPENAI_BASE_URL, else OpenAI's.
        model: model name; None reads $SAAF_VLM_MODEL, else gpt-4o.
        api_key_env: the environment variable holding the API key (the key itself is never part of a
            config, so it never enters run.json); a local server without auth needs none.
        num_frames: views in the collage, drawn at random among the ``pool`` largest-area views.
        pool: see num_frames.
        tile: pixels per collage tile.
        http: how requests are made: timeout, retries, backoff and the rate-limit budget.
        temperature: sampling temperature.
        json_mode: ask for ``response_format={"type": "json_object"}`` (off for servers without it).
    """

    base_url: str | None = None
    model: str | None = None
    api_key_env: str = "OPENAI_API_KEY"
    num_frames: int = field(default=4, metadata={"lo": 1})
    pool: int = field(default=8, metadata={"lo": 1})
    tile: int = field(default=256, metadata={"lo": 1})
    http: HttpConfig = field(default_factory=HttpConfig)
    temperature: float = 0.7
    json_mode: bool = True

    def __post_init__(self) -> None:
        check_fields(self, lambda name: option_name(f"vlm.{name}"), lo=0.0)
        if self.base_url is not None and not str(self.base_url).startswith(("http://", "https://")):
            raise SaafError(option_name("vlm.base_url"), f"must be an http(s) URL, got {self.base_url!r}")

    def endpoint(self) -> str:
        """The base URL requests go to (the config's, else $OPENAI_BASE_URL, else OpenAI's)."""
        return (self.base_url or os.environ.get("OPENAI_BASE_URL") or OPENAI_BASE_URL).rstrip("/")

    def model_name(self) -> str:
        """The model asked (the config's, else $SAAF_VLM_MODEL, else gpt-4o)."""
        return self.model or os.environ.get("SAAF_VLM_MODEL") or DEFAULT_VLM_MODEL

    def provenance(self) -> dict[str, Any]:
        """What labels.json and the stage digest record: endpoint, model and prompts actually used (the
        environment's choices included, so that changing $SAAF_VLM_MODEL reruns the stage)."""
        return {
            "backend": "vlm",
            "base_url": self.endpoint(),
            "model": self.model_name(),
            "prompts": PROMPT_VERSION,
        }

    def api_key(self) -> str | None:
        return os.environ.get(self.api_key_env) or None


def _retry_after(error: Exception) -> float | None:
    """Seconds the server asked to wait (Retry-After as seconds or an HTTP date), if it said."""
    response = getattr(error, "response", None)
    value = response.headers.get("retry-after") if response is not None else None
    if not value:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    return max(0.0, when.timestamp() - time.time())


def _status_hint(status: int, base_url: str, model: str) -> str:
    if status == 404 and not re.search(r"/v\d+$", base_url):
        return f"; OpenAI-compatible servers answer under /v1: try --vlm.base-url {base_url}/v1"
    if status == 404:
        return f"; check that the server serves model '{model}'"
    if status in (401, 403):
        return "; check the API key (the environment variable named by vlm.api_key_env)"
    return ""


class ChatClient:
    """One OpenAI-compatible chat endpoint and model, behind the retry policy of an :class:`HttpConfig`.

    ``complete`` retries transport errors, HTTP 408/409/5xx and answers its ``parse`` rejects with
    exponential backoff (``retries`` times), waits on HTTP 429 as the server's Retry-After says (within
    ``rate_limit_wait``, without using up retries), and stops at once on any other HTTP error; every
    failure is one SaafError naming the endpoint, the model and what was asked.
    """

    def __init__(self, base_url: str, model: str, api_key: str, http: HttpConfig) -> None:
        from openai import OpenAI

        self.base_url, self.model, self.http = base_url, model, http
        # Transport retries are our own loop below, so that malformed answers share the same backoff.
        self.openai = OpenAI(base_url=base_url, api_key=api_key, timeout=http.timeout, max_retries=0)

    @property
    def where(self) -> str:
        return f"VLM {self.model} at {self.base_url}"

    def probe(self) -> None:
        """One request of one output token: the endpoint answers, knows the model and takes the key."""
        import openai

        try:
            self.openai.chat.completions.create(
                model=self.model, messages=[{"role": "user", "content": "Say OK."}], max_tokens=1
            )
        except openai.APITimeoutError:
            raise SaafError(
                self.where, f"did not answer a one-token request within {self.http.timeout:g} s"
            ) from None
        except openai.APIConnectionError as e:
            raise SaafError(self.where, f"unreachable ({e.__cause__ or e}); is the server running?") from None
        except openai.APIStatusError as e:
            if e.status_code in (400, 422):
                # The server parsed the request and took the key; some models refuse max_tokens itself.
                return
            raise SaafError(
                self.where,
                f"HTTP {e.status_code} to a one-token request: {str(e.message)[:120]}"
                + _status_hint(e.status_code, self.base_url, self.model),
            ) from None

    def complete(self, messages: list[dict], parse: Callable[[str | None], T], what: str, **create: Any) -> T:
        """``parse`` of the answer to ``messages`` (``create``: further chat-completion arguments), under the
        retry policy; ``what`` names the request in log lines and errors ("track 7")."""
        import openai

        http = self.http
        problem = ""
        attempt, waited = 0, 0.0
        delay = 0.0
        while True:
            if delay:
                time.sleep(delay)
            delay = 0.0
            try:
                resp = self.openai.chat.completions.create(model=self.model, messages=messages, **create)
                content = resp.choices[0].message.content
            except openai.APITimeoutError:
                problem = "timed out"
            except openai.APIConnectionError as e:
                problem = f"unreachable ({e.__cause__ or e})"
            except openai.APIStatusError as e:
                problem = f"HTTP {e.status_code}: {str(e.message)[:120]}"
                asked = _retry_after(e)
                if e.status_code == 429:
                    # Rate limits are the server's pace, not a fault: wait as told, within the budget.
                    wait = asked if asked is not None else min(60.0, http.backoff * 2 ** min(attempt, 6))
                    if waited + wait <= http.rate_limit_wait:
                        waited += wait
                        delay = wait
                        log.info("%s: rate limited, waiting %.1f s", what, wait)
                        continue
                    raise SaafError(
                        self.where,
                        f"{what}: still rate limited (HTTP 429) after waiting {waited:.0f} s "
                        f"(vlm.http.rate_limit_wait {http.rate_limit_wait:g} s)",
                    ) from None
                if not (e.status_code in (408, 409) or e.status_code >= 500):
                    hint = _status_hint(e.status_code, self.base_url, self.model)
                    raise SaafError(self.where, f"{what}: {problem}{hint}") from None
                if asked is not None:
                    delay = min(asked, http.rate_limit_wait)
            except (AttributeError, IndexError, TypeError, ValueError) as e:
                problem = f"answer is not a chat completion ({e})"
            else:
                try:
                    return parse(content)
                except ValueError as e:
                    problem = f"malformed answer: {e}"
                    log.warning("%s: %s (attempt %d)", what, problem, attempt + 1)
            attempt += 1
            if attempt > http.retries:
                break
            delay = delay or http.backoff * 2 ** (attempt - 1)
        raise SaafError(self.where, f"{what}: {problem} after {http.retries + 1} attempt(s)")


class VlmLabeller(Labeller):
    """Labels from a VLM over the OpenAI chat-completions protocol (settings: ``VlmConfig``; requests go
    through a :class:`ChatClient`)."""

    name = "vlm"
    simulated = False

    def __init__(self, cfg: VlmConfig | None = None, seed: int = 0, api_key: str | None = None) -> None:
        self.cfg = cfg or VlmConfig()
        self.base_url = self.cfg.endpoint()
        self.model = self.cfg.model_name()
        self.seed = int(seed)
        key = api_key or self.cfg.api_key()
        if not key:
            if self.base_url == OPENAI_BASE_URL:
                raise SaafError(
                    self.cfg.api_key_env,
                    "not set: OpenAI needs an API key in this environment variable (or give --vlm.base-url "
                    "for a local server without one)",
                )
            key = "none"  # local OpenAI-compatible servers ignore the key, the client needs a value
        self.client = ChatClient(self.base_url, self.model, key, self.cfg.http)

    @property
    def where(self) -> str:
        return self.client.where

    def provenance(self) -> dict[str, Any]:
        return self.cfg.provenance()

    def messages(self, views: TrackViews) -> list[dict]:
        """The chat messages for one instance: the two paper prompts + JSON instruction, and the collage."""
        frames = pick_frames(views, self.cfg.num_frames, self.cfg.pool, self.seed)
        url = png_data_url(make_collage(views, frames, self.cfg.tile))
        return [
            {"role": "system", "content": LABEL_PROMPT},
            {"role": "system", "content": AMBIGUOUS_PROMPT + " " + JSON_INSTRUCTION},
            {
                "role": "user",
                "content": [
                    {"type": "text", "text": USER_TEXT},
                    {"type": "image_url", "image_url": {"url": url}},
                ],
            },
        ]

    def probe(self) -> None:
        """One request of one output token: the endpoint answers, knows the model and takes the key."""
        self.client.probe()

    def label(self, views: TrackViews) -> list[Label]:
        extra = {"response_format": {"type": "json_object"}} if self.cfg.json_mode else {}
        return self.client.complete(
            self.messages(views),
            parse_labels,
            f"track {views.track_id}",
            temperature=self.cfg.temperature,
            **extra,
        )


def check_vlm(cfg: Any) -> None:
    """The ``vlm`` labeller's prerequisite check (``LABELLERS``' ``check``), on the label stage's config:
    the openai client is installed, the API key is set where the endpoint needs one, and the endpoint
    answers a one-token request for the model."""
    from saaf.registry import require_module

    require_module("openai", "the VLM labeller")
    VlmLabeller(cfg.vlm, seed=cfg.seed).probe()
