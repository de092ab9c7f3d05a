"""A loopback stand-in for the Hugging Face hub, in the layout ``huggingface_hub`` resolves:

- ``GET /api/models/<org>/<name>/revision/<rev>?blobs=true``: the model info (``sha``, ``siblings``
  with ``size``, ``blobId`` and, for large files, ``lfs.sha256``), what ``HfApi.model_info(...,
  files_metadata=True)`` reads;
- ``GET /<org>/<name>/resolve/<rev>/<path>``: the file's bytes, honouring ``Range: bytes=N-``
  (206), what ``hf_hub_url`` names.

``<rev>`` is ``main`` or the repository's commit. Every request is recorded (method, path,
Range header), and ``corrupt`` names files served with other bytes than the listing's digest says.
"""

from __future__ import annotations

import hashlib
import json
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import unquote, urlsplit

LFS_SUFFIXES = (".safetensors", ".bin", ".ckpt", ".pth", ".pt")


@dataclass
class Repo:
    files: dict[str, bytes]
    commit: str = ""

    def __post_init__(self) -> None:
        if not self.commit:
            self.commit = hashlib.sha1(json.dumps(sorted(self.files)).encode()).hexdigest()

    def info(self, repo_id: str) -> dict:
        siblings = []
        for name, data in sorted(self.files.items()):
            entry = {"rfilename": name, "size": len(data),
                     "blobId": hashlib.sha1(f"blob {len(data)}\0".encode() + data).hexdigest()}
            if name.endswith(LFS_SUFFIXES):
                entry["lfs"] = {"size": len(data), "sha256": hashlib.sha256(data).hexdigest(), "pointerSize": 134}
            siblings.append(entry)
        return {"id": repo_id, "modelId": repo_id, "sha": self.commit, "siblings": siblings}


@dataclass
class Hub:
    repos: dict[str, Repo] = field(default_factory=dict)
    corrupt: set[str] = field(default_factory=set)  # "<repo>/<file>" served altered
    requests: list[tuple[str, str, str | None]] = field(default_factory=list)
    endpoint: str = ""

    def file_gets(self, name: str) -> list[str | None]:
        """The Range headers of every GET of a file whose path ends in ``name``."""
        return [rng for method, path, rng in self.requests if method == "GET" and "/resolve/" in path and path.endswith(name)]


def _handler(hub: Hub) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            path = unquote(urlsplit(self.path).path)
            hub.requests.append(("GET", path, self.headers.get("Range")))
            parts = path.strip("/").split("/")
            if parts[:2] == ["api", "models"] and len(parts) >= 6 and parts[4] == "revision":
                return self._info("/".join(parts[2:4]), parts[5])
            if len(parts) >= 5 and parts[2] == "resolve":
                return self._file("/".join(parts[:2]), parts[3], "/".join(parts[4:]))
            self._send(404, b'{"error": "not found"}', {"content-type": "application/json"})

        def _repo(self, repo_id: str, revision: str) -> Repo | None:
            repo = hub.repos.get(repo_id)
            return repo if repo is not None and revision in ("main", repo.commit) else None

        def _info(self, repo_id: str, revision: str) -> None:
            repo = self._repo(repo_id, revision)
            if repo is None:
                return self._send(404, json.dumps({"error": f"{repo_id}@{revision} not found"}).encode(),
                                  {"content-type": "application/json", "x-error-code": "RepoNotFound"})
            self._send(200, json.dumps(repo.info(repo_id)).encode(), {"content-type": "application/json"})

        def _file(self, repo_id: str, revision: str, name: str) -> None:
            repo = self._repo(repo_id, revision)
            if repo is None or name not in repo.files:
                return self._send(404, b"not found", {"x-error-code": "EntryNotFound"})
            data = repo.files[name]
            if f"{repo_id}/{name}" in hub.corrupt:
                data = bytes(b ^ 0xFF for b in data)  # same size, other bytes
            start = 0
            wanted = self.headers.get("Range")
            if wanted and wanted.startswith("bytes="):
                start = int(wanted[len("bytes="):].split("-")[0])
            headers = {"x-repo-commit": repo.commit, "etag": f'"{hashlib.sha256(data).hexdigest()}"'}
            if start:
                headers["content-range"] = f"bytes {start}-{len(data) - 1}/{len(data)}"
                return self._send(206, data[start:], headers)
            self._send(200, data, headers)

        def _send(self, status: int, body: bytes, headers: dict[str, str]) -> None:
            self.send_response(status)
            for name, value in headers.items():
                self.send_header(name, value)
            self.send_header("content-length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args: object) -> None:
            pass

    return Handler


@contextmanager
def serve_hub(hub: Hub) -> Iterator[Hub]:
    """Serve ``hub`` on a loopback port for the duration of the block (``hub.endpoint`` is its URL)."""
    server = ThreadingHTTPServer(("127.0.0.1", 0), _handler(hub))
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True)
    thread.start()
    hub.endpoint = f"http://127.0.0.1:{server.server_address[1]}"
    try:
        yield hub
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=5)
