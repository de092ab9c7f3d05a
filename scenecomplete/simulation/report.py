"""What an export holds and what the settle check found: small pydantic records (JSON in the store)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class ObjectSettle(_Frozen):
    """One object in the exported scene: its physical properties and how it moved when simulated."""

    index: int = Field(description="The object's index in the scene (obj_<index> in every file).")
    name: str = Field(description="Its prompt or category.")
    mass_kg: float = Field(gt=0.0)
    density: float = Field(gt=0.0, description="kg/m^3 used for its mass.")
    volume_m3: float = Field(gt=0.0, description="Volume its mass and inertia come from.")
    mass_from: str = Field(description="'mesh' (closed mesh) or 'convex hull' (the mesh is not a closed volume).")
    hulls: int = Field(ge=1, description="Convex collision parts.")
    displacement_m: float = Field(ge=0.0, description="How far its origin moved in the settle check.")
    rotation_deg: float = Field(ge=0.0, description="How far it turned in the settle check.")
    penetration_m: float = Field(ge=0.0, description="Deepest contact at t = 0 (with the table or another object).")
    settled: bool = Field(description="Moved less than the thresholds.")
    settled_pose: tuple[tuple[float, float, float, float], ...] = Field(
        description="Object-to-world pose after the settle check (an alternative, physically resting placement)."
    )


class SettleReport(_Frozen):
    """The settle check of one exported scene."""

    settled: bool = Field(description="Every object moved less than settled_m and settled_deg.")
    objects: tuple[ObjectSettle, ...]
    simulated_s: float = Field(ge=0.0)
    settled_m: float
    settled_deg: float
    max_penetration_m: float = Field(ge=0.0, description="Deepest contact at t = 0 in the scene.")
    table: str = Field(description="'segmentation' (the fitted support plane) or 'assumed' (none was found).")
    export_cpu_s: float = Field(ge=0.0, description="CPU seconds of the export (decomposition, files).")
    settle_cpu_s: float = Field(ge=0.0, description="CPU seconds of loading and simulating the scene.")

    @property
    def settled_fraction(self) -> float:
        return sum(o.settled for o in self.objects) / len(self.objects) if self.objects else float("nan")

    def summary(self) -> dict[str, float | int | bool | str]:
        """The few numbers a manifest or a benchmark row carries."""
        return {
            "settled": self.settled,
            "objects": len(self.objects),
            "objects_settled": sum(o.settled for o in self.objects),
            "max_displacement_m": max((o.displacement_m for o in self.objects), default=0.0),
            "max_rotation_deg": max((o.rotation_deg for o in self.objects), default=0.0),
            "max_penetration_m": self.max_penetration_m,
            "table": self.table,
            "cpu_s": self.export_cpu_s + self.settle_cpu_s,
        }
