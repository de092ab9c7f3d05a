"""`scenecomplete models fetch` end to end against a loopback stand-in for the model hub: every
checkpoint of the foundation profile, resumed downloads, digest mismatches, a local mirror, a lock."""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from scenecomplete.cli import app
from scenecomplete.pipeline.config import load_pipeline_config
from scenecomplete.pipeline.doctor import diagnose
from scenecomplete.pipeline.fetch import LOCK_NAME, plan
from tests.support.hub import Hub, Repo, serve_hub

runner = CliRunner(env={"COLUMNS": "200"})


def _example_name(pattern: str) -> str:
    """A file name a pattern matches (its first alternative): ``*/*.json`` -> ``part/file.json``."""
    first = pattern.split("|")[0]
    return first.replace("*/", "part/", 1).replace("*", "file")


def _foundation_hub() -> Hub:
    """One repository per checkpoint the foundation profile needs, with a file per include pattern
    and per file its backend looks for (large ones 300 kB, so a download spans several reads), and
    one file no pattern takes."""
    hub = Hub()
    for source in plan(load_pipeline_config("foundation"), Path("/unused"))[0]:
        spec = source.weights
        names = [*spec.markers, *(_example_name(p) for p in spec.include)] or ["config.json", "model.safetensors"]
        files = {}
        for name in names:
            seed = hashlib.sha256(f"{spec.hf_id}/{name}".encode()).digest()
            large = name.endswith((".safetensors", ".bin", ".ckpt"))
            files[name] = seed * (300_000 // 32) if large else json.dumps({"name": name}).encode()
        files["original_checkpoint.pt"] = b"not asked for"
        hub.repos[spec.hf_id] = Repo(files)
    return hub


@pytest.fixture
def hub():
    with serve_hub(_foundation_hub()) as served:
        yield served


@pytest.fixture(autouse=True)
def _no_weights_here(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "empty-hf-cache"))
    monkeypatch.delenv("SCENECOMPLETE_WEIGHTS_DIR", raising=False)
    monkeypatch.delenv("HF_TOKEN", raising=False)


def _fetch(*args: str):
    return runner.invoke(app, ["models", "fetch", "--profile", "foundation", *args])


def test_fetch_puts_every_checkpoint_where_the_backends_look_and_pins_it(hub, tmp_path, monkeypatch):
    target = tmp_path / "weights"
    result = _fetch("--dir", str(target), "--endpoint", hub.endpoint)
    assert result.exit_code == 0, result.output
    lock = json.loads((target / LOCK_NAME).read_text())["models"]
    for hf_id, repo in hub.repos.items():
        [folder] = [f for f, entry in lock.items() if entry["repo"] == hf_id]
        assert lock[folder]["commit"] == repo.commit
        for name, data in repo.files.items():
            fetched = target / folder / name
            if name == "original_checkpoint.pt":
                assert not fetched.exists()  # no include pattern takes it
                continue
            assert fetched.read_bytes() == data
            assert lock[folder]["files"][name]["sha256"] == hashlib.sha256(data).hexdigest()
    assert not list(target.rglob("*.part"))
    # What is not weights on a hub is printed as the commands to run.
    assert f"git clone https://github.com/TencentARC/InstantMesh {target}/InstantMesh" in result.output
    assert f"git clone https://github.com/NVlabs/FoundationPose {target}/FoundationPose" in result.output
    # Every weights folder the profile reads from the hub is now found by its backend.
    monkeypatch.setenv("SCENECOMPLETE_WEIGHTS_DIR", str(target))
    weights = [c for d in diagnose(load_pipeline_config("foundation"), ["weights"]) for c in d.checks]
    hub_weights = [c for c in weights if "FoundationPose" not in c.what]
    assert hub_weights and all(c.ok for c in hub_weights), [c.fix for c in hub_weights if not c.ok]

    # A second fetch finds everything in place and downloads nothing.
    before = len([r for r in hub.requests if "/resolve/" in r[1]])
    again = _fetch("--dir", str(target), "--endpoint", hub.endpoint)
    assert again.exit_code == 0, again.output
    assert "0 file(s) fetched" in again.output
    assert len([r for r in hub.requests if "/resolve/" in r[1]]) == before


def test_an_interrupted_download_resumes_from_its_partial_file(hub, tmp_path):
    target = tmp_path / "weights"
    repo = hub.repos["facebook/dinov2-small"]
    name = "file.safetensors"
    data = repo.files[name]
    partial = target / "dinov2-small" / f"{name}.part"
    partial.parent.mkdir(parents=True)
    partial.write_bytes(data[:123_456])
    result = _fetch("--dir", str(target), "--endpoint", hub.endpoint)
    assert result.exit_code == 0, result.output
    assert "resuming at 123456 bytes" in result.output
    assert hub.file_gets(f"dinov2-small/resolve/{repo.commit}/{name}") == ["bytes=123456-"]
    assert (target / "dinov2-small" / name).read_bytes() == data
    assert not partial.exists()


def test_a_file_whose_bytes_do_not_match_its_digest_is_deleted_and_named(hub, tmp_path):
    target = tmp_path / "weights"
    hub.corrupt.add("facebook/sam2.1-hiera-large/file.safetensors")
    result = _fetch("--dir", str(target), "--endpoint", hub.endpoint)
    assert result.exit_code == 2
    sha = hashlib.sha256(hub.repos["facebook/sam2.1-hiera-large"].files["file.safetensors"]).hexdigest()
    assert re.search(rf"sam2\.1-hiera-large@\w+: file\.safetensors: digest mismatch: expected {sha}", result.output)
    folder = target / "sam2.1-hiera-large"
    assert not (folder / "file.safetensors").exists() and not (folder / "file.safetensors.part").exists()
    # The models fetched before it are kept and recorded; a fetch with the fault gone completes.
    assert "grounding-dino-tiny" in json.loads((target / LOCK_NAME).read_text())["models"]
    hub.corrupt.clear()
    assert _fetch("--dir", str(target), "--endpoint", hub.endpoint).exit_code == 0


def test_a_mirror_is_copied_and_checked_without_any_hub(hub, tmp_path):
    mirror, target = tmp_path / "mirror", tmp_path / "weights"
    assert _fetch("--dir", str(mirror), "--endpoint", hub.endpoint).exit_code == 0
    result = _fetch("--dir", str(target), "--from", str(mirror), "--endpoint", "http://127.0.0.1:9")
    assert result.exit_code == 0, result.output
    assert (target / "dinov2-small" / "file.safetensors").read_bytes() == hub.repos["facebook/dinov2-small"].files["file.safetensors"]
    assert json.loads((target / LOCK_NAME).read_text()) == json.loads((mirror / LOCK_NAME).read_text())
    # A damaged mirror file is refused by name.
    damaged = mirror / "dinov2-small" / "file.safetensors"
    damaged.write_bytes(b"x" * damaged.stat().st_size)
    (target / "dinov2-small" / "file.safetensors").unlink()
    refused = _fetch("--dir", str(target), "--from", str(mirror))
    assert refused.exit_code == 2 and "dinov2-small/file.safetensors: digest mismatch" in refused.output


def test_a_lock_fetches_its_commits_and_refuses_other_bytes(hub, tmp_path):
    first = tmp_path / "first"
    assert _fetch("--dir", str(first), "--endpoint", hub.endpoint).exit_code == 0
    lock = first / LOCK_NAME
    hub.requests.clear()
    result = _fetch("--dir", str(tmp_path / "second"), "--endpoint", hub.endpoint, "--lock", str(lock))
    assert result.exit_code == 0, result.output
    commit = hub.repos["facebook/dinov2-small"].commit
    assert ("GET", f"/api/models/facebook/dinov2-small/revision/{commit}", None) in hub.requests
    # The hub now serves other bytes under the same commit: the lock's digests refuse them.
    document = json.loads(lock.read_text())
    document["models"]["dinov2-small"]["files"]["file.safetensors"]["sha256"] = "0" * 64
    lock.write_text(json.dumps(document))
    refused = _fetch("--dir", str(tmp_path / "third"), "--endpoint", hub.endpoint, "--lock", str(lock))
    assert refused.exit_code == 2 and "is not the lock's" in refused.output


def test_an_unreachable_hub_is_one_line(tmp_path):
    result = _fetch("--dir", str(tmp_path / "w"), "--endpoint", "http://127.0.0.1:9")
    assert result.exit_code == 2
    assert "cannot reach the hub for IDEA-Research/grounding-dino-tiny@main" in result.output
