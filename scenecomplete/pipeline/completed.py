"""Reading a finished scene back: its top-1 objects, its samples and their uncertainty.

``load_scene(out, scene_id)`` reads the committed manifest and the files it names, so a caller
never spells the store's layout (version folders, roles)::

    scene = load_scene("results/", "scene_0001")
    scene.meshes()                      # the top-1 scene: {object index: placed trimesh}
    for sample in scene.samples:        # [] unless the run drew samples (--samples N)
        sample.weight, sample.seeds     # its weight and each object's hypothesis (seed)
        sample.meshes()                 # its objects: closed meshes placed in the camera frame
        sample.scene_glb                # the key of its scene.glb (open it with store.get_bytes)
    scene.uncertainty[0].value          # object 0's disagreement between hypotheses
    scene.uncertainty[0].grid()         # its occupancy-probability grid (pipeline.samples)
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from scenecomplete.errors import ArtifactNotFound
from scenecomplete.model import SceneManifest, SceneStatus
from scenecomplete.storage import ArtifactStore

if TYPE_CHECKING:
    import trimesh


@dataclass(frozen=True)
class UncertaintyGrid:
    """An object's occupancy probability on a camera-frame grid: cell ``(i, j, k)`` is centred at
    ``origin + voxel * (i, j, k)`` (metres)."""

    probability: np.ndarray
    origin: np.ndarray
    voxel: float


@dataclass(frozen=True)
class ObjectUncertainty:
    """One object's disagreement between hypotheses (0 certain, 1 no overlap) and its grid."""

    object_index: int
    value: float
    _store: ArtifactStore = field(repr=False)
    _key: str = field(repr=False)

    def grid(self) -> UncertaintyGrid:
        with np.load(io.BytesIO(self._store.get_bytes(self._key))) as data:
            return UncertaintyGrid(data["probability"].astype(np.float32), data["origin"], float(data["voxel"]))


@dataclass(frozen=True)
class Sample:
    """One complete scene drawn by selection (sample 0 is the top-1 scene)."""

    index: int
    weight: float
    score: float
    seeds: dict[int, int]
    scene_glb: str = field(repr=False)
    _scene: CompletedScene = field(repr=False, compare=False)

    def meshes(self) -> dict[int, trimesh.Trimesh]:
        """The sample's objects (closed meshes) placed in the camera frame, by object index."""
        return {index: self._scene.hypothesis_mesh(index, seed) for index, seed in self.seeds.items()}


@dataclass(frozen=True)
class CompletedScene:
    """A committed scene: its manifest, top-1 objects, samples and per-object uncertainty."""

    manifest: SceneManifest
    _store: ArtifactStore = field(repr=False)
    samples: list[Sample] = field(default_factory=list)
    uncertainty: dict[int, ObjectUncertainty] = field(default_factory=dict)

    def meshes(self) -> dict[int, trimesh.Trimesh]:
        """The top-1 scene's objects (closed meshes) placed in the camera frame, by object index."""
        out = {}
        for placed in self.manifest.objects:
            mesh = self._store.get_mesh(placed.mesh)
            mesh.apply_transform(placed.pose.as_matrix())
            out[placed.object_index] = mesh
        return out

    def hypothesis_mesh(self, index: int, seed: int) -> trimesh.Trimesh:
        """Object ``index``'s hypothesis of ``seed``, placed in the camera frame."""
        placed = next(o for o in self.manifest.objects if o.object_index == index)
        hypothesis = next(h for h in placed.hypotheses if h.provenance.seed == seed)
        mesh = self._store.get_mesh(hypothesis.mesh)
        assert hypothesis.pose is not None  # a committed hypothesis was registered
        mesh.apply_transform(hypothesis.pose.as_matrix())
        return mesh


def load_scene(out: str | ArtifactStore, scene_id: str) -> CompletedScene:
    """The finished scene ``scene_id`` of the results at ``out`` (a path, URL or store).

    Raises:
        ArtifactNotFound: the scene has no committed result, or it failed or came out empty.
    """
    store = out if isinstance(out, ArtifactStore) else ArtifactStore(str(out))
    manifest = store.read_manifest(scene_id)
    if manifest is None:
        raise ArtifactNotFound(f"{store.uri(store.scene_prefix(scene_id))}: no committed result for this scene")
    if manifest.status is not SceneStatus.COMPLETE or "scene_glb" not in manifest.files:
        raise ArtifactNotFound(f"scene {scene_id} is {manifest.status.value}: {manifest.message or 'no scene files'}")
    scene = CompletedScene(manifest, store)
    if "samples" in manifest.files:
        document: dict[str, Any] = store.get_json(manifest.files["samples"])
        for entry in document["samples"]:
            seeds = {int(o["index"]): int(o["seed"]) for o in entry["objects"]}
            scene.samples.append(
                Sample(int(entry["index"]), float(entry["weight"]), float(entry["score"]), seeds, entry["scene_glb"], scene)
            )
        for entry in document["uncertainty"]:
            index = int(entry["index"])
            scene.uncertainty[index] = ObjectUncertainty(index, float(entry["value"]), store, entry["grid"])
    return scene
