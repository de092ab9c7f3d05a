"""Test backends installed as real plugins, so the command line can be pointed at them by name.

:func:`install_test_plugins` writes a ``.dist-info`` folder whose entry points name the simple
backends (``tests.pipeline.simple_backends``) and :class:`RaisingGenerateConfig` under the
``scenecomplete.backends`` group, and puts it on ``sys.path``: the registry finds them the way
it finds any installed plugin, and a ``--config`` YAML file chooses them (:data:`SIMPLE_YAML`).
"""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar

from scenecomplete.stages.registry import BackendConfig
from tests.pipeline.simple_backends import SIMPLE, BoxGenerate

SimpleEnumerate = SIMPLE["enumerate"]
SimpleSegment = SIMPLE["segment"]
SimpleInpaint = SIMPLE["inpaint"]
SimpleGenerate = SIMPLE["generate"]
SimpleScale = SIMPLE["scale"]
SimpleRegister = SIMPLE["register"]
SimpleSelect = SIMPLE["select"]
SimpleSimulate = SIMPLE["simulate"]


def _divide_by_zero() -> float:
    return 1 / 0


def _interrupt() -> None:
    raise KeyboardInterrupt  # what Ctrl-C raises in the thread that waits on the step


RAISES = {"zero_division": _divide_by_zero, "keyboard_interrupt": _interrupt}


class RaisingGenerateConfig(BackendConfig):
    """generate: the simple box, except in the named scenes, where it raises ``raises``."""

    stage: ClassVar[str] = "generate"
    name: ClassVar[str] = "raising"
    version: ClassVar[str] = "1"

    raises: str = "zero_division"
    scenes: list[str] = []
    seed: int = 0  # only this seed raises, so the record's seed is not always 0

    def build(self):
        return _Raising(self)


class _Raising(BoxGenerate):
    def __init__(self, config: RaisingGenerateConfig) -> None:
        self.config = config

    def generate(self, request, seed):
        if request.context.frame.scene_id in self.config.scenes and seed == self.config.seed:
            RAISES[self.config.raises]()
        return super().generate(request, seed)


ENTRY_POINTS = {
    **{f"{stage}.simple": f"tests.support.plugins:Simple{stage.title()}" for stage in SIMPLE},
    "generate.raising": "tests.support.plugins:RaisingGenerateConfig",
}

SIMPLE_YAML = "".join(f"{stage}: simple\n" for stage in SIMPLE)


def raising_yaml(raises: str, scenes: list[str], seed: int = 0) -> str:
    """A pipeline YAML of simple backends whose generate raises ``raises`` in ``scenes``."""
    others = "".join(f"{stage}: simple\n" for stage in SIMPLE if stage != "generate")
    return others + f"generate: {{backend: raising, raises: {raises}, scenes: {scenes}, seed: {seed}}}\n"


def install_test_plugins(root: Path) -> Path:
    """Write the test plugins' metadata under ``root``; put ``root`` on ``sys.path`` to install them."""
    info = root / "scenecomplete_test_plugins-0.dist-info"
    info.mkdir(parents=True, exist_ok=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: scenecomplete-test-plugins\nVersion: 0\n")
    lines = "".join(f"{name} = {target}\n" for name, target in ENTRY_POINTS.items())
    (info / "entry_points.txt").write_text(f"[scenecomplete.backends]\n{lines}")
    return root
