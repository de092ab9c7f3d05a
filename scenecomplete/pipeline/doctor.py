"""What a pipeline needs on this machine, stage by stage: ``scenecomplete doctor`` and the preflight.

Every stage of the step table (``steps.stage_names()``) gets one :class:`StageDiagnosis`: its
backend's own :meth:`~scenecomplete.stages.registry.BackendConfig.checks` (packages, weights,
device, endpoint). :func:`preflight` runs the same checks once, before a run's first scene, and
fails with every missing thing at once (:class:`PreflightFailed`), so a machine without the
weights or the VLM fails in seconds with the list, not per scene after retries.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass

from scenecomplete.errors import BackendUnavailable
from scenecomplete.pipeline.config import PipelineConfig
from scenecomplete.pipeline.steps import stage_names
from scenecomplete.stages.checks import ASPECTS, NOT_IMPORTABLE, Aspect, Check

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class StageDiagnosis:
    """One stage's backend and what its checks found."""

    stage: str
    backend: str
    checks: tuple[Check, ...]

    @property
    def ok(self) -> bool:
        return all(check.ok for check in self.checks)

    @property
    def missing(self) -> list[Check]:
        return [check for check in self.checks if not check.ok]

    def cell(self, aspect: Aspect) -> str:
        """The table cell of one aspect: ``-`` when the backend needs nothing of it."""
        found = [check for check in self.checks if check.aspect == aspect]
        if not found:
            return "-"
        lines = []
        for c in found:
            name = "" if c.aspect in ("device", "endpoint") else f" {c.what}"
            lines.append(f"{'ok' if c.ok else 'MISSING'}{name}" + (f": {c.detail}" if c.ok and c.detail else ""))
        return "\n".join(lines)


class PreflightFailed(BackendUnavailable):
    """A pipeline cannot run here: the message lists every missing thing and what to do about each."""

    def __init__(self, profile: str, problems: list[str]) -> None:
        self.profile = profile
        self.problems = problems
        super().__init__(f"{self.headline()}\n" + "\n".join(f"- {problem}" for problem in problems))

    def headline(self) -> str:
        doctor = "scenecomplete doctor" + ("" if self.profile in ("classical", "custom") else f" --profile {self.profile}")
        return (
            f"the {self.profile} pipeline cannot run here: {len(self.problems)} thing(s) it needs are missing"
            f" (`{doctor}` shows every check)"
        )


def diagnose(pipeline: PipelineConfig, aspects: Iterable[Aspect] = ASPECTS) -> list[StageDiagnosis]:
    """The checks of every stage's backend, in the step table's order (only the given aspects)."""
    wanted = set(aspects)
    found = []
    for stage in stage_names():
        config = pipeline.stage(stage)
        try:
            checks = tuple(check for check in config.checks() if check.aspect in wanted)
        except Exception as error:  # noqa: BLE001 - a plugin's broken check is reported, not a crash of the doctor
            log.debug("%s.%s: checks() raised", stage, config.name, exc_info=True)
            checks = (Check("package", f"{config.name} checks", False, "error", f"its checks raised {type(error).__name__}: {error}"),)
        found.append(StageDiagnosis(stage, config.name, checks))
    return found


def problems(diagnoses: Iterable[StageDiagnosis]) -> list[str]:
    """One line per missing thing: ``stage.backend: what: what to do``.

    A backend's missing packages that install alike share one line, and a fix already given for
    the backend is not repeated (the weights inside a missing clone are missing for the same reason).
    """
    lines = []
    for d in diagnoses:
        where = f"{d.stage}.{d.backend}"
        given: set[str] = set()
        unimportable: dict[str, list[str]] = {}
        for check in d.missing:
            if check.aspect == "package" and check.detail.startswith(NOT_IMPORTABLE):
                unimportable.setdefault(check.fix, []).append(check.what)
        for check in d.missing:
            fix = check.fix or check.detail
            if check.fix not in unimportable and fix not in given:
                lines.append(f"{where}: {check.what}: {fix}")
                given.add(fix)
        for fix, names in unimportable.items():
            said = any(fix in earlier for earlier in given)  # a clone's own set-up installs them too
            lines.append(f"{where}: {', '.join(names)} {NOT_IMPORTABLE}; " + ("see the line above" if said else f"install: {fix}"))
    return lines


def preflight(pipeline: PipelineConfig, aspects: Iterable[Aspect] = ASPECTS) -> list[StageDiagnosis]:
    """Check the pipeline once before any work; :class:`PreflightFailed` listing everything missing.

    ``aspects`` leaves out what is decided elsewhere: a flow that submits its stages to GPU
    workers checks no ``device`` where it runs. Returns the diagnoses when everything is there.
    """
    diagnoses = diagnose(pipeline, aspects)
    missing = problems(diagnoses)
    if missing:
        raise PreflightFailed(pipeline.profile, missing)
    return diagnoses
