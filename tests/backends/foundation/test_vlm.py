"""The VLM enumerator against a local chat-completions server, and its answer parser."""

from __future__ import annotations

import base64
import json
import logging

import pytest

from scenecomplete.backends.foundation.vlm import (
    PAPER_PROMPT,
    VlmEnumerateConfig,
    VlmRequestError,
    VlmResponseError,
    VlmTransientError,
    parse_object_list,
)
from scenecomplete.errors import TransientError
from scenecomplete.stages.contracts import Enumerator
from scenecomplete.stages.registry import load_backend_config

SECRET = "sk-test-0123456789abcdef"


def enumerator(server, **overrides):
    fields = {"base_url": server.base_url, "api_key": SECRET, "backoff_s": 0.01, "max_backoff_s": 0.05}
    return VlmEnumerateConfig(**{**fields, **overrides}).build()


@pytest.fixture(autouse=True)
def _no_vlm_environment(monkeypatch):
    for name in (
        "OPENAI_API_KEY",
        "OPENAI_BASE_URL",
        "SCENECOMPLETE_VLM_API_KEY",
        "SCENECOMPLETE_VLM_BASE_URL",
        "SCENECOMPLETE_VLM_MODEL",
        "SCENECOMPLETE_VLM_CACHE_DIR",
    ):
        monkeypatch.delenv(name, raising=False)


# ---------------------------------------------------------------------------- smoke


def test_registered_under_the_enumerate_stage():
    config = load_backend_config("enumerate", {"backend": "vlm", "model": "llava"})
    assert isinstance(config, VlmEnumerateConfig) and config.model == "llava"
    assert not config.uses_gpu()


def test_normal_reply_gives_prompts_and_sends_the_paper_prompt_with_a_png(chat_server, frame_factory):
    chat_server.answer('["red apple", "blue mug"]')
    backend = enumerator(chat_server)
    assert isinstance(backend, Enumerator)
    prompts = backend.enumerate(frame_factory(0))
    assert [p.text for p in prompts] == ["red apple", "blue mug"]
    (request,) = chat_server.requests
    assert request["path"] == "/v1/chat/completions"
    assert request["headers"]["Authorization"] == f"Bearer {SECRET}"
    body = request["body"]
    assert body["model"] == "gpt-4o"
    text, image = body["messages"][0]["content"]
    assert text["text"].startswith(PAPER_PROMPT)
    url = image["image_url"]["url"]
    assert url.startswith("data:image/png;base64,")
    assert base64.b64decode(url.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"


def test_settings_come_from_the_environment_when_not_configured(chat_server, frame_factory, monkeypatch):
    monkeypatch.setenv("OPENAI_BASE_URL", chat_server.base_url)
    monkeypatch.setenv("OPENAI_API_KEY", "from-openai-env")
    monkeypatch.setenv("SCENECOMPLETE_VLM_API_KEY", "from-scenecomplete-env")
    monkeypatch.setenv("SCENECOMPLETE_VLM_MODEL", "qwen2-vl")
    chat_server.answer("red apple")
    config = VlmEnumerateConfig()
    config.build().enumerate(frame_factory(1))
    request = chat_server.requests[0]
    assert request["headers"]["Authorization"] == "Bearer from-scenecomplete-env"
    assert request["body"]["model"] == "qwen2-vl"
    assert config.key_params()["model"] == "qwen2-vl"  # an env model still re-keys the results


# ---------------------------------------------------------------------------- retries and errors


def test_429_then_success_is_retried_honouring_retry_after(chat_server, frame_factory, caplog):
    chat_server.reply(429, {"error": {"message": "Rate limit reached"}}, {"Retry-After": "0"})
    chat_server.answer("- red apple")
    with caplog.at_level(logging.WARNING):
        prompts = enumerator(chat_server).enumerate(frame_factory(2))
    assert [p.text for p in prompts] == ["red apple"]
    assert len(chat_server.requests) == 2
    assert "429" in caplog.text and "Rate limit" in caplog.text


def test_500_then_success_is_retried(chat_server, frame_factory):
    chat_server.reply(500, {"error": {"message": "internal"}})
    chat_server.reply(503, "upstream unavailable")
    chat_server.answer("1. green bowl")
    assert [p.text for p in enumerator(chat_server).enumerate(frame_factory(3))] == ["green bowl"]
    assert len(chat_server.requests) == 3


def test_persistent_server_errors_become_a_transient_error(chat_server, frame_factory):
    chat_server.reply(502, {"error": {"message": "bad gateway"}})
    with pytest.raises(VlmTransientError, match="failed 3 time") as raised:
        enumerator(chat_server, max_retries=2).enumerate(frame_factory(4))
    assert isinstance(raised.value, TransientError)
    assert len(chat_server.requests) == 3


def test_401_is_a_clear_error_without_retry_and_the_key_never_shows(chat_server, frame_factory, caplog):
    chat_server.reply(401, {"error": {"message": f"Incorrect API key provided: {SECRET}."}})
    backend = enumerator(chat_server)
    with caplog.at_level(logging.DEBUG), pytest.raises(VlmRequestError, match="HTTP 401: Incorrect API key") as raised:
        backend.enumerate(frame_factory(5))
    assert len(chat_server.requests) == 1
    assert SECRET not in str(raised.value)
    assert SECRET not in caplog.text
    config = backend.config
    assert SECRET not in repr(config) and SECRET not in repr(backend) and SECRET not in str(config)
    assert SECRET not in config.model_dump_json() and SECRET not in json.dumps(config.describe())
    assert "api_key" not in config.key_params()


def test_malformed_reply_is_a_clear_error(chat_server, frame_factory):
    chat_server.reply(200, "this is not json")
    with pytest.raises(VlmResponseError, match="without choices"):
        enumerator(chat_server).enumerate(frame_factory(6))


def test_reply_without_a_list_is_a_clear_error_and_not_cached(chat_server, frame_factory, tmp_path):
    chat_server.answer("I'm sorry, but I can't help with identifying objects in this image.")
    backend = enumerator(chat_server, cache_dir=str(tmp_path))
    for _ in range(2):
        with pytest.raises(VlmResponseError, match="vlm-7: the VLM's answer holds no object list"):
            backend.enumerate(frame_factory(7))
    assert len(chat_server.requests) == 2 and not list(tmp_path.iterdir())


def test_unreachable_server_is_a_transient_error(frame_factory):
    config = VlmEnumerateConfig(base_url="http://127.0.0.1:9/v1", max_retries=1, backoff_s=0.01, timeout_s=2)
    with pytest.raises(VlmTransientError, match="failed 2 time"):
        config.build().enumerate(frame_factory(8))


# ---------------------------------------------------------------------------- cache


def test_second_call_is_answered_from_memory(chat_server, frame_factory):
    chat_server.answer('["red apple"]')
    backend = enumerator(chat_server)
    frame = frame_factory(9)
    assert backend.enumerate(frame) == backend.enumerate(frame)
    assert len(chat_server.requests) == 1


def test_answers_persist_on_disk_across_processes(chat_server, frame_factory, tmp_path):
    chat_server.answer('["red apple", "blue mug"]')
    frame = frame_factory(10)
    first = enumerator(chat_server, cache_dir=str(tmp_path)).enumerate(frame)
    # A new backend object stands for a new worker process: it has an empty memory cache.
    second = enumerator(chat_server, cache_dir=str(tmp_path)).enumerate(frame)
    assert first == second and len(chat_server.requests) == 1
    (entry,) = tmp_path.glob("*.json")
    document = json.loads(entry.read_text())
    assert document["model"] == "gpt-4o" and document["answer"] == '["red apple", "blue mug"]'
    assert SECRET not in entry.read_text()


def test_another_model_or_prompt_is_not_a_cache_hit(chat_server, frame_factory, tmp_path):
    chat_server.answer('["red apple"]')
    frame = frame_factory(11)
    enumerator(chat_server, cache_dir=str(tmp_path)).enumerate(frame)
    enumerator(chat_server, cache_dir=str(tmp_path), model="gpt-4o-mini").enumerate(frame)
    enumerator(chat_server, cache_dir=str(tmp_path), format_instruction="").enumerate(frame)
    assert len(chat_server.requests) == 3


# ---------------------------------------------------------------------------- parsing


@pytest.mark.parametrize(
    "answer, expected",
    [
        ('["red apple", "Blue Mug", "red apple", ""]', ["red apple", "blue mug"]),
        ('```json\n["a yellow banana", "the green bowl"]\n```', ["yellow banana", "green bowl"]),
        ("['red apple', 'blue mug']", ["red apple", "blue mug"]),
        ('{"objects": ["red apple", "blue mug"]}', ["red apple", "blue mug"]),
        ('[{"name": "apple", "color": "red"}, {"prompt": "blue mug"}]', ["red apple", "blue mug"]),
        (
            "Here are the objects:\n- red apple\n- **blue mug**: on the right\n* green bowl\n\nAnything else?",
            ["red apple", "blue mug", "green bowl"],
        ),
        ("1. Red apple\n2) Blue mug (ceramic)\n3. Yellow banana - ripe", ["red apple", "blue mug", "yellow banana"]),
        ("red apple, blue mug, and yellow banana.", ["red apple", "blue mug", "yellow banana"]),
        ("Objects: red apple; blue mug", ["red apple", "blue mug"]),
        ("black and white mug", ["black and white mug"]),
        ("red apple\nblue mug", ["red apple", "blue mug"]),
        ("I'm sorry, but I can't help with that.", []),
        ("", []),
    ],
)
def test_parser_understands_list_forms(answer, expected):
    assert parse_object_list(answer) == expected


def test_parser_caps_the_list_and_drops_prose():
    answer = json.dumps(
        [f"object number {i}" for i in range(30)] + ["a very long sentence that is clearly not an object name"]
    )
    found = parse_object_list(answer, max_items=5)
    assert found == [f"object number {i}" for i in range(5)]
    assert parse_object_list('["a very long sentence that is clearly not an object name"]') == []


def test_configs_differing_only_in_the_key_get_their_own_backend():
    from scenecomplete.backends.foundation.vlm import VlmEnumerateConfig
    from scenecomplete.pipeline.steps import backend

    first = backend(VlmEnumerateConfig(api_key="key-one", base_url="http://127.0.0.1:9"))
    second = backend(VlmEnumerateConfig(api_key="key-two", base_url="http://127.0.0.1:9"))
    again = backend(VlmEnumerateConfig(api_key="key-one", base_url="http://127.0.0.1:9"))
    assert first is not second and first is again
