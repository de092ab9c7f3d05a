"""Suite-wide settings: Prefect never touches the user's home, and phones nobody."""

from __future__ import annotations

import os
import tempfile

# Set before any Prefect import reads its settings.
os.environ.setdefault("PREFECT_HOME", tempfile.mkdtemp(prefix="scenecomplete-prefect-"))
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
# SQLite contention in the ephemeral server stalls runs for seconds; tests read results from
# the artifact store, not the UI, so these services are not needed.
os.environ.setdefault("PREFECT_SERVER_SERVICES_TASK_RUN_RECORDER_ENABLED", "false")
os.environ.setdefault("PREFECT_SERVER_SERVICES_EVENT_PERSISTER_ENABLED", "false")
os.environ.setdefault("PREFECT_SERVER_SERVICES_TRIGGERS_ENABLED", "false")
