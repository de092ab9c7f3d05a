"""Results in object storage: credentials from the environment or a block, and an outage mid-run."""

from __future__ import annotations

import logging
import threading
from collections import Counter
from pathlib import Path

from prefect.client.orchestration import get_client

from flows.dataset import reconstruct_dataset
from flows.runs import run_name
from flows.scene import reconstruct_scene_flow
from flows.storage import S3Storage, open_store
from scenecomplete.model import SceneStatus
from scenecomplete.storage.s3 import ENDPOINT_VARIABLES
from tests.flows.backends import HOOKS, CountingGenerateConfig, config, read_calls


def test_a_storage_outage_mid_run_is_retried_and_nothing_is_lost(box_dataset, tmp_path, s3_private_server, s3_env, monkeypatch):
    server = s3_private_server
    s3_env(server)
    bucket = server.create_bucket()
    monkeypatch.setenv("SCENECOMPLETE_RETRY_DELAY_SCALE", "0.5")  # 0.5 s, 2 s, 8 s (+ jitter)

    def outage() -> None:  # from inside the first generate call: the server goes away for ~1 s
        server.stop()
        threading.Timer(1.0, server.start).start()

    HOOKS["outage"] = outage
    warnings = _Lines(logging.WARNING)
    logging.getLogger("prefect.task_runs").addHandler(warnings)
    try:
        log = tmp_path / "generate.log"
        pipeline = config(generate=CountingGenerateConfig(log=str(log), first_call="outage"))
        out = f"s3://{bucket}/run"
        state = reconstruct_dataset(str(box_dataset), out, config=pipeline, max_in_flight=1, return_state=True)
    finally:
        HOOKS.pop("outage", None)
        logging.getLogger("prefect.task_runs").removeHandler(warnings)
    summary = state.result()
    assert (summary.completed, summary.failed) == (3, 0)
    # The outage is in the log at WARNING, not only in Prefect's INFO line about the retry.
    assert any("transient failure on try 1" in line and "retrying" in line for line in warnings.lines)
    # The tries that failed computed enumerate, segment and the first inpaint; the try that
    # committed read them back. Both are this run's work: every step call counted once, none lost.
    first_scene = next(o for o in summary.outcomes if o.scene_id == "scene0")
    assert first_scene.attempts >= 2 and first_scene.failed_attempt_seconds > 0
    assert all(first_scene.stages[s].computed == first_scene.stages[s].total for s in ("enumerate", "segment", "inpaint"))
    assert first_scene.wall_seconds >= first_scene.run_seconds >= first_scene.compute_seconds > 0

    # The first call's output could not be written: it was computed again on the retry; no other was.
    calls = Counter((c["scene"], c["object"], c["seed"]) for c in read_calls(log))
    first = next(iter(calls))
    assert calls[first] == 2 and all(n == 1 for key, n in calls.items() if key != first)

    store = open_store(out)
    for scene_id in ("scene0", "scene1", "scene2"):
        manifest = store.read_manifest(scene_id)
        assert manifest.status is SceneStatus.COMPLETE
        for ref in manifest.files.values():
            store.get_bytes(ref)  # present, and its hash verifies
        for placed in manifest.objects:
            for hypothesis in placed.hypotheses:
                assert store.exists(hypothesis.mesh.key)
    # What scene0 finished before the outage survived it and was read back, not recomputed.
    counts = {t.stage: t.calls for t in store.read_manifest("scene0").timings}
    assert counts["enumerate"] == 0 and counts["segment"] == 0 and counts["inpaint"] == 3


def test_credentials_come_from_a_block_and_never_become_parameters(box_dataset, s3_bucket):
    server = s3_bucket.server
    S3Storage(
        endpoint_url=server.endpoint_url, region=server.region,
        access_key_id=server.access_key, secret_access_key=server.secret_key,
    ).save("flow-test-results", overwrite=True)
    block = S3Storage.load("flow-test-results")
    assert server.secret_key not in repr(block) and server.secret_key not in repr(block.storage_options())

    out = s3_bucket.url("block-run")
    state = reconstruct_scene_flow(
        str(box_dataset), "scene1", out, config=config(seeds=1), storage_block="flow-test-results", return_state=True
    )
    assert state.is_completed()
    store = open_store(out, "flow-test-results")
    assert store.read_manifest("scene1").status is SceneStatus.COMPLETE
    assert server.secret_key not in repr(store) and server.secret_key not in repr(store._storage_options)

    with get_client(sync_client=True) as client:
        run = client.read_flow_run(state.state_details.flow_run_id)
    assert run.parameters["storage_block"] == "flow-test-results"
    assert server.secret_key not in str(run.parameters) and server.access_key not in str(run.parameters)


class _Lines(logging.Handler):
    def __init__(self, level: int) -> None:
        super().__init__(level)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(record.getMessage())


def _upload(server, bucket: str, root: Path, prefix: str) -> str:
    client = server.client()
    for path in sorted(root.rglob("*")):
        if path.is_file():
            client.upload_file(str(path), bucket, f"{prefix}/{path.relative_to(root).as_posix()}")
    return f"s3://{bucket}/{prefix}"


def test_an_s3_dataset_is_read_with_the_storage_block_alone(box_dataset, s3_bucket, monkeypatch):
    """Input and output on the loopback server, its endpoint and key pair only in the block."""
    server = s3_bucket.server
    for name in (*ENDPOINT_VARIABLES, "AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_ENDPOINT_URL"):
        monkeypatch.delenv(name, raising=False)
    S3Storage(
        endpoint_url=server.endpoint_url, region=server.region,
        access_key_id=server.access_key, secret_access_key=server.secret_key,
    ).save("flow-test-inputs", overwrite=True)
    dataset = _upload(server, s3_bucket.name, box_dataset, "inputs/boxes")
    out = s3_bucket.url("from-s3-inputs")

    state = reconstruct_dataset(dataset, out, config=config(seeds=1), storage_block="flow-test-inputs", return_state=True)
    summary = state.result()
    assert (summary.completed, summary.failed) == (3, 0)
    store = open_store(out, "flow-test-inputs")
    assert all(store.read_manifest(s).status is SceneStatus.COMPLETE for s in ("scene0", "scene1", "scene2"))
    with get_client(sync_client=True) as client:
        run = client.read_flow_run(state.state_details.flow_run_id)
    assert run.name == run_name("dataset", {"dataset_url": dataset, "out_url": out})  # what it reads, where it writes
