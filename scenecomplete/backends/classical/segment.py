"""Classical segment stage: masks from the tabletop analysis, matched to the prompts.

The objects (and the table plane) come from the shared, cached tabletop analysis
(:mod:`scenecomplete.backends.classical.tabletop`): depth, concave-crease and colour
discontinuities, not the prompts, decide what an object is. The prompts only name them:

- prompts from the classical enumerator on the same frame are the analysis's own names, so
  each object gets exactly its prompt;
- prompts from elsewhere (a VLM: "yellow mustard bottle") are assigned to objects by colour and
  shape-word similarity (one prompt per object, best total similarity);
- an object no prompt fits keeps a generated name: a real object is never dropped because a
  prompt is missing. Prompts that fit no object are reported in the message.

The candidates then go through the paper's greedy non-overlapping selection
(:func:`~scenecomplete.stages.shared.select_non_overlapping`).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import ClassVar

import numpy as np
from pydantic import Field
from scipy.optimize import linear_sum_assignment

from scenecomplete.backends.classical.tabletop import (
    TabletopObject,
    TabletopParams,
    cached_tabletop_analysis,
    colour_distance,
)
from scenecomplete.model import ObjectPrompt, RGBDFrame
from scenecomplete.stages.contracts import Segment, Segmentation
from scenecomplete.stages.registry import BackendConfig
from scenecomplete.stages.shared import select_non_overlapping


class ClassicalSegmentConfig(BackendConfig):
    """Geometric instance segmentation of the tabletop; prompts name the objects."""

    stage: ClassVar[str] = "segment"
    name: ClassVar[str] = "classical"
    version: ClassVar[str] = "7"
    shared: ClassVar[tuple[str, ...]] = ("analysis",)

    analysis: TabletopParams = Field(
        default_factory=TabletopParams,
        description="Table plane and instance segmentation parameters: the pipeline's shared 'analysis' section.",
    )
    duplicate_iou: float = Field(
        default=0.5, gt=0, le=1, description="IoU above which a mask is a duplicate of a more confident one."
    )
    min_area: int = Field(default=50, ge=1, description="Smallest mask kept after overlap removal, pixels.")

    def build(self) -> ClassicalSegmenter:
        return ClassicalSegmenter(self)


class ClassicalSegmenter:
    """:class:`~scenecomplete.stages.contracts.Segmenter` over the tabletop analysis."""

    def __init__(self, config: ClassicalSegmentConfig) -> None:
        self.config = config

    def segment(self, frame: RGBDFrame, prompts: Sequence[ObjectPrompt]) -> Segmentation:
        """Non-overlapping masks of every object found, each with its prompt, and the table."""
        analysis = cached_tabletop_analysis(frame, self.config.analysis)
        notes = [analysis.message]
        if not analysis.objects:
            if prompts:
                notes.append(f"{len(prompts)} prompt(s) matched no object: {_quote(p.text for p in prompts)}")
            return Segmentation(segments=[], table_plane=analysis.table_plane, message="; ".join(notes))

        assigned = assign_prompts(analysis.objects, prompts)
        candidates = [
            Segment(
                mask=obj.mask,
                prompt=prompts[index] if index is not None else ObjectPrompt(text=obj.name, score=round(obj.score, 4)),
                score=obj.score,
            )
            for obj, index in zip(analysis.objects, assigned, strict=True)
        ]
        segments = select_non_overlapping(
            candidates, duplicate_iou=self.config.duplicate_iou, min_area=self.config.min_area
        )

        named = [obj.name for obj, index in zip(analysis.objects, assigned, strict=True) if index is None]
        unused = [p.text for index, p in enumerate(prompts) if index not in assigned]
        if prompts and named:
            notes.append(f"{len(named)} object(s) fit no prompt and keep a generated name: {_quote(named)}")
        if unused:
            notes.append(f"{len(unused)} prompt(s) matched no object: {_quote(unused)}")
        if len(segments) < len(candidates):
            notes.append(f"{len(candidates) - len(segments)} mask(s) removed as overlapping or too small")
        return Segmentation(segments=segments, table_plane=analysis.table_plane, message="; ".join(notes))


# ------------------------------------------------------------------------------- prompt matching

_COLOUR_REFERENCES = {
    "red": (200, 30, 30), "orange": (230, 120, 20), "yellow": (230, 200, 40), "green": (40, 150, 60),
    "blue": (30, 70, 200), "cyan": (30, 180, 200), "purple": (120, 50, 160), "magenta": (200, 40, 150),
    "pink": (240, 150, 170), "brown": (120, 75, 40), "white": (235, 235, 235), "grey": (128, 128, 128),
    "black": (25, 25, 25),
}  # fmt: skip
"""Typical sRGB of the colour names a describer uses; an object is compared with all of them."""

_COLOUR_WORDS = {
    **{name: name for name in _COLOUR_REFERENCES},
    "maroon": "red", "crimson": "red", "scarlet": "red", "gold": "yellow", "golden": "yellow",
    "lime": "green", "olive": "green", "navy": "blue", "teal": "cyan", "turquoise": "cyan",
    "violet": "purple", "lilac": "purple", "fuchsia": "magenta", "beige": "brown", "tan": "brown",
    "wooden": "brown", "cream": "white", "gray": "grey", "silver": "grey", "metal": "grey", "metallic": "grey",
}  # fmt: skip
"""Words of a free-form prompt that name a colour, mapped to a reference colour."""

_SHAPE_WORDS = {
    "box": {"box", "carton", "package", "pack", "packet", "cube", "block", "crate", "brick", "case", "sponge"},
    "cylinder": {
        "can", "cylinder", "bottle", "cup", "mug", "jar", "tin", "tube", "glass", "jug", "pitcher", "canister",
    },
    "round object": {"ball", "sphere", "round", "apple", "fruit", "lemon", "peach", "plum", "pear", "tomato", "orange"},
    "elongated object": {
        "banana", "marker", "knife", "spoon", "fork", "screwdriver", "pen", "pencil", "elongated", "stick",
        "spatula", "hammer", "wrench", "clamp", "drill", "brush",
    },
    "flat object": {"plate", "flat", "book", "sheet", "lid", "bowl", "tray", "dish", "card", "skillet"},
}  # fmt: skip
"""Words of a free-form prompt that suggest one of the analysis's rough shapes."""


def _words(text: str) -> list[str]:
    return re.findall(r"[a-z]+", text.lower())


def _colour_match(word_colours: set[str], obj: TabletopObject) -> float:
    """How well the named colours fit the object's measured lit colour: 1 when one of them is
    the object's basic colour name or the reference colour nearest to it, 0.25 when one is
    nearly as near, -0.5 otherwise (the prompt names another colour)."""
    if obj.colour in word_colours:
        return 1.0
    distances = {name: float(colour_distance(obj.rgb, ref)) for name, ref in _COLOUR_REFERENCES.items()}
    nearest = min(distances.values())
    best = min(distances[c] for c in word_colours)
    if best <= nearest + 3.0:
        return 1.0
    if best <= nearest + 12.0:
        return 0.25
    return -0.5


def prompt_similarity(text: str, obj: TabletopObject) -> float:
    """How well a free-form prompt describes an analysed object (higher is better).

    The prompt's own name for the object (the same text) scores highest. Otherwise colour words
    count most (see :func:`_colour_match`: the object's measured colour against reference
    colours, so "cyan" and "blue" or "magenta" and "pink" are told apart) and shape words add
    0.5 (or -0.25 for another shape's word): colour is what a describer and the analysis agree
    on most often, shape names differ ("bottle" for an elongated object).
    """
    if text.strip().lower() == obj.name:
        return 3.0
    words = set(_words(text))
    colours = {_COLOUR_WORDS[w] for w in words if w in _COLOUR_WORDS}
    # "orange" is a colour, unless another colour is named too: then it is the fruit.
    fruit = "orange" in words and len(colours) > 1
    if fruit:
        colours.discard("orange")
    score = _colour_match(colours, obj) if colours else 0.0
    hinted = {shape for shape, keys in _SHAPE_WORDS.items() if (words if fruit else words - {"orange"}) & keys}
    if obj.shape in hinted:
        score += 0.5
    elif hinted:
        score -= 0.25
    return score


def assign_prompts(objects: Sequence[TabletopObject], prompts: Sequence[ObjectPrompt]) -> list[int | None]:
    """Index into ``prompts`` of each object's prompt (None where none fits); each prompt
    names one object at most.

    Maximises the total :func:`prompt_similarity` (Hungarian assignment); a pair is kept only
    when its similarity is positive, so a prompt naming another colour never relabels an object.
    """
    assigned: list[int | None] = [None] * len(objects)
    if not objects or not prompts:
        return assigned
    similarity = np.array([[prompt_similarity(p.text, obj) for p in prompts] for obj in objects])
    rows, cols = linear_sum_assignment(similarity, maximize=True)
    for row, col in zip(rows, cols, strict=True):
        if similarity[row, col] > 0:
            assigned[row] = int(col)
    return assigned


def _quote(texts) -> str:
    return ", ".join(repr(t) for t in texts)
