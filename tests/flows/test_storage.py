"""Results in object storage: credentials from the environment or a block, and an outage mid-run."""

from __future__ import annotations

import threading
from collections import Counter

from prefect.client.orchestration import get_client

from flows.dataset import reconstruct_dataset
from flows.scene import reconstruct_scene_flow
from flows.storage import S3Storage, open_store
from scenecomplete.model import SceneStatus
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
    try:
        log = tmp_path / "generate.log"
        pipeline = config(generate=CountingGenerateConfig(log=str(log), first_call="outage"))
        out = f"s3://{bucket}/run"
        state = reconstruct_dataset(str(box_dataset), out, config=pipeline, max_in_flight=1, return_state=True)
    finally:
        HOOKS.pop("outage", None)
    summary = state.result()
    assert (summary.completed, summary.failed) == (3, 0)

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
