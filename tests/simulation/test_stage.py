"""The simulate stage in the scene graph: its files beside scene.glb, the settle check in the
manifest, cached like every step, recomputed alone when only its parameters change."""

from __future__ import annotations

import uuid

import pytest

from scenecomplete.pipeline.config import PipelineConfig
from scenecomplete.pipeline.runner import reconstruct_frame
from scenecomplete.storage import ArtifactStore
from tests.pipeline.simple_backends import SIMPLE, box_frame

mujoco = pytest.importorskip("mujoco")


def _config(**simulate) -> PipelineConfig:
    stages = {stage: config() for stage, config in SIMPLE.items()}
    stages["simulate"] = SIMPLE["simulate"](**simulate)
    return PipelineConfig(profile="custom", seeds=2, stages=stages)


def _calls(manifest) -> dict[str, int]:
    return {timing.stage: timing.calls for timing in manifest.timings if timing.calls}


@pytest.fixture
def store() -> ArtifactStore:
    return ArtifactStore(f"memory://simulate-{uuid.uuid4().hex}")


def test_the_export_is_committed_beside_the_scene_and_loads(store, tmp_path):
    manifest = reconstruct_frame(box_frame(), _config(), store)
    names = {role for role in manifest.files if role.startswith("simulation/")}
    assert {"simulation/scene.xml", "simulation/scene.json", "simulation/settle.json",
            "simulation/urdf/obj_000.urdf", "simulation/urdf/obj_001.urdf", "simulation/urdf/table.urdf",
            "simulation/meshes/obj_000_visual.obj", "simulation/meshes/obj_000_collision_00.obj"} <= names  # fmt: skip
    version = f"scenes/boxes/v/{manifest.version}/"
    assert all(manifest.files[name].key.startswith(version) for name in names)
    for name in names:
        path = tmp_path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(store.get_bytes(manifest.files[name]))
    model = mujoco.MjModel.from_xml_path(str(tmp_path / "simulation" / "scene.xml"))
    assert model.nbody == 1 + len(manifest.objects)
    settle = manifest.metrics["settle"]
    assert settle["objects"] == len(manifest.objects) == 2
    assert [row["index"] for row in settle["per_object"]] == [o.object_index for o in manifest.objects]
    assert settle["table"] == "segmentation"


def test_the_export_is_cached_and_only_it_recomputes_for_its_own_parameters(store):
    first = reconstruct_frame(box_frame(), _config(), store)
    again = reconstruct_frame(box_frame(), _config(), store)
    assert _calls(again) == {}
    assert again.metrics["settle"] == first.metrics["settle"]
    changed = reconstruct_frame(box_frame(), _config(default_density=900.0), store)
    assert _calls(changed) == {"simulate": 1}


@pytest.mark.parametrize("export_samples", [True, False])
def test_each_further_sample_is_exported_on_request(store, export_samples):
    from scenecomplete.model import SceneStatus
    from scenecomplete.pipeline import export, steps
    from scenecomplete.pipeline.ingest import ingest_frame
    from scenecomplete.pipeline.results import SampledScene

    config = _config(export_samples=export_samples)
    frame_ref = ingest_frame(store, box_frame(), config.ingest)
    stage = config.stage
    enumerated = steps.enumerate_objects(store, stage("enumerate"), frame_ref)
    segmentation = steps.segment_objects(store, stage("segment"), frame_ref, enumerated)
    registered = []
    for mask in segmentation.masks:
        for seed in range(2):
            inpainted = steps.inpaint_object(store, stage("inpaint"), frame_ref, segmentation, mask.object_index, seed)
            generated = steps.generate_shape(store, stage("generate"), frame_ref, segmentation, inpainted)
            scaled = steps.scale_shape(store, stage("scale"), frame_ref, segmentation, inpainted, generated)
            registered.append(steps.register_shape(store, stage("register"), frame_ref, segmentation, inpainted, generated, scaled))
    selection = steps.select_scene(store, stage("select"), frame_ref, segmentation, registered)
    top = {index: order[0] for index, order in selection.ranking.items()}
    other = {index: order[-1] for index, order in selection.ranking.items()}
    drawn = selection.model_copy(update={"samples": (SampledScene(choice=top, score=0.0, weight=0.6),
                                                     SampledScene(choice=other, score=-1.0, weight=0.4))})  # fmt: skip
    simulated = steps.simulate_scene(store, stage("simulate"), frame_ref, segmentation, registered, drawn)
    assert [e.sample for e in simulated.exports] == ([None, 1] if export_samples else [None])
    manifest = export.commit_scene(
        store, frame_ref, config, segmentation, registered, drawn, SceneStatus.COMPLETE, "", [], simulation=simulated
    )
    assert "simulation/scene.xml" in manifest.files
    assert ("samples/1/simulation/scene.xml" in manifest.files) == export_samples
    assert set(manifest.metrics.get("settle_samples", {})) == ({"1"} if export_samples else set())
