"""Run ``scenecomplete run`` on every hostile frame of tests/support/hostile.py and tabulate.

For each case: the exit code, whether stderr holds a traceback, the number of stderr lines, wall
time, and the peak resident memory of the child (``os.wait4`` gives each child's own rusage, so
one case's peak never carries into the next). A case that runs past ``--timeout`` is killed and
counted as a hang. The child runs under an address-space limit (``--memory-limit-gb``), so a
runaway allocation fails inside it instead of taking the host down; that run is counted as
killed for memory.

The bar (issue #13): no traceback, no hang, no kill for memory, peak memory at most 4 GB, and
every failure one line on stderr that names the file. ``good`` is the control: it must succeed;
with ``--large`` so must ``good_at_pixel_cap``, the largest frame the default limits accept.

    python scripts/hostile_corpus.py [--timeout 120] [--case NAME ...] [--keep DIR] [--large]
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # tests.support is not an installed package

from scenecomplete.datasets.limits import DEFAULT_LIMITS  # noqa: E402
from tests.support.hostile import CASES, build_case, write_frame, write_large_frame  # noqa: E402

PEAK_BAR_GB = 4.0
# Implausible frames run again with their check overridden: what stops them then is the voxel
# cap, which names the object. name -> (case, --set settings, what the one failure line says).
OVERRIDDEN = {
    "fx_0.001+accept_camera": ("fx_0.001", ["ingest.limits.accept_camera=true"], "generate.max_voxels"),
    "depth_all_65535+accept_units": (
        "depth_all_65535", ["ingest.limits.accept_depth_units=true"], "generate.max_voxels"),
}
PROGRESS = re.compile(r"━|\d+%\s+(-:--:--|\d+:\d\d:\d\d)")


def run_case(folder: Path, out: Path, timeout_s: float, memory_limit_gb: float, settings: list[str]) -> dict:
    """One CLI run in a fresh process: exit code, stderr, wall time, the child's peak RSS."""
    limit = int(memory_limit_gb * 2**30)

    def limit_memory() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))

    command = [sys.executable, "-m", "scenecomplete.cli", "run", str(folder), "--out", str(out)]
    command += [argument for setting in settings for argument in ("--set", setting)]
    started = time.perf_counter()
    with tempfile.TemporaryFile() as stderr:
        child = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=stderr, preexec_fn=limit_memory,
                                 env={**os.environ, "COLUMNS": "200"}, cwd=str(out.parent))
        hung = False
        while True:
            pid, status, usage = os.wait4(child.pid, os.WNOHANG)
            if pid:
                break
            if time.perf_counter() - started > timeout_s:
                hung = True
                child.send_signal(signal.SIGKILL)
                _, status, usage = os.wait4(child.pid, 0)
                break
            time.sleep(0.05)
        wall = time.perf_counter() - started
        child.returncode = os.waitstatus_to_exitcode(status)
        stderr.seek(0)
        text = stderr.read().decode("utf-8", errors="replace")
    # Progress bars redraw with carriage returns; the lines that stay are the ones a user reads.
    lines = [line for line in text.replace("\r", "\n").splitlines() if line.strip() and not PROGRESS.search(line)]
    return {
        "rc": child.returncode,
        "hung": hung,
        "traceback": "Traceback" in text,
        "memory_killed": (child.returncode in (-signal.SIGKILL, 137) and not hung) or "MemoryError" in text,
        "wall_s": wall,
        "peak_gb": usage.ru_maxrss / 2**20,  # ru_maxrss is in KiB on Linux
        "lines": lines,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timeout", type=float, default=120.0, help="Seconds per case before it counts as a hang.")
    parser.add_argument("--memory-limit-gb", type=float, default=8.0, help="Address-space limit of each child.")
    parser.add_argument("--case", action="append", help="Only these cases (repeatable); default: all.")
    parser.add_argument("--keep", type=Path, help="Build the corpus here and keep it (default: a temporary folder).")
    parser.add_argument("--large", action="store_true",
                        help="Also run a valid frame at the pixel cap (4096x4096; about a minute on 2 cores).")
    args = parser.parse_args()
    names = ["good", *CASES, *OVERRIDDEN] if not args.case else args.case
    if args.large:
        names.append("good_at_pixel_cap")
    root = args.keep or Path(tempfile.mkdtemp(prefix="hostile-corpus-"))
    failures = []
    print(f"{'case':<28} {'rc':>4} {'tb':>3} {'hang':>4} {'oom':>3} {'wall s':>7} {'peak GB':>8}  stderr")
    try:
        for name in names:
            if name == "good":
                folder = write_frame(root / name)
            elif name == "good_at_pixel_cap":
                side = int(DEFAULT_LIMITS.max_pixels**0.5)
                folder = write_large_frame(root / name, side, DEFAULT_LIMITS.max_pixels // side)
            elif name in OVERRIDDEN:
                folder = build_case(root / "overridden", OVERRIDDEN[name][0])
            else:
                folder = build_case(root, name)
            settings = OVERRIDDEN[name][1] if name in OVERRIDDEN else []
            result = run_case(folder, root / f"out-{name}", args.timeout, args.memory_limit_gb, settings)
            control = name.startswith("good")
            if name in OVERRIDDEN:
                named = OVERRIDDEN[name][2]
            else:
                named = None if control else str(folder / CASES[name][1])
            naming = [line for line in result["lines"] if named and named in line]
            message = (naming or result["lines"] or [""])[0].replace(f"{root}/", "")
            print(f"{name:<28} {result['rc']:>4} {'yes' if result['traceback'] else 'no':>3} "
                  f"{'yes' if result['hung'] else 'no':>4} {'yes' if result['memory_killed'] else 'no':>3} "
                  f"{result['wall_s']:>7.1f} {result['peak_gb']:>8.2f}  {message[:160]}", flush=True)
            # A failure must be one line that names the file; the run's summary line may follow.
            ok = (result["rc"] == 0) if control else (result["rc"] != 0 and len(naming) == 1)
            if (not ok or result["traceback"] or result["hung"] or result["memory_killed"]
                    or result["peak_gb"] > PEAK_BAR_GB):
                failures.append(name)
    finally:
        if args.keep is None:
            shutil.rmtree(root, ignore_errors=True)
    print(f"\n{len(names) - len(failures)} of {len(names)} cases meet the bar"
          + (f"; not met: {', '.join(failures)}" if failures else ""))
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
