"""``scenecomplete models fetch``: every checkpoint a pipeline needs, into one weights folder.

The list comes from the pipeline's own backends: each stage's ``needed_weights()`` (the model
id, revision, files and folder name of every weights folder it reads). Files land in
``<dir>/<folder>/``, the layout ``$SCENECOMPLETE_WEIGHTS_DIR`` is read in, so after a fetch
``export SCENECOMPLETE_WEIGHTS_DIR=<dir>`` is the whole set-up of the weights.

- **From the hub** (the Hugging Face hub, or any server with its layout: ``--endpoint`` or
  ``$HF_ENDPOINT``): the revision is resolved to a commit once, the file list and each file's
  digest come from the hub's model info (the LFS SHA-256 of large files, the git blob id of small
  ones), and every file is downloaded from ``<endpoint>/<repo>/resolve/<commit>/<file>``.
- **From a mirror** (``--from DIR``, a folder an earlier fetch wrote): the files its lock lists.
- **Resumable:** a file is written to ``<file>.part`` and renamed when complete and checked; an
  interrupted fetch continues from the partial file with an HTTP range request, and files already
  present with the right digest are not fetched again.
- **Digest-checked:** a file whose bytes do not match the expected digest is deleted and the
  fetch fails naming it, the expected and the received digest.
- **Pinned:** ``<dir>/scenecomplete-models.json`` records, per folder, the repository, the commit
  and every file's size and SHA-256. ``--lock FILE`` (such a record from another machine) fetches
  exactly those commits and refuses any file whose digest differs.

What is not weights on a hub (the InstantMesh and FoundationPose code clones, FoundationPose's
and BrushNet's weights from their authors' links) is returned as :class:`ManualStep` commands.
"""

from __future__ import annotations

import fnmatch
import hashlib
import json
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

from scenecomplete.backends.foundation._common import TorchBackendConfig, Weights
from scenecomplete.errors import SceneCompleteError
from scenecomplete.pipeline.config import PipelineConfig
from scenecomplete.pipeline.steps import stage_names

LOCK_NAME = "scenecomplete-models.json"
DEFAULT_ENDPOINT = "https://huggingface.co"
CHUNK = 1 << 20


class FetchFailed(SceneCompleteError, RuntimeError):
    """A checkpoint could not be fetched or did not match its digest; the message names the file."""


@dataclass(frozen=True)
class ModelSource:
    """One weights folder a stage's backend reads, and where it comes from."""

    stage: str
    backend: str
    field: str
    weights: Weights


@dataclass(frozen=True)
class ManualStep:
    """Something a fetch cannot download (a code clone, weights behind an author's link): its commands."""

    stage: str
    backend: str
    commands: tuple[str, ...]


@dataclass
class FetchReport:
    """What a fetch did: per folder its commit and files, and the manual steps left to the user."""

    target: Path
    fetched: dict[str, dict[str, Any]] = field(default_factory=dict)
    downloaded: list[str] = field(default_factory=list)
    present: list[str] = field(default_factory=list)
    manual: list[ManualStep] = field(default_factory=list)


def plan(pipeline: PipelineConfig, target: Path) -> tuple[list[ModelSource], list[ManualStep]]:
    """The hub checkpoints and the manual steps of every stage's backend, in the step table's order."""
    sources: list[ModelSource] = []
    manual: list[ManualStep] = []
    for stage in stage_names():
        config = pipeline.stage(stage)
        if not isinstance(config, TorchBackendConfig):
            continue
        steps = [command.format(dir=target) for command in config.manual_setup]
        for name, spec in config.needed_weights().items():
            if spec.how_to_get:
                steps.append(f"# {spec.what} ({stage}.{name}): {spec.how_to_get}")
            else:
                sources.append(ModelSource(stage, config.name, name, spec))
        if steps:
            manual.append(ManualStep(stage, config.name, tuple(steps)))
    return sources, manual


def fetch_models(
    pipeline: PipelineConfig,
    target: str | os.PathLike[str],
    *,
    endpoint: str | None = None,
    mirror: str | os.PathLike[str] | None = None,
    lock: str | os.PathLike[str] | None = None,
    token: str | None = None,
    say: Callable[[str], None] = lambda line: None,
) -> FetchReport:
    """Fetch every checkpoint of ``pipeline`` into ``target`` (see the module docstring)."""
    target = Path(target).expanduser()
    target.mkdir(parents=True, exist_ok=True)
    sources, manual = plan(pipeline, target)
    pins = _read_lock(Path(lock)) if lock else {}
    recorded = _read_lock(target / LOCK_NAME) if (target / LOCK_NAME).is_file() else {}
    mirror_lock = _read_lock(Path(mirror) / LOCK_NAME) if mirror else {}
    report = FetchReport(target=target, manual=manual)
    for source in sources:
        folder = source.weights.folder
        if folder in report.fetched:
            continue  # two stages reading one model (or one backend named twice)
        say(f"{source.stage}.{source.backend}: {source.weights.hf_id} -> {target / folder}")
        if mirror is not None:
            entry = _from_mirror(source, Path(mirror), mirror_lock, pins.get(folder), target, report, say)
        else:
            hub = _Hub(endpoint or os.environ.get("HF_ENDPOINT") or DEFAULT_ENDPOINT, token)
            entry = _from_hub(source, hub, pins.get(folder), target, report, say)
        report.fetched[folder] = entry
        recorded[folder] = entry
        _write_lock(target / LOCK_NAME, recorded)  # after each folder: an interrupted fetch keeps what it has
    return report


# ---------------------------------------------------------------------------- the hub


class _Hub:
    """The few calls a fetch makes to a hub: model info at a revision, and file bytes by range."""

    def __init__(self, endpoint: str, token: str | None) -> None:
        from huggingface_hub.utils import build_hf_headers

        self.endpoint = endpoint.rstrip("/")
        self.token = token
        self.headers = build_hf_headers(token=token or None)

    def files(self, repo: str, revision: str) -> tuple[str, list[dict[str, Any]]]:
        """``(commit, [{name, size, sha256 | git_sha1}])`` of the repository at ``revision``."""
        from huggingface_hub import HfApi
        from huggingface_hub.errors import HfHubHTTPError

        try:
            info = HfApi(endpoint=self.endpoint, token=self.token or None).model_info(repo, revision=revision, files_metadata=True)
        except HfHubHTTPError as error:
            raise FetchFailed(f"{self.endpoint}: {repo}@{revision}: {error}") from error
        except Exception as error:  # noqa: BLE001 - httpx's connection errors, named for the user
            raise FetchFailed(f"{self.endpoint}: cannot reach the hub for {repo}@{revision} ({type(error).__name__}: {error})") from error
        files = []
        for sibling in info.siblings or []:
            entry: dict[str, Any] = {"name": sibling.rfilename, "size": sibling.size}
            if sibling.lfs is not None:
                entry["sha256"] = sibling.lfs.sha256
            elif sibling.blob_id:
                entry["git_sha1"] = sibling.blob_id
            files.append(entry)
        return str(info.sha), files

    def url(self, repo: str, commit: str, name: str) -> str:
        from huggingface_hub import hf_hub_url

        return hf_hub_url(repo, name, revision=commit, endpoint=self.endpoint)


def _from_hub(
    source: ModelSource, hub: _Hub, pin: dict[str, Any] | None, target: Path, report: FetchReport, say: Callable[[str], None]
) -> dict[str, Any]:
    spec = source.weights
    repo = spec.hf_id
    if pin is not None and pin.get("repo") not in (None, repo):
        raise FetchFailed(f"the lock pins {spec.folder} to {pin['repo']!r}, but the pipeline reads {repo!r}")
    revision = pin["commit"] if pin else spec.revision
    commit, listing = hub.files(repo, revision)
    chosen = select(listing, spec.include, f"{repo}@{commit}")
    files = {}
    for entry in chosen:
        name = entry["name"]
        expected = dict(entry)
        pinned = (pin or {}).get("files", {}).get(name)
        if pinned is not None and "sha256" in expected and pinned.get("sha256") != expected["sha256"]:
            raise FetchFailed(f"{repo}@{commit}: {name}: the hub's sha256 {expected['sha256']} is not the lock's {pinned.get('sha256')}")
        if pinned is not None:
            expected["sha256"] = pinned["sha256"]
        dest = target / spec.folder / name
        files[name] = _fetch_file(partial(_http_range, hub, hub.url(repo, commit, name)), dest,
                                  expected, f"{repo}@{commit[:12]}: {name}", report, say)
    return {"repo": repo, "revision": spec.revision, "commit": commit, "stage": source.stage, "files": files}


def select(listing: list[dict[str, Any]], include: tuple[str, ...], where: str) -> list[dict[str, Any]]:
    """The files of ``listing`` that ``include`` names (see ``Weights.include``); a pattern that
    matches no file is an error naming it and what the repository holds."""
    if not include:
        return list(listing)
    chosen: dict[str, dict[str, Any]] = {}
    for pattern in include:
        for alternative in pattern.split("|"):
            matched = [entry for entry in listing if fnmatch.fnmatch(entry["name"], alternative)]
            if matched:
                chosen.update({entry["name"]: entry for entry in matched})
                break
        else:
            held = ", ".join(sorted(entry["name"] for entry in listing)[:30])
            raise FetchFailed(f"{where}: no file matches {pattern!r} (the repository holds: {held})")
    return [chosen[name] for name in sorted(chosen)]


def _http_range(hub: _Hub, url: str, start: int):
    """An open streaming response for ``url`` from byte ``start`` (the caller closes it)."""
    import httpx

    headers = dict(hub.headers)
    if start:
        headers["Range"] = f"bytes={start}-"
    client = httpx.Client(follow_redirects=True, timeout=httpx.Timeout(30.0, read=120.0))
    try:
        response = client.send(client.build_request("GET", url, headers=headers), stream=True)
    except httpx.HTTPError as error:
        client.close()
        raise FetchFailed(f"{url}: {type(error).__name__}: {error}") from error
    if response.status_code not in (200, 206):
        response.read()
        client.close()
        raise FetchFailed(f"{url}: HTTP {response.status_code}: {response.text[:200]}")
    resumed = response.status_code == 206
    return response, client, resumed


# ---------------------------------------------------------------------------- a mirror


def _from_mirror(
    source: ModelSource,
    mirror: Path,
    mirror_lock: dict[str, Any],
    pin: dict[str, Any] | None,
    target: Path,
    report: FetchReport,
    say: Callable[[str], None],
) -> dict[str, Any]:
    folder = source.weights.folder
    entry = mirror_lock.get(folder)
    if entry is None:
        raise FetchFailed(f"{mirror}: no {folder}/ in its {LOCK_NAME} (write the mirror with `scenecomplete models fetch --dir`)")
    if pin is not None and pin.get("commit") != entry.get("commit"):
        raise FetchFailed(f"{mirror}: {folder} is at commit {entry.get('commit')}, the lock pins {pin.get('commit')}")
    files = {}
    for name, recorded in entry["files"].items():
        expected = {"name": name, **recorded, **(pin or {}).get("files", {}).get(name, {})}
        src = mirror / folder / name

        def opener(start: int, src: Path = src):
            handle = open(src, "rb")
            handle.seek(start)
            return handle, None, True

        files[name] = _fetch_file(opener, target / folder / name, expected, f"{mirror}: {folder}/{name}", report, say)
    return {**entry, "files": files}


# ---------------------------------------------------------------------------- one file


def _fetch_file(
    opener: Callable[[int], Any],
    dest: Path,
    expected: dict[str, Any],
    what: str,
    report: FetchReport,
    say: Callable[[str], None],
) -> dict[str, Any]:
    """``dest`` with the expected digest: kept if already there, else fetched into ``dest.part``
    (continuing a partial one), checked, and renamed. Returns its record (size, sha256)."""
    if dest.is_file() and _matches(dest, expected):
        report.present.append(str(dest))
        return {"size": dest.stat().st_size, "sha256": expected.get("sha256") or _sha256(dest)}
    dest.parent.mkdir(parents=True, exist_ok=True)
    part = dest.with_name(dest.name + ".part")
    size = expected.get("size")
    start = part.stat().st_size if part.is_file() else 0
    if size is not None and start >= size:
        start = 0  # complete or overlong: check it by fetching again from the start
    stream, client, resumed = opener(start)
    if start and not resumed:
        start = 0  # the server sent the whole file
    say(f"  {what}" + (f" (resuming at {start} bytes)" if start else ""))
    try:
        with open(part, "ab" if start else "wb") as out:
            if hasattr(stream, "iter_bytes"):
                for chunk in stream.iter_bytes(CHUNK):
                    out.write(chunk)
            else:
                shutil.copyfileobj(stream, out, CHUNK)
    finally:
        stream.close()
        if client is not None:
            client.close()
    if not _matches(part, expected):
        got = _sha256(part)
        part.unlink()
        want = expected.get("sha256") or f"git blob {expected.get('git_sha1')}"
        raise FetchFailed(f"{what}: digest mismatch: expected {want}, received sha256 {got} ({size} bytes expected); "
                          "the partial file was deleted, fetch again")
    os.replace(part, dest)
    report.downloaded.append(str(dest))
    return {"size": dest.stat().st_size, "sha256": expected.get("sha256") or _sha256(dest)}


def _matches(path: Path, expected: dict[str, Any]) -> bool:
    size = expected.get("size")
    if size is not None and path.stat().st_size != size:
        return False
    if expected.get("sha256"):
        return _sha256(path) == expected["sha256"]
    if expected.get("git_sha1"):
        return _git_blob_sha1(path) == expected["git_sha1"]
    return False  # nothing to check against: never trusted


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(CHUNK), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _git_blob_sha1(path: Path) -> str:
    """The git object id of a file (how the hub names small files not stored in LFS)."""
    digest = hashlib.sha1(f"blob {path.stat().st_size}\0".encode())
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(CHUNK), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _read_lock(path: Path) -> dict[str, Any]:
    try:
        document = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise FetchFailed(f"{path}: cannot read the models lock ({error})") from error
    if not isinstance(document, dict) or not isinstance(document.get("models"), dict):
        raise FetchFailed(f"{path}: not a models lock (a JSON object with 'models')")
    return document["models"]


def _write_lock(path: Path, models: dict[str, Any]) -> None:
    partial = path.with_name(path.name + ".part")
    partial.write_text(json.dumps({"models": models}, indent=1, sort_keys=True))
    os.replace(partial, path)
