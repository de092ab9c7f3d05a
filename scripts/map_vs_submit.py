"""The scene graph's fan-out two ways: a submit per hypothesis and stage (as ``PrefectExecutor``
does) against one ``Task.map`` per stage. Trivial steps, so only the orchestration is timed.

    .venv/bin/python scripts/map_vs_submit.py [--hypotheses 48] [--stages 4] [--repeats 3]

Each hypothesis is a chain of ``--stages`` steps (inpaint → generate → scale → register); the
map form maps each stage over the previous stage's futures. Prints one JSON line: per form,
the flow's wall seconds and this process's CPU seconds per repeat (forms alternate; CPU moves
less with the machine's load than wall does), and the upstream task runs the server recorded
for a few of the last stage's runs (what the UI draws as the graph).
"""

from __future__ import annotations

import argparse
import json
import os
import time

from prefect import flow, task
from prefect.task_runners import ThreadPoolTaskRunner


@task(task_run_name="step-{label}")
def step(previous: int, label: str = "") -> int:
    return previous + 1


@task
def mapped_step(previous: int) -> int:
    return previous + 1


@flow(task_runner=ThreadPoolTaskRunner(max_workers=4))
def by_submit(hypotheses: int, stages: int) -> list[str]:
    last = []
    for h in range(hypotheses):
        future = None
        for s in range(stages):
            future = step.submit(0 if future is None else future, label=f"h{h}-s{s}")
        last.append(future)
    return [str(f.task_run_id) for f in last if f.result() is not None]


@flow(task_runner=ThreadPoolTaskRunner(max_workers=4))
def by_map(hypotheses: int, stages: int) -> list[str]:
    futures = mapped_step.map([0] * hypotheses)
    for _ in range(stages - 1):
        futures = mapped_step.map(futures)
    return [str(f.task_run_id) for f in futures if f.result() is not None]


def upstream_counts(run_ids: list[str]) -> list[int]:
    from prefect import get_client

    with get_client(sync_client=True) as client:
        deadline = time.monotonic() + 30
        while True:  # task runs reach the server through events, a moment after they end
            try:
                runs = [client.read_task_run(run_id) for run_id in run_ids[:5]]
                break
            except Exception:  # noqa: BLE001 - not recorded yet
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)
    return [sum(len(v) for v in run.task_inputs.values()) for run in runs]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--hypotheses", type=int, default=48)
    parser.add_argument("--stages", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    from prefect.testing.utilities import prefect_test_harness

    walls: dict[str, list[float]] = {"submit": [], "map": []}
    cpu: dict[str, list[float]] = {"submit": [], "map": []}
    deps: dict[str, list[int]] = {}
    with prefect_test_harness(server_startup_timeout=120):
        by_submit(2, 2), by_map(2, 2)  # warm: imports, the first connection
        for repeat in range(args.repeats):
            order = [("submit", by_submit), ("map", by_map)]
            for name, form in order if repeat % 2 == 0 else order[::-1]:
                started, cpu_started = time.perf_counter(), time.process_time()
                ids = form(args.hypotheses, args.stages)
                walls[name].append(round(time.perf_counter() - started, 2))
                cpu[name].append(round(time.process_time() - cpu_started, 2))
                deps[name] = upstream_counts(ids)
    print(json.dumps({**vars(args), "wall_s": walls, "cpu_s": cpu, "upstream_of_last_stage_runs": deps, "load": os.getloadavg()[0]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
