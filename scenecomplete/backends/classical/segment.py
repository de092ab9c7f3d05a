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
from typing import ClassVar, Sequence

import numpy as np
from pydantic import Field
from scipy.optimize import linear_sum_assignment

from scenecomplete.backends.classical.tabletop import TabletopObject, TabletopParams, cached_tabletop_analysis
from scenecomplete.model import ObjectPrompt, RGBDFrame
from scenecomplete.stages.contracts import Segment, Segmentation
from scenecomplete.stages.registry import BackendConfig
from scenecomplete.stages.shared import select_non_overlapping


class ClassicalSegmentConfig(BackendConfig):
    """Geometric instance segmentation of the tabletop; prompts name the objects."""

    stage: ClassVar[str] = "segment"
    name: ClassVar[str] = "classical"
    version: ClassVar[str] = "1"

    analysis: TabletopParams = Field(
        default_factory=TabletopParams,
        description="Table plane and instance segmentation parameters (share them with the enumerator).",
    )
    duplicate_iou: float = Field(
        default=0.5, gt=0, le=1, description="IoU above which a mask is a duplicate of a more confident one."
    )
    min_area: int = Field(default=50, ge=1, description="Smallest mask kept after overlap removal, pixels.")

    def build(self) -> "ClassicalSegmenter":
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
            for obj, index in zip(analysis.objects, assigned)
        ]
        segments = select_non_overlapping(
            candidates, duplicate_iou=self.config.duplicate_iou, min_area=self.config.min_area
        )

        named = [obj.name for obj, index in zip(analysis.objects, assigned) if index is None]
        unused = [p.text for index, p in enumerate(prompts) if index not in assigned]
        if prompts and named:
            notes.append(f"{len(named)} object(s) fit no prompt and keep a generated name: {_quote(named)}")
        if unused:
            notes.append(f"{len(unused)} prompt(s) matched no object: {_quote(unused)}")
        if len(segments) < len(candidates):
            notes.append(f"{len(candidates) - len(segments)} mask(s) removed as overlapping or too small")
        return Segmentation(segments=segments, table_plane=analysis.table_plane, message="; ".join(notes))


# ------------------------------------------------------------------------------- prompt matching

_COLOUR_WORDS = {
    "red": "red", "maroon": "red", "crimson": "red", "scarlet": "red",
    "orange": "orange",
    "yellow": "yellow", "gold": "yellow", "golden": "yellow",
    "green": "green", "lime": "green", "olive": "green",
    "blue": "blue", "navy": "blue", "cyan": "blue", "teal": "blue", "turquoise": "blue",
    "purple": "purple", "violet": "purple", "lilac": "purple", "magenta": "pink",
    "pink": "pink",
    "brown": "brown", "beige": "brown", "tan": "brown", "wooden": "brown",
    "white": "white", "cream": "white",
    "grey": "grey", "gray": "grey", "silver": "grey", "metal": "grey", "metallic": "grey",
    "black": "black",
}  # fmt: skip
"""Words of a free-form prompt that name a colour, mapped to the analysis's basic colours."""

_RELATED_COLOURS = {
    frozenset(pair)
    for pair in [
        ("red", "orange"), ("red", "pink"), ("red", "brown"), ("orange", "yellow"), ("orange", "brown"),
        ("yellow", "brown"), ("yellow", "green"), ("green", "blue"), ("blue", "purple"), ("purple", "pink"),
        ("white", "grey"), ("grey", "black"), ("brown", "black"),
    ]
}  # fmt: skip
"""Colour pairs a shaded or differently lit object is easily called by (half a match)."""

_SHAPE_WORDS = {
    "box": {"box", "carton", "package", "pack", "packet", "cube", "block", "crate", "brick", "case", "sponge"},
    "cylinder": {"can", "cylinder", "bottle", "cup", "mug", "jar", "tin", "tube", "glass", "jug", "pitcher", "canister"},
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


def prompt_similarity(text: str, obj: TabletopObject) -> float:
    """How well a free-form prompt describes an analysed object (higher is better).

    The prompt's own name for the object (the same text) scores highest. Otherwise colour words
    count most (the object's colour 1, a related colour 0.5, another colour -0.5) and shape
    words add 0.5 (or -0.25 for another shape's word): colour is what a describer and the
    analysis agree on most often, shape names differ ("bottle" for an elongated object).
    """
    if text.strip().lower() == obj.name:
        return 3.0
    words = _words(text)
    colours = {_COLOUR_WORDS[w] for w in words if w in _COLOUR_WORDS}
    score = 0.0
    if colours:
        if obj.colour in colours:
            score += 1.0
        elif any(frozenset((obj.colour, c)) in _RELATED_COLOURS for c in colours):
            score += 0.5
        else:
            score -= 0.5
    # "orange" is a colour first; as a shape word it counts only when another colour is named.
    shape_words = set(words) - ({"orange"} if colours == {"orange"} else set())
    hinted = {shape for shape, keys in _SHAPE_WORDS.items() if shape_words & keys}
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
    for row, col in zip(rows, cols):
        if similarity[row, col] > 0:
            assigned[row] = int(col)
    return assigned


def _quote(texts) -> str:
    return ", ".join(repr(t) for t in texts)
