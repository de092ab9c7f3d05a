"""The dataset flow at scale: many cheap scenes on the loopback S3 server (slow; run by hand).

    .venv/bin/python scripts/scale_check.py --scenes 10000 [--overhead-scenes 300]

A cheap scene is a 64x48 frame of a bare, tilted table: the classical profile finds the table,
nothing on it, and commits an EMPTY scene. Every scene is the same frame (``--distinct`` adds
per-scene pixel noise), so after the first its steps are read back from the store by their
content keys: what a scene costs is its store I/O (read the frame, ingest, check the stored
steps, write the scene files and the manifest) and the orchestration, which is what this
measures; distinct frames add ~0.1 s of segmentation each. Input and output are both on
a loopback S3 server (``tests/support/s3server.py``: rclone, else moto), the Prefect server is
the SQLite one of ``prefect_test_harness`` (a subprocess; default services on). Measured:

1. **overhead** — the first ``--overhead-scenes`` scenes through the dataset flow, and the same
   scenes through the library's in-process loop, each with 4 threads, into fresh prefixes:
   ``(flow wall - in-process wall) / scenes`` is what Prefect adds per scene (bar: 0.2 s);
2. **full** — all ``--scenes`` through the flow (wall, scenes per second);
3. **no-op rerun** — the same again: every scene up to date (bar: 10 minutes for 10,000);
4. the flow process's peak memory over all of it (``ru_maxrss``; bar: 1 GB).

Prints one JSON line and writes it to ``--json``. The machine's load average is recorded beside
each phase: on a shared machine, the times move with it.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.support.s3server import S3Server  # noqa: E402  (the test suite's loopback server)

WIDTH, HEIGHT = 64, 48


def cheap_scene(index: int, distinct: bool = False) -> dict[str, bytes]:
    """The three files of one upstream-layout scene: a bare table seen from above at a slant."""
    v = np.arange(HEIGHT, dtype=np.float32)[:, None]
    depth_mm = np.round(np.broadcast_to(600.0 + 4.0 * v, (HEIGHT, WIDTH))).astype(np.uint16)
    rgb = np.full((HEIGHT, WIDTH, 3), 180, np.uint8)
    if distinct:
        rgb += np.random.default_rng(index).integers(0, 8, (HEIGHT, WIDTH, 3), dtype=np.uint8)
    k = np.array([[60.0, 0, WIDTH / 2 - 0.5], [0, 60.0, HEIGHT / 2 - 0.5], [0, 0, 1]])
    return {
        "rgb.png": cv2.imencode(".png", rgb)[1].tobytes(),
        "depth.png": cv2.imencode(".png", depth_mm)[1].tobytes(),
        "cam_K.txt": "\n".join(" ".join(f"{x:.6f}" for x in row) for row in k).encode() + b"\n",
    }


def upload(server: S3Server, bucket: str, prefix: str, scenes: int, distinct: bool) -> str:
    client = server.client()

    def put(index: int) -> None:
        for name, data in cheap_scene(index, distinct).items():
            client.put_object(Bucket=bucket, Key=f"{prefix}/scene{index:05d}/{name}", Body=data)

    with ThreadPoolExecutor(max_workers=16) as pool:
        list(pool.map(put, range(scenes)))
    return f"s3://{bucket}/{prefix}"


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def in_process(dataset: str, out: str, scene_ids: list[str], config) -> float:
    """The library's loop (``scenecomplete run``'s), 4 scenes at a time; wall seconds."""
    from scenecomplete.datasets import open_dataset
    from scenecomplete.pipeline.runner import reconstruct_frame
    from scenecomplete.storage import ArtifactStore

    store = ArtifactStore(out)
    reader = open_dataset(dataset)
    started = time.perf_counter()
    with ThreadPoolExecutor(max_workers=4) as pool:
        list(pool.map(lambda s: reconstruct_frame(reader.read(s).frame, config, store), scene_ids))
    return time.perf_counter() - started


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=10_000)
    parser.add_argument("--overhead-scenes", type=int, default=300)
    parser.add_argument("--json", default="/tmp/scenecomplete-scale-check.json")
    parser.add_argument("--distinct", action="store_true", help="a different frame per scene (each computes)")
    args = parser.parse_args()
    result: dict[str, object] = {"scenes": args.scenes, "cpus": os.cpu_count(), "distinct": args.distinct}

    with S3Server() as server:
        # Output ends in the JSON; each phase's line is printed as it ends (a long run can be followed).
        for name, value in {**server.env(), "AWS_MAX_ATTEMPTS": "3", "AWS_RESPONSE_CHECKSUM_VALIDATION": "when_required"}.items():
            os.environ[name] = value
        bucket = server.create_bucket()
        began = time.perf_counter()
        dataset = upload(server, bucket, "cheap", args.scenes, args.distinct)
        result["upload_s"] = round(time.perf_counter() - began, 1)

        from prefect.testing.utilities import prefect_test_harness

        from flows.dataset import reconstruct_dataset
        from scenecomplete.pipeline.config import load_pipeline_config

        config = load_pipeline_config("classical", seeds=1)
        with prefect_test_harness(server_startup_timeout=120):
            # Warm: the first flow of a process imports and connects; that is not per-scene cost.
            reconstruct_dataset(dataset, f"s3://{bucket}/warm", scene_ids=["scene00000"], config=config)
            ids = [f"scene{i:05d}" for i in range(min(args.overhead_scenes, args.scenes))]
            flow_wall = _timed(lambda: reconstruct_dataset(
                dataset, f"s3://{bucket}/overhead-flow", scene_ids=ids, config=config, max_in_flight=8, return_state=True
            ))
            local_wall = in_process(dataset, f"s3://{bucket}/overhead-local", ids, config)
            result.update(
                overhead_scenes=len(ids), overhead_flow_s=round(flow_wall, 1), overhead_in_process_s=round(local_wall, 1),
                overhead_per_scene_s=round((flow_wall - local_wall) / len(ids), 3), overhead_load=os.getloadavg()[0],
            )
            print(json.dumps(result), flush=True)
            out = f"s3://{bucket}/full"
            summary = None

            def full():
                nonlocal summary
                # A failed scene makes the run Failed; its summary is still the state's data.
                summary = reconstruct_dataset(dataset, out, config=config, max_in_flight=16, return_state=True).result(
                    raise_on_failure=False
                )

            result["full_s"] = round(_timed(full), 1)
            result.update(full_load=os.getloadavg()[0], full_message=summary.message(), peak_mb_after_full=round(peak_mb()),
                          full_compute_s=round(summary.compute_seconds, 1))
            print(json.dumps(result), flush=True)
            summary = None

            def again():
                nonlocal summary
                summary = reconstruct_dataset(dataset, out, config=config, max_in_flight=16, return_state=True).result(
                    raise_on_failure=False
                )

            result["noop_rerun_s"] = round(_timed(again), 1)
            result.update(noop_load=os.getloadavg()[0], noop_message=summary.message(), peak_mb=round(peak_mb()))
    Path(args.json).write_text(json.dumps(result, indent=1))
    print(json.dumps(result))
    ok = result["peak_mb"] <= 1024 and float(result["overhead_per_scene_s"]) <= 0.2
    ok &= args.scenes < 10_000 or float(result["noop_rerun_s"]) <= 600
    return 0 if ok else 1


def _timed(call) -> float:
    started = time.perf_counter()
    call()
    return time.perf_counter() - started


if __name__ == "__main__":
    raise SystemExit(main())
