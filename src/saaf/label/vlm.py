"""Labels from a vision-language model over any OpenAI-compatible chat endpoint (GPT-4o as in the paper,
or a local server such as Ollama or vLLM), with the paper's two system prompts and a strict JSON answer."""

from __future__ import annotations

import json
import logging
import os
import re
import time

from saaf.errors import SaafError
from saaf.label.base import LEVELS, Label, Labeller, TrackViews, dedupe
from saaf.label.collage import make_collage, pick_frames, png_data_url
from saaf.label.prompts import AMBIGUOUS_PROMPT, JSON_INSTRUCTION, LABEL_PROMPT, USER_TEXT

log = logging.getLogger(__name__)

DEFAULT_VLM_MODEL = "gpt-4o"
_FENCE = re.compile(r"^```(?:json)?\s*(.*?)\s*```$", re.DOTALL)


def parse_labels(content: str | None) -> list[Label]:
    """Parse ``{"labels": [{"text": str, "level": one of LEVELS}, ...]}``; raises ValueError otherwise.

    One enclosing markdown code fence is tolerated (many servers add it even when told not to); anything
    else that is not exactly that schema is rejected.
    """
    if not content or not content.strip():
        raise ValueError("empty answer")
    text = content.strip()
    fenced = _FENCE.match(text)
    if fenced:
        text = fenced.group(1)
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"not JSON ({e.msg} at column {e.colno}): {text[:80]!r}") from None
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


class VlmLabeller(Labeller):
    """Labels from a VLM over the OpenAI chat-completions protocol.

    base_url:      endpoint (default ``$OPENAI_BASE_URL``, else OpenAI's).
    model:         model name (default ``$SAAF_VLM_MODEL``, else gpt-4o).
    api_key:       key (default ``$OPENAI_API_KEY``; local servers without auth need none).
    num_frames:    views in the collage; ``pool``: drawn among this many largest-area views.
    tile:          pixels per collage tile.
    timeout:       seconds per request.
    retries:       retries per instance (transport errors, HTTP 408/429/5xx and malformed answers),
                   with exponential backoff from ``backoff`` seconds.
    json_mode:     ask for ``response_format={"type": "json_object"}`` (disable for servers without it).
    """

    name = "vlm"
    simulated = False

    def __init__(
        self,
        base_url: str | None = None,
        model: str | None = None,
        api_key: str | None = None,
        num_frames: int = 4,
        pool: int = 8,
        tile: int = 256,
        timeout: float = 120.0,
        retries: int = 3,
        backoff: float = 1.0,
        temperature: float = 0.7,
        json_mode: bool = True,
        seed: int = 0,
    ) -> None:
        from openai import OpenAI

        self.base_url = base_url or os.environ.get("OPENAI_BASE_URL") or None
        self.model = model or os.environ.get("SAAF_VLM_MODEL") or DEFAULT_VLM_MODEL
        key = api_key or os.environ.get("OPENAI_API_KEY")
        if not key:
            if self.base_url is None:
                raise SaafError(
                    "OPENAI_API_KEY", "not set: give an API key, or --base-url for a local server without one"
                )
            key = "none"  # local OpenAI-compatible servers ignore the key, the client needs a value
        self.num_frames, self.pool, self.tile = int(num_frames), int(pool), int(tile)
        self.retries, self.backoff = max(0, int(retries)), float(backoff)
        self.temperature, self.json_mode, self.seed = float(temperature), bool(json_mode), int(seed)
        # Transport retries are our own loop below, so that malformed answers share the same backoff.
        self.client = OpenAI(base_url=self.base_url, api_key=key, timeout=float(timeout), max_retries=0)

    def messages(self, views: TrackViews) -> list[dict]:
        """The chat messages for one instance: the two paper prompts + JSON instruction, and the collage."""
        frames = pick_frames(views, self.num_frames, self.pool, self.seed)
        url = png_data_url(make_collage(views, frames, self.tile))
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

    def label(self, views: TrackViews) -> list[Label]:
        import openai

        messages = self.messages(views)
        where = f"VLM {self.model} at {self.base_url or 'api.openai.com'}"
        extra = {"response_format": {"type": "json_object"}} if self.json_mode else {}
        problem = ""
        for attempt in range(self.retries + 1):
            if attempt:
                time.sleep(self.backoff * 2 ** (attempt - 1))
            try:
                resp = self.client.chat.completions.create(
                    model=self.model, messages=messages, temperature=self.temperature, **extra
                )
                content = resp.choices[0].message.content
            except openai.APITimeoutError:
                problem = "timed out"
                continue
            except openai.APIConnectionError as e:
                problem = f"unreachable ({e.__cause__ or e})"
                continue
            except openai.APIStatusError as e:
                problem = f"HTTP {e.status_code}: {str(e.message)[:120]}"
                if e.status_code in (408, 409, 429) or e.status_code >= 500:
                    continue
                raise SaafError(where, problem) from None
            except (AttributeError, IndexError, TypeError, ValueError) as e:
                problem = f"answer is not a chat completion ({e})"
                continue
            try:
                return parse_labels(content)
            except ValueError as e:
                problem = f"malformed answer: {e}"
                log.warning("track %d: %s (attempt %d)", views.track_id, problem, attempt + 1)
        raise SaafError(where, f"track {views.track_id}: {problem} after {self.retries + 1} attempt(s)")
