"""How an export is made: collision shapes, masses, friction, the table and the settle check.

The simulate stage's backend config (:mod:`.backend`) is these parameters; the library's
functions take them alone, so the ground truth is exported under the same ones. The reasons
for the defaults are in docs/simulation.md."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

DENSITIES: dict[str, float] = {
    # kg/m^3 of the object's closed volume (an effective density: boxes and bottles are hollow).
    "box": 300.0,
    "cereal": 150.0,
    "cracker": 200.0,
    "sugar": 600.0,
    "can": 1000.0,
    "cylinder": 600.0,
    "bottle": 400.0,
    "mug": 600.0,
    "cup": 250.0,
    "bowl": 350.0,
    "plate": 800.0,
    "flat": 700.0,
    "round": 500.0,
    "ball": 150.0,
    "fruit": 900.0,
    "banana": 900.0,
    "apple": 850.0,
    "orange": 900.0,
    "lemon": 900.0,
    "elongated": 700.0,
    "marker": 700.0,
    "drill": 700.0,
    "clamp": 800.0,
    "sponge": 60.0,
}
"""Built-in densities by a word of the object's prompt or category (the first word found wins,
reading the prompt from its last word: "red mug" is a mug before it is red)."""


class ExportParams(BaseModel):
    """The parameters of an export and its settle check."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    decomposition: Literal["coacd", "vhacd", "convex_hull"] = Field(
        default="coacd", description="Collision shapes: CoACD parts, V-HACD parts (vhacdx), or one convex hull."
    )
    max_hulls: int = Field(default=8, ge=1, le=64, description="At most this many convex parts per object.")
    concavity: float = Field(default=0.2, gt=0.0, le=1.0, description="CoACD's concavity threshold (larger: fewer parts).")
    decimate_faces: int = Field(
        default=800, ge=100, description="The decomposition works on the mesh reduced to this many faces."
    )
    decimate_tolerance_m: float = Field(
        default=0.002, gt=0.0, description="... unless that strays further from the mesh: then twice the faces (or the mesh)."
    )
    default_density: float = Field(default=500.0, gt=0.0, description="kg/m^3 of an object whose prompt names no known word.")
    densities: dict[str, float] = Field(
        default_factory=dict, description="kg/m^3 by prompt word, added to (or replacing) the built-in table."
    )
    friction: tuple[float, float, float] = Field(
        default=(0.8, 0.005, 0.002), description="MuJoCo friction: sliding, torsional (m), rolling (m)."
    )
    condim: Literal[3, 4, 6] = Field(
        default=6, description="Contact dimensions: 3 sliding only, 4 adds torsional, 6 adds rolling friction."
    )
    contact_timeconst_s: float = Field(
        default=0.005, gt=0.0, description="MuJoCo solref time constant of contacts (smaller: stiffer, less sinking)."
    )
    impratio: float = Field(default=10.0, ge=1.0, description="Elliptic-cone friction-to-normal impedance ratio (less slip).")
    table_margin_m: float = Field(default=0.10, ge=0.0, description="The table box extends this far past the objects.")
    table_thickness_m: float = Field(default=0.05, gt=0.0, description="Thickness of the static table box, metres.")
    timestep_s: float = Field(default=0.002, gt=0.0, le=0.01, description="Simulation step of the MJCF scene.")
    settle_s: float = Field(default=2.0, ge=0.0, description="Seconds the settle check simulates.")
    settled_m: float = Field(default=0.01, gt=0.0, description="An object settles when it moves less than this.")
    settled_deg: float = Field(default=10.0, gt=0.0, description="... and turns less than this many degrees.")
    refine: bool = Field(default=True, description="Also write the physically refined poses (refined.json, refined.xml).")
    refine_separate_s: float = Field(default=0.3, ge=0.0, description="Refinement: seconds without gravity, pushing overlaps apart.")
    refine_rest_s: float = Field(default=1.0, ge=0.0, description="Refinement: then seconds with gravity, letting objects come to rest.")
    refine_turns: bool = Field(default=True, description="Refinement: objects may turn as they come to rest (false: they only translate).")
    refine_damping_s: float = Field(default=0.05, gt=0.0, description="Refinement: velocity decay time constant of every body while it comes to rest.")

    @field_validator("densities")
    @classmethod
    def _positive(cls, value: dict[str, float]) -> dict[str, float]:
        wrong = {word: density for word, density in value.items() if not density > 0}
        if wrong:
            raise ValueError(f"densities are kg/m^3 above 0, got {wrong}")
        return value

    def density_of(self, text: str) -> tuple[float, str]:
        """The density for a prompt or category, and the word that chose it ('' for the default)."""
        table = {**DENSITIES, **{word.lower(): value for word, value in self.densities.items()}}
        words = text.lower().replace("_", " ").replace("-", " ").split()
        for word in reversed(words):
            for candidate in (word, word.rstrip("s")):
                if candidate in table:
                    return float(table[candidate]), candidate
        return self.default_density, ""
