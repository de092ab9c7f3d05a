"""The deployments as an operator meets them, on a real Prefect server and a real process worker.

    .venv/bin/python scripts/deploy_check.py [--scenes 6] [--skip-crash]

From the repository root (the checkout workers run from), in a throwaway PREFECT_HOME:

1. ``prefect server start``; ``prefect work-pool create scenecomplete --type process``;
2. ``prefect --no-prompt deploy --all`` (its build step makes the crash automation and the
   default dataset), then a **bare** ``prefect deployment run reconstruct-dataset/on-demand``,
   which must complete with the defaults; the nightly schedule must be active;
2b. the same deployment on an S3 dataset: the default dataset copied to a loopback S3 server
   (``tests/support/s3server.py``), read from there and the results written there, with the
   server's endpoint and key pair in an ``S3Storage`` block only — the workers' environment has
   no ``AWS_*`` or ``SCENECOMPLETE_S3_ENDPOINT`` variable (skip with ``--skip-s3``);
3. a run on ``--scenes`` generated scenes, its worker's whole process group SIGKILLed while it
   runs: the seconds until the server marks the run Crashed, with no one acting (bar: 300 s);
4. a rerun of the same dataset and output, on a fresh worker: it must complete and name the
   crashed run it resumes.

With ``--healthy-s 210``, also a flow that only waits that long, with heartbeats on: the
automation must leave it Running until it completes (no false Crashed).

Prints one JSON line of the measurements; exit 1 if a bar is missed. Takes 4-8 minutes.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
CRASH_BAR_S = 300.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _prefect(env: dict[str, str], *args: str, timeout: float = 600) -> str:
    done = subprocess.run([str(BIN / "prefect"), *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout)
    if done.returncode != 0:
        raise SystemExit(f"prefect {' '.join(args)} failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}")
    return done.stdout


def _wait_healthy(url: str, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(f"{url}/health", timeout=2):
                return
        except OSError:
            time.sleep(1)
    raise SystemExit(f"no Prefect server at {url} after {timeout} s")


def _start_server(env: dict[str, str], home: Path, port: int) -> subprocess.Popen:
    return subprocess.Popen(
        [str(BIN / "prefect"), "server", "start", "--port", str(port)], cwd=home, env=env,
        stdout=(home / "server.log").open("wb"), stderr=subprocess.STDOUT, start_new_session=True,
    )


def _start_worker(env: dict[str, str], log: Path) -> subprocess.Popen:
    # Its own session: killing the group kills the worker and the flow-run processes it started.
    return subprocess.Popen(
        [str(BIN / "prefect"), "worker", "start", "--pool", "scenecomplete"], cwd=REPO, env=env,
        stdout=log.open("ab"), stderr=subprocess.STDOUT, start_new_session=True,
    )


def _run_deployment(env: dict[str, str], *params: str) -> str:
    args = ["deployment", "run", "reconstruct-dataset/on-demand"]
    for param in params:
        args += ["--param", param]
    out = _prefect(env, *args)
    for line in out.splitlines():
        if "UUID:" in line:
            return line.split("UUID:")[1].strip()
    raise SystemExit(f"no flow run id in: {out}")


def _state(client, run_id: str):
    return client.read_flow_run(run_id).state


def _wait_state(client, run_id: str, types: set[str], timeout: float) -> tuple[str, float]:
    started = time.monotonic()
    while time.monotonic() - started < timeout:
        state = _state(client, run_id)
        if state is not None and state.type.value in types:
            return state.type.value, time.monotonic() - started
        time.sleep(2)
    state = _state(client, run_id)
    return (state.type.value if state else "NONE"), time.monotonic() - started


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=6, help="generated scenes of the run that is killed")
    parser.add_argument("--skip-crash", action="store_true", help="only deploy, the bare run and the S3 run")
    parser.add_argument("--skip-s3", action="store_true", help="no run on an S3 dataset")
    parser.add_argument("--healthy-s", type=float, default=0.0,
                        help="also run a healthy flow this long with heartbeats on: the automation must leave it alone")
    args = parser.parse_args()

    home = Path(tempfile.mkdtemp(prefix="scenecomplete-deploy-check-"))
    port = _free_port()
    url = f"http://127.0.0.1:{port}/api"
    # Whatever reaches S3 in a flow run must come from the storage block (phase 2b).
    clean = {name: value for name, value in os.environ.items() if not name.startswith(_S3_VARIABLE_PREFIXES)}
    env = {
        **clean, "PREFECT_HOME": str(home), "PREFECT_API_URL": url, "PATH": f"{BIN}:{os.environ.get('PATH', '')}",
        "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "PREFECT_UI_ENABLED": "false", "PREFECT_LOGGING_LEVEL": "INFO",
    }
    os.environ.update({"PREFECT_HOME": str(home), "PREFECT_API_URL": url})
    server = _start_server(env, home, port)
    workers: list[subprocess.Popen] = []
    result: dict[str, object] = {}
    try:
        _wait_healthy(url)
        _prefect(env, "work-pool", "create", "scenecomplete", "--type", "process")
        began = time.monotonic()
        _prefect(env, "--no-prompt", "deploy", "--all")
        result["deploy_s"] = round(time.monotonic() - began, 1)
        workers.append(_start_worker(env, home / "worker1.log"))

        from prefect import get_client

        with get_client(sync_client=True) as client:
            nightly = client.read_deployment_by_name("reprocess-dataset/nightly")
            result["nightly_schedule_active"] = all(s.active for s in nightly.schedules) and bool(nightly.schedules)
            bare = _run_deployment(env)
            state, took = _wait_state(client, bare, {"COMPLETED", "FAILED", "CRASHED", "CANCELLED"}, 600)
            result.update(bare_run_state=state, bare_run_s=round(took, 1))
            if not args.skip_s3:
                result.update(_s3_run(env, client, home))
            if args.healthy_s > 0:
                result["healthy_run_states"] = _healthy_run(env, args.healthy_s)
            if args.skip_crash:
                return _report(result)

            from scenecomplete.benchmark.run import ensure_default_set

            dataset = ensure_default_set(home / "crash-dataset", seeds=list(range(1, args.scenes + 1)))
            out = f"file://{home}/crash-results"
            doomed = _run_deployment(env, f"dataset_url={dataset}", f"out_url={out}")
            _wait_state(client, doomed, {"RUNNING"}, 300)
            time.sleep(40)  # past the first heartbeat, with scenes in flight
            os.killpg(workers[0].pid, signal.SIGKILL)
            workers[0].wait()
            killed = time.monotonic()
            state, _ = _wait_state(client, doomed, {"CRASHED", "COMPLETED", "FAILED", "CANCELLED"}, CRASH_BAR_S + 120)
            result.update(killed_run_state=state, crashed_after_kill_s=round(time.monotonic() - killed, 1))

            workers.append(_start_worker(env, home / "worker2.log"))
            rerun = _run_deployment(env, f"dataset_url={dataset}", f"out_url={out}")
            state, took = _wait_state(client, rerun, {"COMPLETED", "FAILED", "CRASHED", "CANCELLED"}, 900)
            doomed_name = client.read_flow_run(doomed).name
            stages = [
                a for a in client.read_artifacts(limit=200)
                if a.key == "dataset-stages" and str(a.flow_run_id) == rerun
            ]
            text = str(stages[0].data) if stages else ""
            result.update(
                rerun_state=state, rerun_s=round(took, 1), rerun_name=client.read_flow_run(rerun).name,
                rerun_names_the_crashed_run=f"Resumes {doomed_name} ({doomed})" in text,
            )
        return _report(result)
    finally:
        for worker in workers:
            if worker.poll() is None:
                os.killpg(worker.pid, signal.SIGTERM)
                try:
                    worker.wait(timeout=20)
                except subprocess.TimeoutExpired:  # a worker may ignore SIGTERM while it polls
                    os.killpg(worker.pid, signal.SIGKILL)
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=60)
        print(f"logs: {home}", file=sys.stderr)


def _s3_run(env: dict[str, str], client, home: Path) -> dict[str, object]:
    """The default dataset through the deployment from and to a loopback S3 server, its
    credentials in a block alone: the run's state and what it committed there."""
    sys.path.insert(0, str(REPO))
    from flows.storage import S3Storage, open_store
    from scenecomplete.datasets import open_dataset
    from tests.support.s3server import S3Server

    assert not any(name.startswith(_S3_VARIABLE_PREFIXES) for name in env), "the worker would see S3 settings"
    server = S3Server(home / "s3" / "data").start()
    try:
        bucket = server.create_bucket("deploy-check")
        source = REPO / "demo-output" / "input"  # the default dataset the build step wrote
        files = [path for path in sorted(source.rglob("*")) if path.is_file()]
        for path in files:
            server.client().upload_file(str(path), bucket, f"datasets/demo/{path.relative_to(source).as_posix()}")
        S3Storage(
            endpoint_url=server.endpoint_url, region=server.region,
            access_key_id=server.access_key, secret_access_key=server.secret_key,
        ).save("deploy-check-s3", overwrite=True)
        dataset, out = f"s3://{bucket}/datasets/demo", f"s3://{bucket}/results"
        run = _run_deployment(env, f"dataset_url={dataset}", f"out_url={out}", "storage_block=deploy-check-s3")
        state, took = _wait_state(client, run, {"COMPLETED", "FAILED", "CRASHED", "CANCELLED"}, 600)
        store = open_store(out, "deploy-check-s3")
        from scenecomplete.storage.s3 import s3_options_scope

        with s3_options_scope(store.s3_options):
            scenes = open_dataset(dataset).scene_ids()
        statuses = {scene: getattr(store.read_manifest(scene), "status", None) for scene in scenes}
        parameters = str(client.read_flow_run(run).parameters)
        return {
            "s3_run_state": state, "s3_run_s": round(took, 1), "s3_files_uploaded": len(files),
            "s3_scenes_committed": {scene: status.value if status else None for scene, status in statuses.items()},
            "s3_secret_in_parameters": server.secret_key in parameters or server.access_key in parameters,
        }
    finally:
        server.close()


_S3_VARIABLE_PREFIXES = ("AWS_", "SCENECOMPLETE_S3_")


def _healthy_run(env: dict[str, str], seconds: float) -> list[str]:
    """A flow that only waits, well past the automation's 90 s, sending heartbeats: its states."""
    code = f"import time\nfrom prefect import flow\n@flow\ndef waits():\n    time.sleep({seconds})\n    return 'alive'\nwaits()\n"
    subprocess.run([sys.executable, "-c", code], env={**env, "PREFECT_FLOWS_HEARTBEAT_FREQUENCY": "30"},
                   capture_output=True, timeout=seconds + 300, check=False)
    from prefect import get_client
    from prefect.client.schemas.filters import FlowFilter, FlowFilterName

    with get_client(sync_client=True) as client:
        [run] = client.read_flow_runs(flow_filter=FlowFilter(name=FlowFilterName(any_=["waits"])), limit=1)
        return [state.type.value for state in client.read_flow_run_states(run.id)]


def _report(result: dict[str, object]) -> int:
    print(json.dumps(result))
    ok = result.get("bare_run_state") == "COMPLETED" and result.get("nightly_schedule_active") is True
    if "s3_run_state" in result:
        committed = result["s3_scenes_committed"]
        ok &= result["s3_run_state"] == "COMPLETED" and result["s3_secret_in_parameters"] is False
        ok &= bool(committed) and all(status in ("complete", "empty") for status in committed.values())  # type: ignore[union-attr]
    if "healthy_run_states" in result:
        ok &= result["healthy_run_states"] == ["PENDING", "RUNNING", "COMPLETED"]
    if "killed_run_state" in result:
        ok &= result["killed_run_state"] == "CRASHED" and float(result["crashed_after_kill_s"]) <= CRASH_BAR_S  # type: ignore[arg-type]
        ok &= result.get("rerun_state") == "COMPLETED" and result.get("rerun_names_the_crashed_run") is True
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
