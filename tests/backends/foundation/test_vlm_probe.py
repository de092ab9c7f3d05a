"""The VLM's doctor check (one cheap request) and its name-resolution rule (not retried)."""

from __future__ import annotations

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from scenecomplete.backends.foundation.vlm import VlmEnumerateConfig, VlmUnreachable
from scenecomplete.errors import BackendUnavailable, TransientError


@pytest.fixture
def models_server():
    """``GET /v1/models``: the reply in ``state["reply"]`` as ``(status, body)``; requests recorded."""
    state = {"reply": (200, {"data": [{"id": "qwen2-vl"}]}), "requests": []}

    class Handler(BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            state["requests"].append((self.path, self.headers.get("Authorization")))
            status, body = state["reply"]
            data = json.dumps(body).encode()
            self.send_response(status)
            self.send_header("content-type", "application/json")
            self.send_header("content-length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

        def log_message(self, *args: object) -> None:
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True)
    thread.start()
    state["base_url"] = f"http://127.0.0.1:{server.server_address[1]}/v1"
    yield state
    server.shutdown()
    server.server_close()


def _endpoint(config: VlmEnumerateConfig):
    [check] = [c for c in config.checks() if c.aspect == "endpoint"]
    return check


def test_a_local_server_that_serves_the_model_passes(models_server):
    check = _endpoint(VlmEnumerateConfig(base_url=models_server["base_url"], model="qwen2-vl"))
    assert check.ok, check.fix
    assert "model 'qwen2-vl' served; no API key" in check.detail
    assert models_server["requests"] == [("/v1/models", None)]


def test_a_model_the_server_does_not_serve_is_named_with_what_it_serves(models_server):
    check = _endpoint(VlmEnumerateConfig(base_url=models_server["base_url"], model="gpt-4o"))
    assert not check.ok and "does not serve model 'gpt-4o' (it serves: qwen2-vl)" in check.fix


def test_a_refused_key_says_which_variable_to_set_and_never_shows_the_key(models_server):
    models_server["reply"] = (401, {"error": {"message": "Incorrect API key provided: sk-secret"}})
    check = _endpoint(VlmEnumerateConfig(base_url=models_server["base_url"], api_key="sk-secret"))
    assert not check.ok and "refused an API key (HTTP 401" in check.fix and "SCENECOMPLETE_VLM_API_KEY" in check.fix
    assert "sk-secret" not in check.fix and models_server["requests"][0][1] == "Bearer sk-secret"


def test_an_unknown_host_fails_the_check_at_once():
    started = time.perf_counter()
    check = _endpoint(VlmEnumerateConfig(base_url="http://vlm.invalid/v1"))
    assert not check.ok and "is unreachable" in check.fix and "foundation-offline" in check.fix
    assert time.perf_counter() - started < 6


def test_a_host_name_that_does_not_resolve_is_not_retried(frame_factory):
    config = VlmEnumerateConfig(base_url="http://vlm.invalid/v1", max_retries=5, backoff_s=2.0)
    started = time.perf_counter()
    with pytest.raises(VlmUnreachable) as raised:
        config.build().enumerate(frame_factory(0))
    assert time.perf_counter() - started < 2  # five retries would wait 2 + 4 + 8 + ... seconds
    assert isinstance(raised.value, BackendUnavailable) and not isinstance(raised.value, TransientError)
    assert "the host name does not resolve" in str(raised.value)
