"""Fixtures for the foundation backends: tiny random models saved like real checkpoints, a
local chat-completions server, and a small tabletop frame.

The models are randomly initialised from tiny configs and written with ``save_pretrained``,
so the backends load them through the same code path as downloaded weights; their outputs are
meaningless, which is why these tests check wiring, shapes and messages, not accuracy.

``SCENECOMPLETE_TEST_DEVICE=cuda`` runs the model tests on a GPU instead of the CPU.
"""

from __future__ import annotations

import json
import os
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest

from scenecomplete.model import CameraIntrinsics, RGBDFrame

# ---------------------------------------------------------------------------- device


@pytest.fixture(scope="session")
def test_device() -> str:
    return os.environ.get("SCENECOMPLETE_TEST_DEVICE", "cpu")


# ---------------------------------------------------------------------------- tiny models

VOCABULARY = [
    "[PAD]",
    "[UNK]",
    "[CLS]",
    "[SEP]",
    "[MASK]",
    ".",
    "?",
    "red",
    "blue",
    "green",
    "box",
    "mug",
    "bowl",
    "apple",
]


def _save_random(model_class, config, path: Path, seed: int) -> None:
    """Initialise ``model_class(config)`` under a local RNG (repeatable, no global seed) and save it."""
    import torch

    with torch.random.fork_rng():
        torch.manual_seed(seed)
        model_class(config).save_pretrained(path)


@pytest.fixture(scope="session")
def tiny_grounding_dino_dir(tmp_path_factory) -> Path:
    pytest.importorskip("transformers")
    from transformers import (
        BertConfig,
        BertTokenizerFast,
        GroundingDinoConfig,
        GroundingDinoForObjectDetection,
        GroundingDinoImageProcessorPil,
        GroundingDinoProcessor,
        SwinConfig,
    )

    path = tmp_path_factory.mktemp("grounding-dino-tiny-random")
    tokenizer = BertTokenizerFast(vocab={word: i for i, word in enumerate(VOCABULARY)})
    processor = GroundingDinoProcessor(
        image_processor=GroundingDinoImageProcessorPil(size={"shortest_edge": 64, "longest_edge": 96}),
        tokenizer=tokenizer,
    )
    config = GroundingDinoConfig(
        backbone_config=SwinConfig(
            embed_dim=8,
            depths=[1, 1, 1, 1],
            num_heads=[1, 1, 1, 1],
            window_size=2,
            image_size=64,
            out_features=["stage2", "stage3", "stage4"],
        ),
        text_config=BertConfig(
            vocab_size=len(VOCABULARY),
            hidden_size=16,
            num_hidden_layers=1,
            num_attention_heads=2,
            intermediate_size=32,
            max_position_embeddings=64,
        ),
        num_queries=30,
        encoder_layers=1,
        decoder_layers=2,  # the box heads are tied across decoder layers: one layer is not a valid model
        encoder_ffn_dim=32,
        decoder_ffn_dim=32,
        d_model=32,  # GroupNorm(32, d_model) needs a multiple of 32
        encoder_attention_heads=2,
        decoder_attention_heads=2,
        num_feature_levels=3,
        encoder_n_points=1,
        decoder_n_points=1,
        max_text_len=32,
    )
    _save_random(GroundingDinoForObjectDetection, config, path, seed=1)
    processor.save_pretrained(path)
    return path


@pytest.fixture(scope="session")
def tiny_sam2_dir(tmp_path_factory) -> Path:
    pytest.importorskip("transformers")
    from scenecomplete.backends.foundation.stand_ins import random_sam2

    return random_sam2(tmp_path_factory.mktemp("sam2-tiny-random"), tiny=True)


@pytest.fixture(scope="session")
def tiny_dinov2_dir(tmp_path_factory) -> Path:
    pytest.importorskip("transformers")
    from scenecomplete.backends.foundation.stand_ins import random_dinov2

    return random_dinov2(tmp_path_factory.mktemp("dinov2-tiny-random"), tiny=True)


@pytest.fixture
def no_weights_anywhere(monkeypatch, tmp_path) -> None:
    """No $SCENECOMPLETE_WEIGHTS_DIR and an empty Hugging Face cache: only config fields can name weights."""
    monkeypatch.delenv("SCENECOMPLETE_WEIGHTS_DIR", raising=False)
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "empty-hf-cache"))


# ---------------------------------------------------------------------------- frame

CAMERA = CameraIntrinsics(fx=110.0, fy=110.0, cx=63.5, cy=47.5, width=128, height=96)


TABLE = np.array([0.0, -0.6, -0.8, 0.56])  # n . x + d = 0, normal towards the camera; 0.7 m ahead


@pytest.fixture(scope="session")
def table_plane() -> np.ndarray:
    """The plane of :func:`tabletop_frame`'s table."""
    return TABLE.copy()


@pytest.fixture(scope="session")
def tabletop_frame() -> RGBDFrame:
    """A 128x96 frame of a table seen from above (0.5-1.0 m away) with a red and a blue box on it."""
    height, width = CAMERA.shape
    v, u = np.mgrid[0:height, 0:width]
    rays = np.stack([(u - CAMERA.cx) / CAMERA.fx, (v - CAMERA.cy) / CAMERA.fy, np.ones_like(u, float)], axis=-1)
    depth = (-TABLE[3] / (rays @ TABLE[:3])).astype(np.float32)  # where each pixel's ray meets the plane
    rgb = np.full((height, width, 3), (170, 150, 120), np.uint8)
    for (x0, y0, x1, y1), colour in (((20, 30, 50, 70), (200, 40, 40)), ((75, 25, 110, 60), (40, 80, 200))):
        rgb[y0:y1, x0:x1] = colour
        depth[y0:y1, x0:x1] = depth[y1 - 1, x0] - 0.05  # a front face standing on the table
    return RGBDFrame(scene_id="foundation-test", rgb=rgb, depth=depth, intrinsics=CAMERA)


# ---------------------------------------------------------------------------- chat server


@dataclass
class ChatServer:
    """A local OpenAI-compatible ``/v1/chat/completions`` endpoint with scripted replies.

    ``replies`` is consumed one per request: ``(status, body, headers)``; when it runs out, the
    last reply repeats. ``requests`` records each request's headers and JSON body.
    """

    base_url: str
    replies: list[tuple[int, object, dict[str, str]]] = field(default_factory=list)
    requests: list[dict] = field(default_factory=list)

    def reply(self, status: int, body: object, headers: dict[str, str] | None = None) -> None:
        self.replies.append((status, body, headers or {}))

    def answer(self, text: str) -> None:
        """A normal chat completion whose message content is ``text``."""
        self.reply(
            200,
            {
                "id": "x",
                "object": "chat.completion",
                "choices": [{"index": 0, "message": {"role": "assistant", "content": text}}],
            },
        )


@pytest.fixture
def chat_server() -> Iterator[ChatServer]:
    state = ChatServer(base_url="")

    class Handler(BaseHTTPRequestHandler):
        def do_POST(self) -> None:
            length = int(self.headers.get("content-length", 0))
            body = json.loads(self.rfile.read(length) or b"{}")
            state.requests.append({"path": self.path, "headers": dict(self.headers), "body": body})
            if not state.replies:
                status, reply, headers = 500, {"error": {"message": "no reply scripted"}}, {}
            elif len(state.replies) > 1:
                status, reply, headers = state.replies.pop(0)
            else:
                status, reply, headers = state.replies[0]
            data = reply.encode() if isinstance(reply, str) else json.dumps(reply).encode()
            self.send_response(status)
            self.send_header("content-type", "application/json")
            self.send_header("content-length", str(len(data)))
            for name, value in headers.items():
                self.send_header(name, value)
            self.end_headers()
            self.wfile.write(data)

        def log_message(self, *args: object) -> None:  # keep test output clean
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True)
    thread.start()
    state.base_url = f"http://127.0.0.1:{server.server_address[1]}/v1"
    try:
        yield state
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=5)


@pytest.fixture
def frame_factory() -> Callable[[int], RGBDFrame]:
    """Frames with distinct images (so answer caches keyed on the image do not collide)."""

    def make(seed: int) -> RGBDFrame:
        rng = np.random.default_rng(seed)
        rgb = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
        depth = np.full((24, 32), 0.7, np.float32)
        camera = CameraIntrinsics(fx=30.0, fy=30.0, cx=15.5, cy=11.5, width=32, height=24)
        return RGBDFrame(scene_id=f"vlm-{seed}", rgb=rgb, depth=depth, intrinsics=camera)

    return make
