"""Measure issue #13's fault bars on real `scenecomplete run` processes.

Every run is the command line in a fresh process, on small frames of boxes, with the test
suite's simple backends installed as plugins (``tests.support.plugins``), so a scene takes a
fraction of a second and a trial a few seconds. Three checks:

* **kill**: a dataset is run to completion; then its frames change (some scenes lose objects)
  and it is run again with another seed count, killed with SIGKILL at a random time after its
  first scene is committed (before that it only imports); then run once more to completion. After the kill and after the rerun, every committed manifest must
  match its files (hash, size, its own version folder, poses.json naming exactly its meshes).
  Stale object files (a mesh of another run) must not be reachable from any manifest.
* **concurrent**: two processes run the same dataset into the same OUT at once. Both must exit
  0, every manifest must match its files, and no unnamed file may remain in a scene's folder.
* **cache**: after a complete run, one register mesh is flipped, one register ``result.json``
  truncated and one generate mesh deleted; the rerun must exit 0, warn, recompute and commit
  a consistent scene.
* **fresh**: bad frames that are not in the hostile corpus (tests/support/hostile.py), so
  nothing was tuned on them, run as ``scripts/hostile_corpus.py`` runs its cases (classical
  profile, a memory limit, peak RSS): no traceback, hang or memory kill, peak at most 4 GB, and
  a refused frame's line names its file.

    python scripts/fault_check.py [--kills 10] [--races 20] [--scenes 6] [--seed 13] [--only kill]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # tests.support is not an installed package
sys.path.insert(0, str(REPO / "scripts"))  # hostile_corpus's run_case

from scenecomplete.storage import ArtifactStore  # noqa: E402
from tests.flows.conftest import write_upstream_scene  # noqa: E402
from tests.pipeline.simple_backends import box_frame  # noqa: E402
from tests.support.hostile import camera_matrix, tabletop, write_frame, write_png  # noqa: E402
from tests.support.plugins import SIMPLE_YAML, install_test_plugins  # noqa: E402
from tests.support.scenes import assert_consistent, partial_files, stray_files  # noqa: E402

THREE = ((-0.12, 0.03), (0.0, -0.02), (0.12, 0.0))
ONE = ((0.02, 0.0),)


def write_dataset(root: Path, scenes: int, fewer: bool) -> Path:
    """``scenes`` frames of boxes; with ``fewer`` every other scene holds one box instead of three."""
    shutil.rmtree(root, ignore_errors=True)
    for index in range(scenes):
        boxes = ONE if fewer and index % 2 == 0 else THREE
        shifted = tuple((x + 0.005 * index, y) for x, y in boxes)  # no two frames share a cached step
        write_upstream_scene(root, box_frame(f"scene{index:02d}", boxes=shifted))
    return root


class Cli:
    """``scenecomplete run`` in a child process with the simple backends installed."""

    def __init__(self, work: Path) -> None:
        plugins = install_test_plugins(work / "plugins")
        self.config = work / "pipeline.yaml"
        self.config.write_text(SIMPLE_YAML)
        self.env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(plugins), str(REPO)]), "COLUMNS": "200"}

    def start(self, dataset: Path, out: Path, seeds: int, log: Path) -> subprocess.Popen:
        command = [sys.executable, "-m", "scenecomplete.cli", "run", str(dataset), "--out", str(out),
                   "--config", str(self.config), "--seeds", str(seeds)]
        with log.open("ab") as handle:
            return subprocess.Popen(command, stdout=handle, stderr=handle, env=self.env, cwd=str(REPO))

    def run(self, dataset: Path, out: Path, seeds: int, log: Path) -> tuple[int, float]:
        started = time.perf_counter()
        code = self.start(dataset, out, seeds, log).wait()
        return code, time.perf_counter() - started


def check_store(out: Path) -> list[str]:
    """Every problem with the committed scenes under ``out`` (empty: all consistent)."""
    store = ArtifactStore(str(out))
    problems = []
    for scene_id in store.committed_scenes():
        try:
            assert_consistent(store, scene_id)
        except Exception as error:  # noqa: BLE001 - a damaged store is what is measured
            problems.append(f"{scene_id}: {type(error).__name__}: {error}")
    return problems


def manifest_versions(out: Path) -> dict[str, str | None]:
    store = ArtifactStore(str(out))
    return {scene: store.read_manifest(scene).version for scene in store.committed_scenes()}


def probe_run(cli: Cli, dataset: Path, out: Path, work: Path) -> tuple[float, float]:
    """When run B, on a copy of ``out``, prints its first scene, and when it ends (seconds)."""
    probe, log = work / "probe", work / "probe.log"
    shutil.copytree(out, probe)
    started = time.perf_counter()
    child = cli.start(dataset, probe, 3, log)
    first = None
    while child.poll() is None:
        if first is None and ": complete" in log.read_text(errors="replace"):
            first = time.perf_counter() - started
        time.sleep(0.02)
    total = time.perf_counter() - started
    shutil.rmtree(probe)
    return (first if first is not None else 0.0), total


def kill_trials(cli: Cli, work: Path, trials: int, scenes: int, rng: random.Random) -> dict:
    """Run A, change the frames, run B killed at a random time, rerun B; check after each."""
    rows = []
    durations = []
    for trial in range(trials):
        out = work / f"kill{trial}"
        log = work / f"kill{trial}.log"
        code, _ = cli.run(write_dataset(work / "frames", scenes, fewer=False), out, 2, log)
        assert code == 0, f"trial {trial}: first run exited {code}; see {log}"
        first = manifest_versions(out)
        dataset = write_dataset(work / "frames", scenes, fewer=True)
        if not durations:
            durations.extend(probe_run(cli, dataset, out, work))
        # Before its first scene the process only imports and reads; the kill lands at a random
        # time after its first scene's line, within the time the rest of the run takes.
        at = rng.uniform(0.0, durations[1] - durations[0])
        log_b = work / f"kill{trial}-b.log"
        child = cli.start(dataset, out, 3, log_b)
        while child.poll() is None and ": complete" not in log_b.read_text(errors="replace"):
            time.sleep(0.005)
        time.sleep(at)
        child.send_signal(signal.SIGKILL)
        killed_code = child.wait()
        after_kill = manifest_versions(out)
        replaced = sum(after_kill.get(s) != v for s, v in first.items())
        problems_after_kill = check_store(out)
        leftovers = len(partial_files(str(out)))
        code, _ = cli.run(dataset, out, 3, log)
        problems_after_rerun = check_store(out)
        store = ArtifactStore(str(out))
        complete = sum(store.read_manifest(s).status.value == "complete" for s in store.committed_scenes())
        # Files under a scene's folder that its manifest does not name: orphan versions of the
        # killed commit (younger than an hour, so kept) - unreachable, reported for the record.
        unnamed = sum(len(stray_files(store, s)) for s in store.committed_scenes())
        rows.append({
            "trial": trial, "kill_at_s": round(at, 2), "killed_rc": killed_code,
            "scenes_recommitted_before_kill": replaced, "problems_after_kill": problems_after_kill,
            "partials_after_kill": leftovers, "rerun_rc": code, "problems_after_rerun": problems_after_rerun,
            "complete_after_rerun": complete, "unnamed_files_after_rerun": unnamed,
            "partials_after_rerun": [os.path.relpath(p, out) for p in partial_files(str(out))],
        })
        print(json.dumps(rows[-1]), flush=True)
        shutil.rmtree(out)
    ok = sum(not r["problems_after_kill"] and not r["problems_after_rerun"] and r["rerun_rc"] == 0
             and r["complete_after_rerun"] == scenes for r in rows)
    return {"trials": trials, "consistent": ok, "first_scene_s": round(durations[0], 2),
            "run_b_seconds": round(durations[1], 2), "rows": rows}


def race_trials(cli: Cli, work: Path, trials: int, scenes: int) -> dict:
    """Two identical runs into one OUT at once."""
    dataset = write_dataset(work / "frames-race", scenes, fewer=False)
    rows = []
    for trial in range(trials):
        out = work / f"race{trial}"
        log = work / f"race{trial}.log"
        children = [cli.start(dataset, out, 2, log) for _ in range(2)]
        codes = [child.wait() for child in children]
        store = ArtifactStore(str(out))
        problems = check_store(out)
        unnamed = sum(len(stray_files(store, s)) for s in store.committed_scenes())
        # Each process's run record: the scenes it committed itself (both wrote every such scene).
        records = [json.loads(path.read_text()) for path in sorted((out / "runs").glob("run-*.json"))]
        committed = [{s["scene_id"] for s in record["scenes"] if s["status"] == "complete"} for record in records]
        both = len(set.intersection(*committed)) if len(committed) == 2 else 0
        rows.append({"trial": trial, "rcs": codes, "scenes": len(store.committed_scenes()), "problems": problems,
                     "committed_by_both": both, "unnamed_files": unnamed, "partials": len(partial_files(str(out)))})
        print(json.dumps(rows[-1]), flush=True)
        shutil.rmtree(out)
    ok = sum(r["rcs"] == [0, 0] and not r["problems"] and r["scenes"] == scenes and r["unnamed_files"] == 0
             and r["partials"] == 0 for r in rows)
    return {"trials": trials, "consistent": ok, "rows": rows}


def cache_check(cli: Cli, work: Path, scenes: int) -> dict:
    """Damage three cache entries of a finished run by hand; the rerun must recompute them."""
    dataset = write_dataset(work / "frames-cache", scenes, fewer=False)
    out, log = work / "cache", work / "cache.log"
    code, _ = cli.run(dataset, out, 2, log)
    assert code == 0, f"first run exited {code}; see {log}"
    store = ArtifactStore(str(out))
    manifest = store.read_manifest("scene00")
    chosen = manifest.objects[0].hypotheses[0].mesh.key  # the register mesh scene00 committed
    data = bytearray((out / chosen).read_bytes())
    data[-5] ^= 0xFF
    (out / chosen).write_bytes(bytes(data))
    results = sorted(k for k in store.list("artifacts/register") if k.endswith("/result.json"))
    truncated = next(k for k in results if not chosen.startswith(k.rsplit("/", 1)[0]))
    (out / truncated).write_bytes((out / truncated).read_bytes()[:40])
    deleted = next(k for k in store.list("artifacts/generate") if k.endswith(".ply"))
    (out / deleted).unlink()
    log.write_text("")
    code, _ = cli.run(dataset, out, 2, log)
    text = log.read_text()
    # The console shows one line per scene; warnings go to the run's log under OUT/runs/.
    [run_log] = sorted((out / "runs").glob("*.log"))[-1:]
    warnings = [line for line in run_log.read_text().splitlines() if "WARNING" in line and "recomputing" in line]
    return {"rerun_rc": code, "problems": check_store(out), "warnings": len(warnings),
            "traceback": "Traceback" in text, "damaged": [chosen, truncated, deleted],
            "restored_mesh": (out / chosen).read_bytes() != bytes(data), "restored_generate": (out / deleted).exists()}


def _text_bomb(path: Path) -> None:
    """The control frame's PNG with a zTXt chunk that inflates to 1 GiB (1 MB on disk)."""
    import struct
    import zlib

    data = path.read_bytes()
    compressor = zlib.compressobj(9)
    block = b"\x00" * (1 << 24)
    body = b"".join(compressor.compress(block) for _ in range(64)) + compressor.flush()
    payload = b"Comment\x00\x00" + body
    chunk = struct.pack(">I", len(payload)) + b"zTXt" + payload
    chunk += struct.pack(">I", zlib.crc32(b"zTXt" + payload) & 0xFFFFFFFF)
    path.write_bytes(data[:33] + chunk + data[33:])  # after the 8-byte signature and 25-byte IHDR


def _fresh_cases() -> dict[str, Callable[[Path], None]]:
    rgb, depth = tabletop()

    def replace(name: str, make: Callable[[Path], object]) -> Callable[[Path], None]:
        def apply(folder: Path) -> None:
            (folder / name).unlink()
            make(folder / name)
        return apply

    one_valid = np.zeros_like(depth)
    one_valid[60, 80] = 900
    return {
        "depth_symlink_to_dev_zero": replace("depth.png", lambda p: p.symlink_to("/dev/zero")),
        "cam_K_sparse_1GiB": lambda f: os.truncate(f / "cam_K.txt", 1 << 30),
        "cam_K_4x4": replace("cam_K.txt", lambda p: np.savetxt(p, np.eye(4) * 150)),
        "cam_K_nan": replace("cam_K.txt", lambda p: np.savetxt(p, camera_matrix(fx=float("nan")))),
        "cam_K_non_utf8": replace("cam_K.txt", lambda p: p.write_bytes(b"\xff\xfe1 0 0\n\x80\x81")),
        "cam_K_empty": replace("cam_K.txt", lambda p: p.write_bytes(b"")),
        "rgb_grey": replace("rgb.png", lambda p: write_png(p, rgb[:, :, 0])),
        "rgb_rgba": replace("rgb.png", lambda p: write_png(p, np.dstack([rgb, np.full(rgb.shape[:2], 255, np.uint8)]))),
        "rgb_jpeg_named_png": replace("rgb.png", lambda p: p.write_bytes(cv2.imencode(".jpg", rgb[:, :, ::-1])[1].tobytes())),
        "rgb_ztxt_bomb": lambda f: _text_bomb(f / "rgb.png"),
        "depth_8_bit": replace("depth.png", lambda p: write_png(p, (depth // 4).astype(np.uint8))),
        "depth_one_valid_pixel": replace("depth.png", lambda p: write_png(p, one_valid)),
    }


def fresh_frames(work: Path) -> dict:
    """Bad frames of kinds the corpus does not hold, each run as a hostile-corpus case."""
    from hostile_corpus import run_case

    rows = {}
    for name, damage in _fresh_cases().items():
        folder = write_frame(work / "fresh" / name)
        damage(folder)
        result = run_case(folder, work / "fresh" / f"out-{name}", 120.0, 8.0, [])
        said = [line for line in result["lines"] if " failed in " in line or line.startswith("error:")]
        last = said[0] if said else (result["lines"][-1] if result["lines"] else "")
        names_file = any(f"{name}/{file}" in last for file in ("rgb.png", "depth.png", "cam_K.txt"))
        ok = not (result["traceback"] or result["hung"] or result["memory_killed"]) and result["peak_gb"] <= 4.0 and (
            result["rc"] == 0 or names_file)
        rows[name] = {**{k: result[k] for k in ("rc", "traceback", "hung", "memory_killed")},
                      "wall_s": round(result["wall_s"], 1), "peak_gb": round(result["peak_gb"], 2), "ok": ok,
                      "line": last}
        print(f"{name:<28} {json.dumps(rows[name], ensure_ascii=False)}", flush=True)
    return {"cases": len(rows), "ok": sum(r["ok"] for r in rows.values()), "rows": rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--kills", type=int, default=10)
    parser.add_argument("--races", type=int, default=20)
    parser.add_argument("--scenes", type=int, default=30)
    parser.add_argument("--seed", type=int, default=13)
    parser.add_argument("--only", choices=["kill", "race", "cache", "fresh"], action="append")
    parser.add_argument("--keep", type=Path, help="Work here and keep it (default: a temporary folder).")
    args = parser.parse_args()
    work = args.keep or Path(tempfile.mkdtemp(prefix="fault-check-"))
    work.mkdir(parents=True, exist_ok=True)
    cli = Cli(work)
    only = set(args.only or ["kill", "race", "cache", "fresh"])
    summary = {}
    started = time.perf_counter()
    if "cache" in only:
        summary["cache"] = cache_check(cli, work, args.scenes)
        print("cache:", json.dumps(summary["cache"]), flush=True)
    if "fresh" in only:
        summary["fresh"] = fresh_frames(work)
    if "kill" in only:
        summary["kill"] = kill_trials(cli, work, args.kills, args.scenes, random.Random(args.seed))
    if "race" in only:
        summary["race"] = race_trials(cli, work, args.races, args.scenes)
    print()
    for name, result in summary.items():
        if "trials" in result:
            print(f"{name}: {result['consistent']} of {result['trials']} consistent")
    if "fresh" in summary:
        print(f"fresh bad frames: {summary['fresh']['ok']} of {summary['fresh']['cases']} meet the bar")
    if "cache" in summary:
        c = summary["cache"]
        print(f"cache: rerun exit {c['rerun_rc']}, {len(c['problems'])} problems, {c['warnings']} warning(s), "
              f"traceback {c['traceback']}, mesh restored {c['restored_mesh']}, generate restored {c['restored_generate']}")
    print(f"{time.perf_counter() - started:.0f} s; work in {work}")
    (work / "summary.json").write_text(json.dumps(summary, indent=1))
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
