"""Classical enumerate stage: name the objects on the table from geometry and colour.

The paper asks a VLM for "generic name and color" prompts. Without weights, the objects are
found class-agnostically by the shared tabletop analysis
(:mod:`scenecomplete.backends.classical.tabletop`) and each is named by its dominant colour and
a rough shape from its 3D extent and normals: ``"red box"``, ``"yellow elongated object"``.
The segmenter with the same parameters reuses that analysis (cached per frame), so its masks
and these prompts describe the same objects.
"""

from __future__ import annotations

from typing import ClassVar

from pydantic import Field

from scenecomplete.backends.classical.tabletop import TabletopParams, cached_tabletop_analysis
from scenecomplete.model import ObjectPrompt, RGBDFrame
from scenecomplete.stages.registry import BackendConfig


class ClassicalEnumerateConfig(BackendConfig):
    """Colour-and-shape prompts for the objects the tabletop analysis finds."""

    stage: ClassVar[str] = "enumerate"
    name: ClassVar[str] = "classical"
    version: ClassVar[str] = "7"
    shared: ClassVar[tuple[str, ...]] = ("analysis",)

    analysis: TabletopParams = Field(
        default_factory=TabletopParams,
        description="Table plane and instance segmentation parameters: the pipeline's shared 'analysis' section.",
    )

    def build(self) -> ClassicalEnumerator:
        return ClassicalEnumerator(self)


class ClassicalEnumerator:
    """:class:`~scenecomplete.stages.contracts.Enumerator` over the tabletop analysis."""

    def __init__(self, config: ClassicalEnumerateConfig) -> None:
        self.config = config

    def enumerate(self, frame: RGBDFrame) -> list[ObjectPrompt]:
        """One prompt per object found, most confident first; empty for an empty table."""
        analysis = cached_tabletop_analysis(frame, self.config.analysis)
        return [ObjectPrompt(text=obj.name, score=round(obj.score, 4)) for obj in analysis.objects]
