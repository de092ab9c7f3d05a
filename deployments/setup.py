"""What a Prefect server needs before the deployments run: crash detection, and the default dataset.

    python -m deployments.setup          # prefect.yaml's build step runs it on `prefect deploy`

* **Crash detection.** A worker that dies (SIGKILL, a lost machine, an evicted container) cannot
  report its flow run's end, and the run would stay Running forever. Flow runs send a heartbeat
  event every ``PREFECT_FLOWS_HEARTBEAT_FREQUENCY`` seconds (30, the minimum; the deployments
  set it); the automation made here is Prefect's own recipe for zombie runs
  (docs.prefect.io/v3/advanced/detect-zombie-flows): a flow run whose last heartbeat is older
  than ``CRASH_AFTER`` with no end state is marked Crashed. A rerun of the same dataset and
  output then resumes it and names it (``flows.runs``).
* **The default dataset.** The deployments' default ``dataset_url`` is ``demo-output/input``
  in the checkout: one generated YCB tabletop scene (``scenecomplete demo`` writes the same),
  so a bare ``prefect deployment run reconstruct-dataset/on-demand`` runs as written.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from datetime import timedelta
from pathlib import Path

AUTOMATION_NAME = "scenecomplete: crash flow runs whose heartbeats stopped"
HEARTBEAT_SECONDS = 30
CRASH_AFTER = timedelta(seconds=90)
"""Three missed heartbeats: a loaded machine may delay one, not three."""
DEMO_DATASET = Path("demo-output/input")


def crash_automation(within: timedelta = CRASH_AFTER):
    """The automation (not yet saved): no heartbeat or end state ``within`` after a heartbeat → Crashed."""
    from prefect.automations import Automation
    from prefect.client.schemas.objects import StateType
    from prefect.events.actions import ChangeFlowRunState
    from prefect.events.schemas.automations import EventTrigger, Posture
    from prefect.events.schemas.events import ResourceSpecification

    ends = {f"prefect.flow-run.{state}" for state in ("Completed", "Failed", "Cancelled", "Crashed")}
    return Automation(
        name=AUTOMATION_NAME,
        description="Marks a flow run Crashed when its heartbeats stop (a killed worker); see deployments/setup.py.",
        trigger=EventTrigger(
            after={"prefect.flow-run.heartbeat"},
            expect={"prefect.flow-run.heartbeat", *ends},
            match=ResourceSpecification({"prefect.resource.id": ["prefect.flow-run.*"]}),
            for_each={"prefect.resource.id"},
            posture=Posture.Proactive,
            threshold=1,
            within=within,
        ),
        actions=[
            ChangeFlowRunState(
                state=StateType.CRASHED,
                message=f"no heartbeat for {int(within.total_seconds())} s: its worker or machine is gone",
            )
        ],
    )


def ensure_crash_automation(within: timedelta = CRASH_AFTER) -> str:
    """Create the automation, or replace one of the same name (so a new rule takes effect); its id."""
    from prefect.automations import Automation

    try:
        existing = Automation.read(name=AUTOMATION_NAME)
    except ValueError:  # none of that name
        existing = None
    if existing is not None:
        assert isinstance(existing, Automation)  # Prefect gives a coroutine only in async code; this is sync
        existing.delete()
    return str(crash_automation(within).create().id)


def ensure_demo_dataset(root: Path = DEMO_DATASET) -> Path:
    """The deployments' default dataset: one generated scene, written once."""
    from scenecomplete.benchmark.run import ensure_default_set

    return Path(ensure_default_set(root, seeds=[3]))


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--no-demo-dataset", action="store_true", help="do not write demo-output/input")
    args = parser.parse_args(argv)
    automation = ensure_crash_automation()
    print(f"automation {AUTOMATION_NAME!r}: {automation}")
    if not args.no_demo_dataset:
        print(f"default dataset: {ensure_demo_dataset()}")


if __name__ == "__main__":
    main()
