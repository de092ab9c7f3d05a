"""Orchestration benchmark: what Prefect costs, what reprocessing saves, what a second worker buys.

    .venv/bin/python scripts/bench_orchestration.py                      # all three, classical profile
    .venv/bin/python scripts/bench_orchestration.py --only overhead --repeats 3
    .venv/bin/python scripts/bench_orchestration.py --profile simple     # the tests' tiny backends

Not a unit test: it takes minutes and its numbers depend on the machine. Results go to
``--out`` (default ``/tmp/scenecomplete-bench-orchestration``): ``results.json`` and the
generated scenes. Every timing is reported with the load average at the time (the machine may
be shared), and where a count says the same thing a count is reported beside it.

(a) overhead   the dataset flow on N scenes (threads, one scene at a time) against a warm Prefect
               server, vs. the in-process runner on the same scenes; both into fresh stores, in
               alternating order. Bar: flow <= 1.15x in-process.
(b) reprocess  after a full run, the last stage's (select's) backend version changes and the
               reprocess flow brings the dataset up to date. Bar: >= 90% of the full run's
               compute skipped, by step calls and by time.
(c) scaling    1 vs 2 thread-pool workers and 1 vs 2 Dask worker processes (LocalCluster) on the
               same scenes. Bar: 2 workers >= 1.6x faster than 1.

The server is Prefect's own test server (SQLite, a subprocess; started once, warmed with one
run) with the same settings as the test suite (task-run recorder, event persister and triggers
off: they contend for SQLite and stall runs; the client does the same work either way).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # the simple profile's backends live in tests/
    sys.path.insert(0, str(REPO))

for name, value in {
    "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
    "PREFECT_LOGGING_LEVEL": "WARNING",
    "PREFECT_SERVER_SERVICES_TASK_RUN_RECORDER_ENABLED": "false",
    "PREFECT_SERVER_SERVICES_EVENT_PERSISTER_ENABLED": "false",
    "PREFECT_SERVER_SERVICES_TRIGGERS_ENABLED": "false",
}.items():
    os.environ.setdefault(name, value)


def load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def log(message: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')} load {load()[0]:.2f}] {message}", flush=True)


# ---------------------------------------------------------------------------- set-up


def dataset(root: Path, scenes: int) -> str:
    """N generated scenes (320x240, 3 YCB objects each), written once as BOP."""
    marker = root / "COMPLETE.json"
    if marker.exists() and json.loads(marker.read_text())["scenes"] >= scenes:
        return str(root)
    from scenecomplete.benchmark.scenes import write_benchmark_set

    shutil.rmtree(root, ignore_errors=True)
    log(f"generating {scenes} scenes in {root}")
    write_benchmark_set(str(root), seeds=range(scenes), resolution=(320, 240), n_objects=3)
    marker.write_text(json.dumps({"scenes": scenes}))
    return str(root)


def pipeline(profile: str, select_version_suffix: str = ""):
    """The pipeline; a suffix gives select a new version (a changed last stage)."""
    from scenecomplete.pipeline.config import PipelineConfig, load_pipeline_config

    if profile == "simple":
        from tests.pipeline.simple_backends import SIMPLE

        stages = {stage: make() for stage, make in SIMPLE.items()}
        config = PipelineConfig(profile="custom", seeds=4, stages=stages)
    else:
        config = load_pipeline_config(profile)
    if not select_version_suffix:
        return config
    base = type(config.stage("select"))
    changed = type(f"{base.__name__}Changed", (base,), {"version": base.version + select_version_suffix})
    stages = dict(config.stages)
    stages["select"] = changed(**config.stage("select").model_dump())
    return PipelineConfig(profile="custom", seeds=config.seeds, stages=stages)


def fresh(work: Path, name: str) -> str:
    path = work / "stores" / name
    shutil.rmtree(path, ignore_errors=True)
    return f"file://{path}"


def server_cpu() -> float:
    """CPU seconds the Prefect server process has used so far (0 when it is not ours)."""
    try:
        from prefect.server.api.server import SubprocessASGIServer

        process = SubprocessASGIServer._instances[None].server_process
        fields = Path(f"/proc/{process.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime
    except (KeyError, AttributeError, OSError, IndexError, ValueError):
        return 0.0


def process_cpu() -> float:
    t = os.times()
    return t.user + t.system


def timed(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> tuple[float, Any, list[float], list[float]]:
    before = load()
    started = time.perf_counter()
    value = fn(*args, **kwargs)
    return time.perf_counter() - started, value, before, load()


# ---------------------------------------------------------------------------- runs


def in_process(dataset_url: str, scene_ids: list[str], config, out_url: str):
    from scenecomplete.datasets import open_dataset
    from scenecomplete.pipeline.runner import reconstruct_frame
    from scenecomplete.storage import ArtifactStore

    reader, store = open_dataset(dataset_url), ArtifactStore(out_url)
    return [reconstruct_frame(reader.read(s).frame, config, store) for s in scene_ids]


def flow_run(dataset_url: str, scene_ids: list[str], config, out_url: str, runner, in_flight: int, flow=None):
    from flows.dataset import reconstruct_dataset

    flow = (flow or reconstruct_dataset).with_options(task_runner=runner)
    state = flow(dataset_url, out_url, scene_ids=scene_ids, config=config, max_in_flight=in_flight, return_state=True)
    summary = state.result(raise_on_failure=False)
    if summary.failed:
        raise RuntimeError(f"{summary.failed} scene(s) failed: {[o.message for o in summary.outcomes if o.message][:3]}")
    return summary


def threads(n: int):
    from prefect.task_runners import ThreadPoolTaskRunner

    return ThreadPoolTaskRunner(max_workers=n)


def dask(n: int):
    from flows.runners import RunnerSettings, build_task_runner

    return build_task_runner(RunnerSettings(kind="dask", workers=n, processes=True))


# ---------------------------------------------------------------------------- the three measurements


def overhead(args, work: Path, dataset_url: str, scene_ids: list[str], config) -> dict[str, Any]:
    log("(a) warm-up: one scene each way")
    in_process(dataset_url, scene_ids[:1], config, fresh(work, "warm-inproc"))
    flow_run(dataset_url, scene_ids[:1], config, fresh(work, "warm-flow"), threads(1), 1)
    rounds = []
    for repeat in range(args.repeats):
        order = ["in_process", "flow"] if repeat % 2 == 0 else ["flow", "in_process"]
        row: dict[str, Any] = {}
        for mode in order:
            out = fresh(work, f"a-{mode}")
            cpu0, server0 = process_cpu(), server_cpu()
            if mode == "in_process":
                seconds, manifests, before, after = timed(in_process, dataset_url, scene_ids, config, out)
                compute = sum(t.seconds for m in manifests for t in m.timings)
            else:
                seconds, summary, before, after = timed(flow_run, dataset_url, scene_ids, config, out, threads(1), 1)
                compute = sum(c.seconds for c in summary.stages.values())
            cpu, server = process_cpu() - cpu0, server_cpu() - server0
            row[mode] = {
                "seconds": round(seconds, 2),
                "compute_seconds": round(compute, 2),
                "process_cpu_seconds": round(cpu, 2),  # this process, all its threads
                "server_cpu_seconds": round(server, 2),  # the Prefect server beside it, on the same cores
                "load_before": before,
                "load_after": after,
            }
            log(
                f"(a) round {repeat + 1} {mode}: {seconds:.1f} s (stage compute {compute:.1f} s; "
                f"cpu: this process {cpu:.1f} s, server {server:.1f} s)"
            )
        row["ratio"] = round(row["flow"]["seconds"] / row["in_process"]["seconds"], 3)
        # Compute time varies with load; the ratio of (wall - compute) is what orchestration adds.
        row["overhead_seconds_per_scene"] = round(
            ((row["flow"]["seconds"] - row["flow"]["compute_seconds"]) - (row["in_process"]["seconds"] - row["in_process"]["compute_seconds"]))
            / len(scene_ids), 3
        )
        rounds.append(row)
        log(f"(a) round {repeat + 1}: flow / in-process = {row['ratio']:.3f}; +{row['overhead_seconds_per_scene']:.3f} s/scene outside the stages")
    ratios = [r["ratio"] for r in rounds]
    return {
        "scenes": len(scene_ids),
        "rounds": rounds,
        "ratio_median": round(statistics.median(ratios), 3),
        "ratio_min": min(ratios),
        "overhead_seconds_per_scene_median": round(statistics.median(r["overhead_seconds_per_scene"] for r in rounds), 3),
        "bar": "<= 1.15",
        "passed": statistics.median(ratios) <= 1.15,
    }


def reprocess(args, work: Path, dataset_url: str, scene_ids: list[str], config) -> dict[str, Any]:
    from flows.reprocess import reprocess as reprocess_flow

    rounds = []
    for repeat in range(args.repeats):
        out = fresh(work, "b")
        full_s, full, before_full, _ = timed(flow_run, dataset_url, scene_ids, config, out, threads(1), 1)
        changed = pipeline(args.profile, select_version_suffix=f"-bench{repeat}")
        re_s, again, before_re, after_re = timed(
            flow_run, dataset_url, scene_ids, changed, out, threads(1), 1, flow=reprocess_flow
        )
        needed = sum(c.total for c in again.stages.values())
        computed = sum(c.computed for c in again.stages.values())
        full_compute = sum(c.seconds for c in full.stages.values())
        re_compute = sum(c.seconds for c in again.stages.values())
        row = {
            "full_seconds": round(full_s, 2),
            "full_compute_seconds": round(full_compute, 2),
            "full_computed_calls": sum(c.computed for c in full.stages.values()),
            "reprocess_seconds": round(re_s, 2),
            "reprocess_compute_seconds": round(re_compute, 3),
            "reprocess_computed_calls": computed,
            "needed_calls": needed,
            "recomputed_per_stage": {s: c.computed for s, c in again.stages.items() if c.computed},
            "skipped_fraction_calls": round(1 - computed / needed, 4),
            "skipped_fraction_compute_time": round(1 - re_compute / full_compute, 4),
            "skipped_fraction_wall_time": round(1 - re_s / full_s, 4),
            "load_full": before_full,
            "load_reprocess": [before_re, after_re],
        }
        rounds.append(row)
        log(
            f"(b) round {repeat + 1}: full {full_s:.1f} s, reprocess {re_s:.1f} s; recomputed "
            f"{computed}/{needed} calls {row['recomputed_per_stage']}; skipped {100 * row['skipped_fraction_calls']:.1f}% "
            f"of calls, {100 * row['skipped_fraction_compute_time']:.1f}% of stage time, {100 * row['skipped_fraction_wall_time']:.1f}% of wall time"
        )
    worst = min(min(r["skipped_fraction_calls"], r["skipped_fraction_wall_time"]) for r in rounds)
    return {"scenes": len(scene_ids), "rounds": rounds, "bar": ">= 0.90 skipped", "passed": worst >= 0.90}


def scaling(args, work: Path, dataset_url: str, scene_ids: list[str], config) -> dict[str, Any]:
    modes = {
        "threads-1": (lambda: threads(1), 1),
        "threads-2": (lambda: threads(2), 2),
        "dask-1": (lambda: dask(1), 1),
        "dask-2": (lambda: dask(2), 2),
    }
    runs: dict[str, list[dict[str, Any]]] = {m: [] for m in modes}
    for repeat in range(args.repeats):
        order = list(modes) if repeat % 2 == 0 else list(reversed(modes))
        for mode in order:
            make, in_flight = modes[mode]
            out = fresh(work, f"c-{mode}")
            cpu_before = os.times()
            seconds, summary, before, after = timed(flow_run, dataset_url, scene_ids, config, out, make(), in_flight)
            cpu_after = os.times()
            # This process's threads and its reaped children (LocalCluster workers exit with the run).
            cpu = sum(getattr(cpu_after, f) - getattr(cpu_before, f) for f in ("user", "system", "children_user", "children_system"))
            runs[mode].append({
                "cpu_seconds": round(cpu, 1),
                "cores_used": round(cpu / seconds, 2),
                "seconds": round(seconds, 2),  # the flow run, a LocalCluster's start included
                "scenes_seconds": round(summary.seconds, 2),  # submitting the first scene to the last result
                "compute_seconds": round(sum(c.seconds for c in summary.stages.values()), 2),
                "load_before": before,
                "load_after": after,
            })
            log(f"(c) round {repeat + 1} {mode}: {seconds:.1f} s flow, {summary.seconds:.1f} s scenes, {cpu / seconds:.2f} cores used")
    def speedup(one: str, two: str, key: str) -> float:
        return round(statistics.median(r[key] for r in runs[one]) / statistics.median(r[key] for r in runs[two]), 3)

    result = {
        "scenes": len(scene_ids),
        "runs": runs,
        "speedup_threads": speedup("threads-1", "threads-2", "scenes_seconds"),
        "speedup_dask": speedup("dask-1", "dask-2", "scenes_seconds"),
        "speedup_threads_flow_wall": speedup("threads-1", "threads-2", "seconds"),
        "speedup_dask_flow_wall": speedup("dask-1", "dask-2", "seconds"),
        "bar": ">= 1.6 (2 workers vs 1)",
    }
    result["passed"] = max(result["speedup_threads"], result["speedup_dask"]) >= 1.6
    log(f"(c) speed-up 2 vs 1: threads {result['speedup_threads']}x, dask {result['speedup_dask']}x (scene span)")
    return result


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path(tempfile.gettempdir()) / "scenecomplete-bench-orchestration")
    parser.add_argument("--profile", default="classical", choices=["classical", "simple"])
    parser.add_argument("--scenes", type=int, default=10, help="scenes for (a) and (b)")
    parser.add_argument("--scaling-scenes", type=int, default=8, help="scenes for (c)")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--only", default="overhead,reprocess,scaling")
    args = parser.parse_args(argv)
    work = args.out
    work.mkdir(parents=True, exist_ok=True)
    dataset_url = dataset(work / "dataset", max(args.scenes, args.scaling_scenes))
    from scenecomplete.datasets import open_dataset

    all_ids = open_dataset(dataset_url).scene_ids()
    config = pipeline(args.profile)
    results: dict[str, Any] = {
        "command": " ".join([sys.executable, *sys.argv]),
        "profile": args.profile,
        "cpus": os.cpu_count(),
        "load_start": load(),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }

    from prefect.settings import PREFECT_API_URL
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=180):
        os.environ["PREFECT_API_URL"] = PREFECT_API_URL.value()  # for Dask worker processes
        log(f"server at {os.environ['PREFECT_API_URL']}")
        wanted = args.only.split(",")
        if "overhead" in wanted:
            results["overhead"] = overhead(args, work, dataset_url, all_ids[: args.scenes], config)
        if "reprocess" in wanted:
            results["reprocess"] = reprocess(args, work, dataset_url, all_ids[: args.scenes], config)
        if "scaling" in wanted:
            results["scaling"] = scaling(args, work, dataset_url, all_ids[: args.scaling_scenes], config)
    results["load_end"] = load()
    path = work / f"results-{args.profile}-{time.strftime('%Y%m%dT%H%M%S')}.json"
    path.write_text(json.dumps(results, indent=1))
    log(f"results: {path}")
    for name in ("overhead", "reprocess", "scaling"):
        if name in results:
            log(f"{name}: passed={results[name]['passed']} ({results[name]['bar']})")


if __name__ == "__main__":
    main()
