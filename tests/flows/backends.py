"""Test backends for the flow tests: the simple ones, plus calls counted in files.

Each call appends one line to a log file named in the config, so a test (or a test process
that was killed) can count what was computed across processes and reruns. A config's fields
enter its artifact keys, so each test's backends are its own.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar

from scenecomplete.errors import InputError, TransientError
from scenecomplete.pipeline.config import PipelineConfig
from scenecomplete.stages.registry import BackendConfig
from tests.pipeline.simple_backends import SIMPLE, BoxGenerate, SmallestSelect

# Hooks a test sets in this process (the outage test stops its S3 server from the first call).
HOOKS: dict[str, Callable[[], None]] = {}


def log_call(path: str, **fields: Any) -> int:
    """Append one JSON line to ``path``; return how many lines it had before (0 on the first call)."""
    log = Path(path)
    with _lock:
        before = len(log.read_text().splitlines()) if log.exists() else 0
        with log.open("a") as handle:
            handle.write(json.dumps(fields) + "\n")
    return before


def read_calls(path: str | Path) -> list[dict[str, Any]]:
    log = Path(path)
    return [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []


_lock = threading.Lock()


class _Counting(BoxGenerate):
    """BoxGenerate that logs each call and may fail, sleep, or run a hook first."""

    def __init__(self, config: CountingGenerateConfig) -> None:
        self.config = config

    def generate(self, request, seed):
        config = self.config
        before = log_call(config.log, scene=request.context.frame.scene_id, object=request.object_index, seed=seed)
        if before == 0 and config.first_call in HOOKS:
            HOOKS[config.first_call]()
        if config.fail == "input":
            raise InputError("generate", "this test backend refuses every input")
        if config.fail == "transient_once" and before == 0:
            raise TransientError("a transient failure on the first call only")
        if config.sleep:
            time.sleep(config.sleep)
        return super().generate(request, seed)


class CountingGenerateConfig(BackendConfig):
    """generate: a box around the partial cloud, every call logged."""

    stage: ClassVar[str] = "generate"
    name: ClassVar[str] = "counting"
    version: ClassVar[str] = "1"

    log: str
    fail: str = "never"  # "never", "input" (every call), "transient_once" (the first call)
    sleep: float = 0.0
    first_call: str = ""  # name of a HOOKS entry run at the first call

    def key_params(self):
        """Only what changes the output: how a call fails, waits or is watched does not."""
        return self.model_dump(mode="json", exclude={"fail", "sleep", "first_call"})

    def build(self):
        return _Counting(self)


class GpuGenerateConfig(CountingGenerateConfig):
    """The counting generator, declared a GPU model: its calls record their task run's tags and
    how many GPU calls were running at once in this process."""

    name: ClassVar[str] = "counting_gpu"

    def uses_gpu(self) -> bool:
        return True

    def build(self):
        return _Gpu(self)


class _Gpu(_Counting):
    active = 0
    peak = 0
    guard = threading.Lock()

    def generate(self, request, seed):
        from prefect.context import TaskRunContext

        context = TaskRunContext.get()
        with _Gpu.guard:
            _Gpu.active += 1
            _Gpu.peak = max(_Gpu.peak, _Gpu.active)
        try:
            log_call(
                self.config.log + ".tags",
                task=context.task_run.name if context else None,
                tags=sorted(context.task_run.tags) if context else None,
            )
            return super().generate(request, seed)
        finally:
            with _Gpu.guard:
                _Gpu.active -= 1


class _CountingSelect(SmallestSelect):
    def __init__(self, config: CountingSelectConfig) -> None:
        self.config = config

    def select(self, context, candidates):
        log_call(self.config.log, scene=context.frame.scene_id)
        return super().select(context, candidates)


class CountingSelectConfig(BackendConfig):
    """select: the smallest box, every call logged; ``revision`` stands in for a new version."""

    stage: ClassVar[str] = "select"
    name: ClassVar[str] = "counting"
    version: ClassVar[str] = "1"

    log: str

    def build(self):
        return _CountingSelect(self)


class CountingSelectV2Config(CountingSelectConfig):
    version: ClassVar[str] = "2"


def config(seeds: int = 2, **stages: BackendConfig) -> PipelineConfig:
    """The simple pipeline with some stages replaced by the given backend configs."""
    chosen = {stage: stages.get(stage) or make() for stage, make in SIMPLE.items()}
    return PipelineConfig(profile="custom", seeds=seeds, stages=chosen)


def counting_config(log_dir: str | Path, seeds: int = 2, select_version: int = 1, **generate: Any) -> PipelineConfig:
    """The simple pipeline with generate and select counted under ``log_dir``."""
    log_dir = Path(log_dir)
    select = CountingSelectV2Config if select_version == 2 else CountingSelectConfig
    return config(
        seeds,
        generate=CountingGenerateConfig(log=str(log_dir / "generate.log"), **generate),
        select=select(log=str(log_dir / "select.log")),
    )
