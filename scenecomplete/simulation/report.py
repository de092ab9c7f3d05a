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
    displacement_m: float = Field(ge=0.0, description="How far its centre of mass moved in the settle check.")
    rotation_deg: float = Field(ge=0.0, description="How far it turned in the settle check.")
    penetration_m: float = Field(ge=0.0, description="Deepest contact at t = 0 (with the table or another object).")
    settled: bool = Field(description="Moved less than the thresholds.")
    settled_pose: tuple[tuple[float, float, float, float], ...] = Field(
        description="Object-to-world pose after the settle check (an alternative, physically resting placement)."
    )


class RefinedObject(_Frozen):
    """One object after the physical refinement (:mod:`.refine`), and the settle check of the refined scene."""

    index: int
    pose_camera: tuple[tuple[float, float, float, float], ...] = Field(description="Refined object-to-camera pose.")
    shift_m: float = Field(ge=0.0, description="How far the refinement moved its origin from the exported pose.")
    turn_deg: float = Field(ge=0.0, description="How far the refinement turned it.")
    penetration_m: float = Field(ge=0.0, description="Deepest contact of the refined scene at t = 0.")
    displacement_m: float = Field(ge=0.0, description="How far it moved when the refined scene was settle-checked.")
    rotation_deg: float = Field(ge=0.0)
    settled: bool = Field(description="The refined pose passes the same settle check (a different figure from the export's).")


class RefinedReport(_Frozen):
    """The physical refinement of an exported scene: refined poses and their own settle check."""

    objects: tuple[RefinedObject, ...]
    settled: bool
    max_penetration_m: float = Field(ge=0.0)
    cpu_s: float = Field(ge=0.0, description="CPU seconds of the refinement and of its settle check.")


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
    refined: RefinedReport | None = Field(default=None, description="The physical refinement (simulate.refine).")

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
            **(self.refined_summary() if self.refined is not None else {}),
        }

    def refined_summary(self) -> dict[str, float | int | bool]:
        """The refinement's numbers, each named ``refined_``/``refine_``: never the export's own."""
        assert self.refined is not None
        objects = self.refined.objects
        return {
            "refined_settled": self.refined.settled,
            "refined_objects_settled": sum(o.settled for o in objects),
            "refined_max_penetration_m": self.refined.max_penetration_m,
            "refine_mean_shift_m": float(sum(o.shift_m for o in objects) / len(objects)) if objects else 0.0,
            "refine_cpu_s": self.refined.cpu_s,
        }
