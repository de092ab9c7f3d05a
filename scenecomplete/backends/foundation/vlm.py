"""Enumerate stage over a vision-language model: the paper's GPT-4o prompt, any OpenAI-compatible server.

The frame's RGB image is sent as a base64 PNG data URL to ``<base_url>/chat/completions`` with
the paper's prompt ("describe the objects in the image with their generic name and color as
prompts in a list"). OpenAI, Azure-style proxies, a local vLLM (``vllm serve ... --port 8000``,
``base_url=http://localhost:8000/v1``) or Ollama (``http://localhost:11434/v1``) all speak it.

- Settings: config fields first, then ``SCENECOMPLETE_VLM_BASE_URL`` / ``_MODEL`` / ``_API_KEY`` /
  ``_CACHE_DIR``, then ``OPENAI_BASE_URL`` / ``OPENAI_API_KEY``. The API key is never logged, never
  in a repr, never in a dumped config, and is redacted from server error messages.
- Rate limits and server errors (429, 5xx, connection failures) are retried with exponential
  backoff, honouring ``Retry-After``; once retries are exhausted the error is a
  :class:`~scenecomplete.errors.TransientError` (orchestration may retry the task later). Any
  other 4xx (bad key, unknown model, image refused) is a :class:`VlmRequestError` at once.
- The answer text is cached by (image hash, model, prompt): in memory, and as one JSON file per
  answer in a cache directory when one is set, so re-running a dataset costs no API calls.
- The answer is parsed robustly (:func:`parse_object_list`): JSON arrays, Python lists,
  bullets, numbered lines, comma-separated text; quotes, markdown and articles stripped;
  duplicates and empties dropped; the list capped.
"""

from __future__ import annotations

import ast
import base64
import email.utils
import hashlib
import json
import logging
import os
import random
import re
import socket
import threading
import time
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from pydantic import Field, SecretStr

from scenecomplete.backends.foundation._common import package_check
from scenecomplete.errors import BackendUnavailable, SceneCompleteError, TransientError
from scenecomplete.model import ObjectPrompt, RGBDFrame
from scenecomplete.stages.checks import Check, probe
from scenecomplete.stages.registry import BackendConfig

log = logging.getLogger(__name__)

PAPER_PROMPT = "describe the objects in the image with their generic name and color as prompts in a list"
FORMAT_INSTRUCTION = 'Answer with only a JSON array of short strings, for example ["red apple", "blue mug"].'
DEFAULT_BASE_URL = "https://api.openai.com/v1"
DEFAULT_MODEL = "gpt-4o"


class VlmRequestError(SceneCompleteError, RuntimeError):
    """The server refused the request (a 4xx other than 429): wrong key, model or payload. Not retried."""


class VlmResponseError(SceneCompleteError, RuntimeError):
    """The server answered, but not with something that holds a list of objects."""


class VlmTransientError(TransientError):
    """Rate limits, server errors or connection failures outlasted the retries."""


class VlmUnreachable(BackendUnavailable):
    """The server's host name does not resolve: a set-up problem, not retried (a retry resolves no better)."""


PROBE_TIMEOUT_S = 5.0
"""Longest wait of the doctor's one request to the server (its model list)."""
NO_VLM_HINT = (
    "point SCENECOMPLETE_VLM_BASE_URL (or enumerate.base_url) at a reachable OpenAI-compatible server, such as a local"
    " vLLM or Ollama (docs/foundation.md), or run --profile foundation-offline, which needs no VLM"
)
_UNKNOWN_HOST = ("name or service not known", "nodename nor servname", "no address associated with hostname",
                 "getaddrinfo failed")


class VlmEnumerateConfig(BackendConfig):
    """Object prompts from a vision-language model behind an OpenAI-compatible chat API."""

    stage: ClassVar[str] = "enumerate"
    name: ClassVar[str] = "vlm"
    version: ClassVar[str] = "1"

    model: str | None = Field(
        default=None, description="Model name (None: $SCENECOMPLETE_VLM_MODEL, else gpt-4o, the paper's)."
    )
    base_url: str | None = Field(
        default=None,
        description="API root up to /v1 (None: $SCENECOMPLETE_VLM_BASE_URL, $OPENAI_BASE_URL, else OpenAI's).",
    )
    api_key: SecretStr | None = Field(
        default=None,
        exclude=True,
        repr=False,
        description="API key (None: $SCENECOMPLETE_VLM_API_KEY, else $OPENAI_API_KEY; a local server may need none).",
    )
    prompt: str = Field(default=PAPER_PROMPT, min_length=1, description="The question asked (the paper's by default).")
    format_instruction: str = Field(
        default=FORMAT_INSTRUCTION,
        description="Appended to the prompt to ask for a parseable list ('' sends the paper's prompt verbatim).",
    )
    temperature: float = Field(default=0.0, ge=0.0, le=2.0, description="Sampling temperature (0: most repeatable).")
    max_tokens: int | None = Field(default=400, ge=1, description="Answer length limit, tokens (None: server default).")
    max_objects: int = Field(default=20, ge=1, description="At most this many prompts are kept, in answer order.")
    max_words: int = Field(default=6, ge=1, description="Longer items are prose, not an object name, and are dropped.")
    max_image_side: int | None = Field(
        default=None, ge=64, description="Downscale the image so its longer side is at most this (None: send as is)."
    )
    timeout_s: float = Field(default=60.0, gt=0, description="Per-request timeout, seconds.")
    max_retries: int = Field(default=5, ge=0, description="Retries after a 429, a 5xx or a connection failure.")
    backoff_s: float = Field(
        default=1.0, ge=0, description="First retry delay, seconds; doubles per retry (with jitter)."
    )
    max_backoff_s: float = Field(default=60.0, ge=0, description="Longest single wait, seconds, Retry-After included.")
    cache_dir: str | None = Field(
        default=None,
        description="Folder for cached answers, one JSON each (None: $SCENECOMPLETE_VLM_CACHE_DIR, else memory only).",
    )

    def build(self) -> VlmEnumerator:
        return VlmEnumerator(self)

    def checks(self) -> list[Check]:
        client = package_check("httpx", backend="enumerate.vlm", hint="pip install httpx")
        return [client, probe("endpoint", "VLM server", lambda: self.build().probe())]

    def resolved_model(self) -> str:
        return self.model or os.environ.get("SCENECOMPLETE_VLM_MODEL") or DEFAULT_MODEL

    def resolved_base_url(self) -> str:
        url = self.base_url or os.environ.get("SCENECOMPLETE_VLM_BASE_URL") or os.environ.get("OPENAI_BASE_URL")
        return (url or DEFAULT_BASE_URL).rstrip("/")

    def key_params(self) -> dict[str, Any]:
        # What changes the answer: the model (resolved, so an env setting re-keys), the text sent,
        # the sampling and the parsing. Where the server is, how long to wait and where answers
        # are cached do not.
        params = super().key_params()
        for name in ("base_url", "timeout_s", "max_retries", "backoff_s", "max_backoff_s", "cache_dir"):
            params.pop(name, None)
        params["model"] = self.resolved_model()
        return params


# ---------------------------------------------------------------------------- the backend


class VlmEnumerator:
    """:class:`~scenecomplete.stages.contracts.Enumerator` that asks a VLM (see the module docstring)."""

    def __init__(self, config: VlmEnumerateConfig) -> None:
        self.config = config
        self.model = config.resolved_model()
        self.url = f"{config.resolved_base_url()}/chat/completions"
        cache_dir = config.cache_dir or os.environ.get("SCENECOMPLETE_VLM_CACHE_DIR")
        self.cache_dir = Path(cache_dir).expanduser() if cache_dir else None
        secret = config.api_key.get_secret_value() if config.api_key else None
        self._api_key = (
            secret or os.environ.get("SCENECOMPLETE_VLM_API_KEY") or os.environ.get("OPENAI_API_KEY") or None
        )
        # The backend object lives as long as its worker process (it is built once), so this
        # is the per-process cache; the disk cache outlives it.
        self._answers: dict[str, str] = {}
        self._answers_lock = threading.Lock()

    def __repr__(self) -> str:
        return f"VlmEnumerator(model={self.model!r}, url={self.url!r}, key={'set' if self._api_key else 'none'})"

    @property
    def question(self) -> str:
        """The full text sent with the image."""
        return " ".join(part for part in (self.config.prompt, self.config.format_instruction) if part)

    def enumerate(self, frame: RGBDFrame) -> list[ObjectPrompt]:
        """One prompt per object the VLM names, in its order, deduplicated, at most ``max_objects``."""
        try:
            answer = self.ask(frame.rgb)
        except VlmResponseError as error:
            raise VlmResponseError(f"{frame.scene_id}: {error}") from error
        items = self._parse(answer)
        if not items and answer.strip():  # a cached answer that an older parser accepted
            raise VlmResponseError(f"{frame.scene_id}: the VLM's answer holds no object list: {_excerpt(answer)!r}")
        log.info("%s: %d object prompt(s) from %s", frame.scene_id, len(items), self.model)
        return [ObjectPrompt(text=item) for item in items]

    def _parse(self, answer: str) -> list[str]:
        return parse_object_list(answer, max_items=self.config.max_objects, max_words=self.config.max_words)

    def ask(self, rgb: np.ndarray) -> str:
        """The VLM's answer text for a ``(H, W, 3)`` uint8 image, from the cache when it was asked before."""
        png = _encode_png(_downscale(rgb, self.config.max_image_side))
        key = cache_key(hashlib.sha256(png).hexdigest(), self.model, self.question)
        with self._answers_lock:
            if key in self._answers:
                return self._answers[key]
        answer = self._read_disk(key)
        if answer is None:
            answer = self._request(png)
            if answer.strip() and not self._parse(answer):
                # Not cached: a refusal or a ramble should be asked again next time, not replayed.
                raise VlmResponseError(f"the VLM's answer holds no object list: {_excerpt(answer)!r}")
            self._write_disk(key, png, answer)
        with self._answers_lock:
            self._answers[key] = answer
        return answer

    # ------------------------------------------------------------------------ HTTP

    def probe(self) -> str:
        """One cheap request (the server's model list, a short timeout): reachable, authorised, serving
        the model? What was found, or :class:`BackendUnavailable` saying what to do."""
        import httpx

        url = f"{self.config.resolved_base_url()}/models"
        try:
            response = httpx.get(url, headers=self._headers(), timeout=min(self.config.timeout_s, PROBE_TIMEOUT_S))
        except httpx.TransportError as error:
            raise BackendUnavailable(f"{url} is unreachable ({type(error).__name__}: {error}); {NO_VLM_HINT}") from error
        key = "an API key" if self._api_key else "no API key"
        if response.status_code in (401, 403):
            raise BackendUnavailable(
                f"{url} refused {key} (HTTP {response.status_code}: {self._redact(_error_message(response))}); set "
                "SCENECOMPLETE_VLM_API_KEY (or OPENAI_API_KEY) to a key it accepts"
            )
        if response.status_code == 404:  # a server without the listing: reachable, the model unchecked
            return f"{url}: HTTP 404 (no model list); model {self.model!r} not checked; {key}"
        if response.status_code != 200:
            raise BackendUnavailable(f"{url}: HTTP {response.status_code}: {self._redact(_error_message(response))}")
        try:
            served = [str(entry["id"]) for entry in response.json().get("data", [])]
        except (ValueError, KeyError, TypeError, AttributeError):
            served = []
        if served and self.model not in served:
            raise BackendUnavailable(
                f"{url} does not serve model {self.model!r} (it serves: {', '.join(served[:10])}); set enumerate.model or"
                " SCENECOMPLETE_VLM_MODEL to one of them"
            )
        return f"{self.config.resolved_base_url()}: model {self.model!r} served; {key}"

    def _headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self._api_key}"} if self._api_key else {}

    def _request(self, png: bytes) -> str:
        import httpx

        body: dict[str, Any] = {
            "model": self.model,
            "messages": [
                {
                    "role": "user",
                    "content": [
                        {"type": "text", "text": self.question},
                        {
                            "type": "image_url",
                            "image_url": {"url": "data:image/png;base64," + base64.b64encode(png).decode()},
                        },
                    ],
                }
            ],
            "temperature": self.config.temperature,
        }
        if self.config.max_tokens is not None:
            body["max_tokens"] = self.config.max_tokens
        headers = self._headers()
        attempts = self.config.max_retries + 1
        last = ""
        with httpx.Client(timeout=self.config.timeout_s) as client:
            for attempt in range(attempts):
                try:
                    response = client.post(self.url, json=body, headers=headers)
                except httpx.TransportError as error:  # connection refused, reset, timeout
                    if _unknown_host(error):
                        raise VlmUnreachable(f"{self.url}: the host name does not resolve ({error}); {NO_VLM_HINT}") from error
                    last = f"{type(error).__name__}: {error}"
                    wait = self._backoff(attempt, None)
                else:
                    if response.status_code == 200:
                        return self._content(response)
                    message = self._redact(_error_message(response))
                    if response.status_code != 429 and response.status_code < 500:
                        raise VlmRequestError(
                            f"{self.url} refused the request for model {self.model!r}: "
                            f"HTTP {response.status_code}: {message}"
                        )
                    last = f"HTTP {response.status_code}: {message}"
                    wait = self._backoff(attempt, response.headers.get("retry-after"))
                if attempt + 1 < attempts:
                    log.warning("%s: %s; retry %d/%d in %.1f s", self.url, last, attempt + 1, attempts - 1, wait)
                    time.sleep(wait)
        raise VlmTransientError(f"{self.url} failed {attempts} time(s) for model {self.model!r}; last: {last}")

    def _backoff(self, attempt: int, retry_after: str | None) -> float:
        """Seconds to wait before retry ``attempt + 1``: the server's Retry-After if it gave one."""
        limit = self.config.max_backoff_s
        told = _parse_retry_after(retry_after)
        if told is not None:
            return min(told, limit)
        # Full jitter: clients that failed together do not retry together.
        return min(limit, self.config.backoff_s * (2**attempt)) * (0.5 + 0.5 * random.random())

    def _content(self, response: Any) -> str:
        try:
            document = response.json()
            content = document["choices"][0]["message"]["content"]
        except (ValueError, KeyError, IndexError, TypeError) as error:
            raise VlmResponseError(
                f"{self.url} answered HTTP 200 without choices[0].message.content ({type(error).__name__}): "
                f"{_excerpt(self._redact(response.text))!r}"
            ) from error
        if isinstance(content, list):  # some servers return content parts
            content = "".join(part.get("text", "") for part in content if isinstance(part, dict))
        if not isinstance(content, str):
            raise VlmResponseError(f"{self.url} answered with non-text content: {_excerpt(str(content))!r}")
        return content

    def _redact(self, text: str) -> str:
        return text.replace(self._api_key, "[api key]") if self._api_key else text

    # ------------------------------------------------------------------------ disk cache

    def _cache_file(self, key: str) -> Path | None:
        return self.cache_dir / f"{key}.json" if self.cache_dir else None

    def _read_disk(self, key: str) -> str | None:
        path = self._cache_file(key)
        if path is None or not path.is_file():
            return None
        try:
            return str(json.loads(path.read_text())["answer"])
        except (ValueError, KeyError, OSError) as error:
            log.warning("ignoring unreadable VLM cache entry %s: %s", path, error)
            return None

    def _write_disk(self, key: str, png: bytes, answer: str) -> None:
        path = self._cache_file(key)
        if path is None:
            return
        document = {
            "model": self.model,
            "prompt": self.question,
            "image_sha256": hashlib.sha256(png).hexdigest(),
            "answer": answer,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        path.parent.mkdir(parents=True, exist_ok=True)
        # Write-then-rename: a reader never sees half an entry, even with parallel workers.
        partial = path.with_suffix(f".{os.getpid()}.{threading.get_ident()}.tmp")
        partial.write_text(json.dumps(document, indent=1))
        os.replace(partial, path)


def cache_key(image_sha256: str, model: str, prompt: str) -> str:
    """The answer cache's key: a hash of (image hash, model, prompt)."""
    return hashlib.sha256(json.dumps([image_sha256, model, prompt]).encode()).hexdigest()[:32]


# ---------------------------------------------------------------------------- parsing

_FENCE = re.compile(r"```[a-zA-Z]*\s*(.*?)```", re.DOTALL)
_MARKER = re.compile(r"^\s*(?:[-*•·+]|\(?\d{1,3}[.)\]:]|\(?[a-zA-Z][.)])\s+")
_ARTICLE = re.compile(r"^(?:a|an|the|some)\s+", re.IGNORECASE)
_BOLD = re.compile(r"\*\*(.+?)\*\*|__(.+?)__")
_REFUSAL = re.compile(r"\b(sorry|i can(?:no|')t|i am unable|i'm unable|cannot assist)\b", re.IGNORECASE)
_NAME_KEYS = ("prompt", "name", "object", "label", "text", "description")
_COLOUR_KEYS = ("color", "colour")


def parse_object_list(text: str, *, max_items: int = 20, max_words: int = 6) -> list[str]:
    """Object prompts from a VLM's answer, whatever list form it took.

    Understood: a JSON array (of strings, or of objects with a ``name``/``prompt`` and an
    optional ``color`` key), a Python list literal, bullet or numbered lines (with any preamble
    line dropped), and comma- or semicolon-separated text; code fences are unwrapped. Each item
    has quotes, markdown, trailing punctuation, descriptions after a dash or colon, and a
    leading article removed, and is lower-cased; items longer than ``max_words`` words are
    dropped as prose. Duplicates (case-insensitive) and empties are dropped, order is kept,
    and at most ``max_items`` are returned. A refusal ("Sorry, I can't ...") yields ``[]``.
    """
    text = text.strip()
    fenced = _FENCE.search(text)
    if fenced:
        text = fenced.group(1).strip()
    raw = _structured_items(text)
    if raw is None:
        raw = _line_items(text)
    found: list[str] = []
    seen: set[str] = set()
    for item in raw:
        cleaned = _clean_item(item)
        if not cleaned or len(cleaned.split()) > max_words or cleaned in seen:
            continue
        seen.add(cleaned)
        found.append(cleaned)
        if len(found) == max_items:
            break
    return found


def _structured_items(text: str) -> list[str] | None:
    """Items of the first JSON array or Python list literal in ``text``, or None if there is none."""
    start, end = text.find("["), text.rfind("]")
    if start < 0 or end <= start:
        return None
    literal = text[start : end + 1]
    value: Any = None
    try:
        value = json.loads(literal)
    except ValueError:
        try:
            value = ast.literal_eval(literal)
        except (ValueError, SyntaxError, MemoryError, RecursionError):
            return None
    if isinstance(value, dict):
        value = next((v for v in value.values() if isinstance(v, list)), None)
    if not isinstance(value, (list, tuple)):
        return None
    items: list[str] = []
    for entry in value:
        if isinstance(entry, str):
            items.append(entry)
        elif isinstance(entry, dict):
            name = next((str(entry[k]) for k in _NAME_KEYS if entry.get(k)), "")
            colour = next((str(entry[k]) for k in _COLOUR_KEYS if entry.get(k)), "")
            items.append(f"{colour} {name}" if colour and colour.lower() not in name.lower() else name)
        elif isinstance(entry, (list, tuple)) and all(isinstance(e, str) for e in entry):
            items.append(" ".join(entry))  # [["red", "apple"], ...]
    return items


def _line_items(text: str) -> list[str]:
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    if not lines:
        return []
    marked = [line for line in lines if _MARKER.match(line)]
    if marked:
        # A list with a preamble ("Here are the objects:") and maybe a closing remark.
        return [_MARKER.sub("", line, count=1) for line in marked]
    if _REFUSAL.search(text) and len(lines) <= 2:
        return []
    if len(lines) > 1:
        lines = [line for line in lines if not line.endswith(":")]
        if len(lines) > 1:
            return lines
    body = lines[0].split(":", 1)[1] if lines[0].count(":") == 1 else lines[0]
    if not re.search(r"[,;]", body):
        return [body]  # one name; "black and white mug" is not two objects
    # "a, b and c": the last "and" separates too.
    return re.split(r"\s*[,;]\s*(?:and\s+|or\s+)?|\s+and\s+(?=[^,;]*$)", body)


def _clean_item(item: str) -> str:
    item = item.strip()
    bold = _BOLD.search(item)
    if bold:  # "**red apple**: on the left" -> the bold part is the name
        item = bold.group(1) or bold.group(2)
    # A description after a dash or a colon, or in parentheses, is not part of the name.
    item = re.split(r"\s+[-–—]\s+|:\s|\s*\(", item, maxsplit=1)[0]
    item = item.strip(" \t\"'`*_.,;:!?[](){}")
    item = re.sub(r"\s+", " ", item).lower()
    previous = None
    while previous != item:  # "the a ..." is rare, but cheap to handle
        previous, item = item, _ARTICLE.sub("", item)
    return item.strip()


# ---------------------------------------------------------------------------- helpers


def _encode_png(rgb: np.ndarray) -> bytes:
    from scenecomplete.storage.codecs import encode_png

    return encode_png(np.ascontiguousarray(rgb))


def _downscale(rgb: np.ndarray, max_side: int | None) -> np.ndarray:
    if max_side is None or max(rgb.shape[:2]) <= max_side:
        return rgb
    import cv2

    factor = max_side / max(rgb.shape[:2])
    size = (max(1, round(rgb.shape[1] * factor)), max(1, round(rgb.shape[0] * factor)))
    return cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)


def _unknown_host(error: BaseException | None) -> bool:
    """Whether a connection failed because the host name does not exist (EAI_NONAME), anywhere in its causes.

    "Temporary failure in name resolution" (EAI_AGAIN) is left to the retries: a DNS server that
    did not answer may answer later; one that said the name does not exist will say it again.
    """
    seen: set[int] = set()
    while error is not None and id(error) not in seen:
        seen.add(id(error))
        if isinstance(error, socket.gaierror) and error.errno == socket.EAI_NONAME:
            return True
        if any(marker in str(error).lower() for marker in _UNKNOWN_HOST):
            return True
        error = error.__cause__ or error.__context__
    return False


def _parse_retry_after(value: str | None) -> float | None:
    """Seconds from a Retry-After header (delta-seconds or an HTTP date), or None."""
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


def _error_message(response: Any) -> str:
    """The server's error text: OpenAI's ``error.message`` when present, else the body's start."""
    try:
        document = response.json()
        error = document.get("error") if isinstance(document, dict) else None
        if isinstance(error, dict) and error.get("message"):
            return str(error["message"])
        if isinstance(error, str):
            return error
    except ValueError:
        pass
    return _excerpt(response.text) or response.reason_phrase


def _excerpt(text: str, limit: int = 300) -> str:
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 3] + "..."
