"""What an operator sees in the Prefect UI while a dataset runs, checked in a real browser.

    apt-get install -y chromium                    # the Debian package; no browser download
    pip install playwright==1.65.2                 # the Python driver only (any environment)
    .venv/bin/python scripts/ui_check.py --scenes 5 --shots /tmp/scenecomplete-ui

Starts a real ``prefect server`` with its UI (promotional content off, so no community modal
covers the first screen), generates ``--scenes`` YCB tabletop scenes, runs the dataset flow on
them in a subprocess one scene at a time, and once two scenes are done — the run still
going — opens the run's live artifact in Chromium (driven by Playwright through
``/usr/bin/chromium``), checks that the page shows the progress line and at least one embedded
preview thumbnail that the browser actually decoded, and saves screenshots of the artifact and of
the run's Artifacts tab. Playwright is not a dependency of the project; this script is the only
thing that uses it. Exit 1 when a check fails.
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
import textwrap
import time
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
CHROMIUM = "/usr/bin/chromium"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_healthy(url: str, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(f"{url}/health", timeout=2):
                return
        except OSError:
            time.sleep(1)
    raise SystemExit(f"no Prefect server at {url}")


def _start_run(env: dict[str, str], dataset: Path, out: Path) -> subprocess.Popen:
    code = textwrap.dedent(f"""
        from flows.dataset import reconstruct_dataset
        from flows.params import PipelineChoice
        reconstruct_dataset({str(dataset)!r}, {f"file://{out}"!r}, config=PipelineChoice(profile="classical", seeds=2),
                            max_in_flight=1, return_state=True)
    """)
    return subprocess.Popen([sys.executable, "-c", code], cwd=REPO, env=env, start_new_session=True,
                            stdout=(out.parent / "flow.log").open("wb"), stderr=subprocess.STDOUT)


def _live_artifact(client, done_at_least: int, timeout: float = 900):
    """The running flow run and its ``dataset-live`` artifact, once ``done_at_least`` scenes are done."""
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterKey

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        found = client.read_artifacts(artifact_filter=ArtifactFilter(key=ArtifactFilterKey(any_=["dataset-live"])))
        for artifact in found:
            text = str(artifact.data or "")
            if f"**{done_at_least} of" in text or any(f"**{n} of" in text for n in range(done_at_least, 100)):
                return artifact
        time.sleep(3)
    raise SystemExit(f"no dataset-live artifact with {done_at_least} scenes done after {timeout} s")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=5)
    parser.add_argument("--shots", default="/tmp/scenecomplete-ui", help="folder for the screenshots")
    args = parser.parse_args()
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        raise SystemExit("this check needs playwright: pip install playwright==1.65.2 (no browser download)") from None
    if not Path(CHROMIUM).exists():
        raise SystemExit(f"no {CHROMIUM}: apt-get install -y chromium")

    shots = Path(args.shots)
    shots.mkdir(parents=True, exist_ok=True)
    home = Path(tempfile.mkdtemp(prefix="scenecomplete-ui-check-"))
    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    env = {
        **os.environ, "PREFECT_HOME": str(home), "PREFECT_API_URL": f"{base}/api",
        "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "PREFECT_SERVER_UI_SHOW_PROMOTIONAL_CONTENT": "false",
    }
    os.environ.update({"PREFECT_HOME": str(home), "PREFECT_API_URL": f"{base}/api"})
    server = subprocess.Popen([str(BIN / "prefect"), "server", "start", "--port", str(port)], cwd=home, env=env,
                              stdout=(home / "server.log").open("wb"), stderr=subprocess.STDOUT, start_new_session=True)
    run = None
    result: dict[str, object] = {}
    try:
        _wait_healthy(f"{base}/api")
        from scenecomplete.benchmark.run import ensure_default_set

        dataset = ensure_default_set(home / "dataset", seeds=list(range(1, args.scenes + 1)))
        run = _start_run(env, Path(dataset), home / "results")

        from prefect import get_client

        with get_client(sync_client=True) as client:
            artifact = _live_artifact(client, 2)
            flow_run = client.read_flow_run(artifact.flow_run_id)
            result.update(run_name=flow_run.name, state_when_shot=flow_run.state.type.value)
        with sync_playwright() as playwright:
            browser = playwright.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.goto(f"{base}/artifacts/artifact/{artifact.id}", wait_until="networkidle")
            page.wait_for_selector("img[alt^='test-']", timeout=30_000)
            decoded = page.eval_on_selector_all(
                "img[alt^='test-']", "imgs => imgs.filter(i => i.complete && i.naturalWidth > 0).length"
            )
            text = page.inner_text("body")
            page.screenshot(path=str(shots / "live-artifact.png"), full_page=True)
            page.goto(f"{base}/runs/flow-run/{flow_run.id}", wait_until="networkidle")
            page.get_by_text("Artifacts", exact=True).first.click()
            page.wait_for_timeout(3000)
            tab_text = page.inner_text("body")
            page.screenshot(path=str(shots / "flow-run-artifacts.png"), full_page=True)
            browser.close()
        result.update(
            thumbnails_decoded=decoded, shows_progress=" of " in text and "scenes" in text,
            community_modal="Join the Community" in text, screenshots=str(shots),
            run_page_lists=[key for key in ("dataset-progress", "dataset-live") if key in tab_text],
        )
        print(json.dumps(result))
        ok = decoded >= 1 and result["shows_progress"] and not result["community_modal"]
        ok &= result["run_page_lists"] == ["dataset-progress", "dataset-live"]
        return 0 if ok and result["state_when_shot"] == "RUNNING" else 1
    finally:
        if run is not None and run.poll() is None:
            os.killpg(run.pid, signal.SIGTERM)
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=60)
        print(f"logs: {home}", file=sys.stderr)


if __name__ == "__main__":
    raise SystemExit(main())
