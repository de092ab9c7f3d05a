"""Resuming: a dataset run killed with SIGKILL, and reprocessing after a backend changed."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest
from prefect.settings import PREFECT_API_URL

from flows.dataset import reconstruct_dataset
from flows.reprocess import reprocess
from scenecomplete.model import SceneStatus
from scenecomplete.storage import ArtifactStore
from tests.flows.backends import config, counting_config, read_calls
from tests.flows.conftest import write_upstream_scene
from tests.pipeline.simple_backends import REGISTER_V2, box_frame

REPO = Path(__file__).resolve().parents[2]
LAYOUTS = [((-0.1, 0.0), (0.1, 0.02)), ((0.0, 0.0),), ((-0.12, 0.03), (0.0, -0.02), (0.12, 0.0)), ((0.05, 0.0),), ((-0.05, 0.0), (0.1, 0.0))]

# The child builds the same pipeline as the parent (the same artifact keys), slowed down so that
# the kill lands between scenes rather than after the last one.
CHILD = """
import sys
from flows.dataset import reconstruct_dataset
from tests.flows.backends import counting_config
reconstruct_dataset(sys.argv[1], sys.argv[2], config=counting_config(sys.argv[3], sleep=0.15), max_in_flight=1)
"""


@pytest.fixture
def five_scenes(tmp_path) -> Path:
    root = tmp_path / "dataset5"
    for index, boxes in enumerate(LAYOUTS):
        write_upstream_scene(root, box_frame(f"scene{index}", boxes=boxes))
    return root


def _manifests(out: Path) -> dict[str, tuple[str, int]]:
    """Committed manifests: scene -> (sha256, mtime in ns)."""
    found = {}
    for path in sorted(out.glob("scenes/*/manifest.json")):
        found[path.parent.name] = (hashlib.sha256(path.read_bytes()).hexdigest(), path.stat().st_mtime_ns)
    return found


def test_a_killed_dataset_run_resumes_without_losing_or_redoing_a_scene(five_scenes, tmp_path):
    out, logs = tmp_path / "out", tmp_path / "logs"
    logs.mkdir()
    env = {**os.environ, "PREFECT_API_URL": PREFECT_API_URL.value(), "PYTHONPATH": str(REPO)}
    with (tmp_path / "child.log").open("w") as child_log:
        child = subprocess.Popen(
            [sys.executable, "-c", CHILD, str(five_scenes), f"file://{out}", str(logs)],
            cwd=REPO, env=env, stdout=child_log, stderr=subprocess.STDOUT, start_new_session=True,
        )
        try:
            deadline = time.monotonic() + 90
            while not _manifests(out) and child.poll() is None and time.monotonic() < deadline:
                time.sleep(0.01)
            assert child.poll() is None, f"the run ended before it could be killed: {(tmp_path / 'child.log').read_text()[-2000:]}"
            os.kill(child.pid, signal.SIGKILL)  # no cleanup, no final state: a machine lost mid-run
        finally:
            if child.poll() is None:
                os.kill(child.pid, signal.SIGKILL)
            child.wait(timeout=30)
    assert child.returncode == -signal.SIGKILL
    committed = _manifests(out)
    assert 1 <= len(committed) < len(LAYOUTS)
    generate_before = read_calls(logs / "generate.log")

    state = reconstruct_dataset(str(five_scenes), f"file://{out}", config=counting_config(logs), return_state=True)
    summary = state.result()

    # No scene missing, the finished ones untouched and skipped, the others finished now.
    assert (summary.skipped, summary.completed, summary.failed) == (len(committed), len(LAYOUTS) - len(committed), 0)
    store = ArtifactStore(f"file://{out}")
    assert all(store.read_manifest(f"scene{i}").status is SceneStatus.COMPLETE for i in range(len(LAYOUTS)))
    after = _manifests(out)
    assert {scene: after[scene] for scene in committed} == committed
    assert all(sum(c.computed for c in o.stages.values()) == 0 for o in summary.outcomes if o.scene_id in committed)

    # Nothing done twice: a finished scene is never computed again, and of the scene in flight at
    # the kill only the step that was running (max_in_flight=1) may have been computed twice.
    generate_after = read_calls(logs / "generate.log")[len(generate_before):]
    assert not {c["scene"] for c in generate_after} & set(committed)
    per_step = Counter((c["scene"], c["object"], c["seed"]) for c in generate_before + generate_after)
    assert len(per_step) == 2 * sum(len(boxes) for boxes in LAYOUTS)  # every step of every scene ran
    assert sum(n - 1 for n in per_step.values()) <= 1
    selects = Counter(c["scene"] for c in read_calls(logs / "select.log"))
    assert set(selects) == {f"scene{i}" for i in range(len(LAYOUTS))} and all(selects[s] == 1 for s in committed)


def test_reprocess_recomputes_only_the_changed_stage_and_what_follows(box_dataset, tmp_path):
    out = f"file://{tmp_path}/out"
    first = reconstruct_dataset(str(box_dataset), out, config=config(), return_state=True).result()
    assert first.completed == 3 and first.computed_fraction == 1.0
    needed = {stage: count.total for stage, count in first.stages.items()}
    assert needed == {"enumerate": 3, "segment": 3, "inpaint": 12, "generate": 12, "scale": 12, "register": 12, "select": 3, "simulate": 3}

    # A new register version: register and select recompute, for every scene; nothing upstream.
    changed = reprocess(str(box_dataset), out, config=config(register=REGISTER_V2()), return_state=True).result()
    assert changed.completed == 3 and changed.skipped == 0
    assert {stage: count.computed for stage, count in changed.stages.items() if count.computed} == {"register": 12, "select": 3, "simulate": 3}
    assert all(outcome.changed == ["register"] for outcome in changed.outcomes)
    assert changed.computed_fraction == pytest.approx(18 / 60)

    # Run again with the same config: every scene is up to date, nothing computes.
    again = reprocess(str(box_dataset), out, config=config(register=REGISTER_V2()), return_state=True).result()
    assert again.skipped == 3 and again.computed_fraction == 0.0
    manifest = ArtifactStore(out).read_manifest("scene0")
    assert manifest.stages["register"].version == "2"
