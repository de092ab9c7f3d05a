"""Storage-aware steps: one per stage, each a plain function the tasks layer wraps.

A step reads its inputs from the store, derives the artifact digest of its computation from
the inputs' content hashes, the backend's name, version and parameters, and the seed, and
returns the stored result if there is one. Otherwise it runs the backend, writes the outputs,
and writes ``result.json`` last, so a step interrupted half-way is simply recomputed.

A stored result is used only once checked: ``result.json`` carries a checksum of its own
content, and every artifact it names must hash to what it records. A result that is missing a
piece, truncated, edited, unparsable or names a changed artifact is recomputed with a warning;
it is never used and never fatal.

Every step takes an optional ``budget`` (the frame's deadline, see ``pipeline.budget``): a step
that would compute checks it first; one that only reads its stored result does not, since that
costs nothing. The budget is not an input of the computation and never enters its digest.
"""

from __future__ import annotations

import hashlib
import json
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import numpy as np
from pydantic import BaseModel, SecretStr

from scenecomplete.errors import ArtifactCorrupted, ArtifactNotFound, InputError
from scenecomplete.model import ArtifactRef, FrameRef, ObjectMask, Pose, RGBDFrame
from scenecomplete.pipeline.budget import FrameBudget
from scenecomplete.pipeline.results import (
    EnumerateResult,
    GenerateResult,
    InpaintResult,
    RegisterResult,
    SampledScene,
    ScaleResult,
    SceneExport,
    SegmentResult,
    SelectResult,
    SimulateResult,
    StepResult,
)
from scenecomplete.pipeline.table import DigestKey, FrameKey, IndexKey, Step
from scenecomplete.stages.contracts import (
    AmodalView,
    Candidate,
    GeneratedShape,
    GenerationInput,
    Registration,
    SceneContext,
)
from scenecomplete.stages.registry import BackendConfig
from scenecomplete.stages.shared import bounding_box, lift_mask
from scenecomplete.storage import ArtifactStore, artifact_digest, artifact_key

ResultT = TypeVar("ResultT", bound=StepResult)

log = logging.getLogger(__name__)

# ---------------------------------------------------------------------------- backends

_built: dict[tuple[type, str, str], Any] = {}
_build_lock = threading.Lock()


def _secrets_digest(config: BackendConfig) -> str:
    """A digest of the config's secret fields, which ``model_dump_json`` leaves out: two configs
    that differ only in an API key must not share one client."""
    secrets = [str(v.get_secret_value()) for v in vars(config).values() if isinstance(v, SecretStr)]
    return hashlib.sha256("\0".join(secrets).encode()).hexdigest() if secrets else ""


def backend(config: BackendConfig) -> Any:
    """The backend object for a config, built once per process and reused (models load once)."""
    key = (type(config), config.model_dump_json(), _secrets_digest(config))
    with _build_lock:
        if key not in _built:
            _built[key] = config.build()
        return _built[key]


# ---------------------------------------------------------------------------- caching core


def step_digest(config: BackendConfig, *args: Any, **named: Any) -> str:
    """The artifact digest of a step call: the step's cache key, in and out of Prefect.

    ``args`` and ``named`` are the step's inputs after ``store`` and ``config``; its row in
    :data:`STEPS` says which of them enter the digest.
    """
    step = step_of(config.stage)
    inputs, seed = step.identity(step.bind(args, named))
    return artifact_digest(
        stage=config.stage,
        backend=config.name,
        version=config.key_version(),
        inputs=inputs,
        params=config.key_params(),
        seed=seed,
    )


def result_key(config: BackendConfig, *args: Any, **named: Any) -> str:
    """Where a step call's ``result.json`` lives (inputs as for :func:`step_digest`)."""
    return artifact_key(config.stage, config.name, step_digest(config, *args, **named), "result.json")


def is_stored(store: ArtifactStore, config: BackendConfig, *args: Any, **named: Any) -> bool:
    """True when the store holds this step call's result and it checks out (running the step
    would only read it); a damaged one is recomputed, so it counts as not stored."""
    stored, _ = read_result(store, result_key(config, *args, **named), step_of(config.stage).result)
    return stored is not None


def result_checksum(result: StepResult) -> str:
    """SHA-256 of a result's content without its checksum field: sorted keys, floats as ``repr``,
    so it does not depend on how pydantic spaces its JSON."""
    document = result.model_dump(mode="json", exclude={"checksum"})
    return hashlib.sha256(json.dumps(document, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _artifact_refs(value: Any) -> list[ArtifactRef]:
    """Every artifact reference inside a result (fields, tuples, nested models such as masks)."""
    if isinstance(value, ArtifactRef):
        return [value]
    if isinstance(value, BaseModel):
        return [ref for name in type(value).model_fields for ref in _artifact_refs(getattr(value, name))]
    if isinstance(value, (tuple, list)):
        return [ref for item in value for ref in _artifact_refs(item)]
    if isinstance(value, dict):
        return [ref for item in value.values() for ref in _artifact_refs(item)]
    return []


def read_result(store: ArtifactStore, key: str, result_type: type[ResultT]) -> tuple[ResultT | None, str]:
    """The stored result at ``key`` if it checks out, else None and why (empty: none stored).

    Storage outages are raised (a retry may succeed); anything wrong with the data is a reason.
    """
    try:
        data = store.get_bytes(key)
    except ArtifactNotFound:
        return None, ""
    try:
        result = result_type.model_validate_json(data)
    except ValueError as error:  # pydantic's ValidationError, and bytes that are not UTF-8
        first = str(error).splitlines()[0] if str(error) else type(error).__name__
        return None, f"is not a readable {result_type.__name__} ({len(data)} bytes: {first})"
    if not result.checksum:
        return None, "has no checksum (written by an older version, or edited)"
    if result.checksum != result_checksum(result):
        return None, "does not match its checksum: it was changed after it was written"
    for ref in _artifact_refs(result):
        try:
            store.get_bytes(ref)
        except (ArtifactNotFound, ArtifactCorrupted) as error:
            return None, f"names an artifact that is gone or changed ({error})"
    return result.model_copy(update={"checksum": ""}), ""


def run_cached(
    store: ArtifactStore,
    config: BackendConfig,
    args: Sequence[Any],
    result_type: type[ResultT],
    compute: Callable[[str, Callable[[str], str]], ResultT],
    budget: FrameBudget | None,
) -> ResultT:
    """What every step does around its computation: the stored result if it checks out, else
    ``compute(digest, key)`` (``key(name)`` is where the step's artifact ``name`` goes), its cost
    measured and its ``result.json`` written last. ``args`` are the step's inputs."""
    digest = step_digest(config, *args)
    result_key = artifact_key(config.stage, config.name, digest, "result.json")
    stored, problem = read_result(store, result_key, result_type)
    if stored is not None:
        return stored.model_copy(update={"computed": False})
    if problem:
        log.warning("%s %s; recomputing %s", store.uri(result_key), problem, config.stage)
    if budget is not None:
        budget.check(config.stage)
    started = time.perf_counter()
    result = compute(digest, lambda name: artifact_key(config.stage, config.name, digest, name))
    result = result.model_copy(
        update={"digest": digest, "seconds": time.perf_counter() - started, "computed": True, "checksum": ""}
    )
    store.put_model(result_key, result.model_copy(update={"checksum": result_checksum(result)}))
    # A run killed while it computed this step left its temporary files in this folder.
    store.remove_stale_partials(result_key.rsplit("/", 1)[0])
    return result


# ---------------------------------------------------------------------------- loading

_DECODED_CAPACITY = 512
_decoded: "OrderedDict[tuple[str, str, str], np.ndarray]" = OrderedDict()
_decoded_lock = threading.Lock()


def _read(store: ArtifactStore, ref: ArtifactRef, kind: str) -> np.ndarray:
    """Decode an image, mask or array artifact, reusing earlier decodes in this process.

    Artifacts are immutable and named by their content hash, so a decoded copy can be shared:
    every per-object step reads the same frame and masks, and decoding dominated their cost.
    The shared copy is read-only, so a backend cannot change it for the next caller.
    """
    key = (store.url, ref.sha256, kind)
    with _decoded_lock:
        if key in _decoded:
            _decoded.move_to_end(key)
            return _decoded[key]
    value = {"image": store.get_image, "mask": store.get_mask, "array": store.get_array}[kind](ref)
    value.setflags(write=False)
    with _decoded_lock:
        _decoded[key] = value
        while len(_decoded) > _DECODED_CAPACITY:
            _decoded.popitem(last=False)
    return value



def load_frame(store: ArtifactStore, ref: FrameRef, *, as_read: bool = False) -> RGBDFrame:
    """The frame a stage works on: with the ingest filter's depth, or with the depth as read
    (``as_read``; the same where no filter ran)."""
    depth_ref = ref.raw_depth if as_read and ref.raw_depth is not None else ref.depth
    depth = _read(store, depth_ref, "array")
    if depth.dtype != np.float32:
        raise InputError(store.uri(depth_ref.key), f"stored depth must be float32, got {depth.dtype}")
    if depth_ref is not ref.depth:
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
    return RGBDFrame(ref.scene_id, _read(store, ref.rgb, "image"), depth, ref.intrinsics, source=ref.source)


def load_context(store: ArtifactStore, frame_ref: FrameRef, segmentation: SegmentResult) -> SceneContext:
    frame = load_frame(store, frame_ref)
    masks = np.zeros((len(segmentation.masks), *frame.shape), dtype=bool)
    for mask in segmentation.masks:
        masks[mask.object_index] = _read(store, mask.mask, "mask")
    plane = None if segmentation.table_plane is None else np.asarray(segmentation.table_plane, dtype=np.float64)
    prompts = tuple(mask.prompt for mask in sorted(segmentation.masks, key=lambda m: m.object_index))
    return SceneContext(frame=frame, table_plane=plane, masks=masks, prompts=prompts)


def load_generation_input(
    store: ArtifactStore, frame_ref: FrameRef, segmentation: SegmentResult, inpainted: InpaintResult
) -> GenerationInput:
    context = load_context(store, frame_ref, segmentation)
    amodal = AmodalView(
        mask=_read(store, inpainted.amodal_mask, "mask"),
        rgb=_read(store, inpainted.amodal_rgb, "image"),
        crop=inpainted.crop,
    )
    index = inpainted.object_index
    points = lift_mask(context.frame.depth, context.frame.intrinsics, context.masks[index])
    return GenerationInput(object_index=index, context=context, amodal=amodal, points=points)


# ---------------------------------------------------------------------------- steps


def enumerate_objects(
    store: ArtifactStore, config: BackendConfig, frame_ref: FrameRef, *, budget: FrameBudget | None = None
) -> EnumerateResult:
    """Stage 1: text prompts naming the objects in the frame."""

    def compute(digest: str, key: Callable[[str], str]) -> EnumerateResult:
        prompts = backend(config).enumerate(load_frame(store, frame_ref, as_read=True))
        return EnumerateResult(digest=digest, prompts=tuple(prompts))

    return run_cached(store, config, (frame_ref,), EnumerateResult, compute, budget)


def segment_objects(
    store: ArtifactStore,
    config: BackendConfig,
    frame_ref: FrameRef,
    enumerated: EnumerateResult,
    *,
    budget: FrameBudget | None = None,
) -> SegmentResult:
    """Stage 2: one non-overlapping visible mask per object, and the table plane."""

    def compute(digest: str, key: Callable[[str], str]) -> SegmentResult:
        segmentation = backend(config).segment(load_frame(store, frame_ref, as_read=True), list(enumerated.prompts))
        masks = []
        for index, segment in enumerate(segmentation.segments):
            ref = store.put_mask(key(f"mask_{index:03d}.png"), segment.mask)
            masks.append(
                ObjectMask(
                    object_index=index,
                    prompt=segment.prompt,
                    mask=ref,
                    score=float(np.clip(segment.score, 0.0, 1.0)),
                    bbox=bounding_box(segment.mask),
                    area=int(segment.mask.sum()),
                )
            )
        plane = None if segmentation.table_plane is None else [float(v) for v in segmentation.table_plane]
        # Validated as the model's 4-tuple (a list converts as a tuple would).
        return SegmentResult.model_validate(
            {"digest": digest, "masks": tuple(masks), "table_plane": plane, "message": segmentation.message}
        )

    return run_cached(store, config, (frame_ref, enumerated), SegmentResult, compute, budget)


def inpaint_object(
    store: ArtifactStore,
    config: BackendConfig,
    frame_ref: FrameRef,
    segmentation: SegmentResult,
    object_index: int,
    seed: int,
    *,
    budget: FrameBudget | None = None,
) -> InpaintResult:
    """Stage 3: the object's amodal mask and appearance, for one seed."""

    def compute(digest: str, key: Callable[[str], str]) -> InpaintResult:
        context = load_context(store, frame_ref, segmentation)
        view = backend(config).inpaint(context, object_index, seed)
        return InpaintResult(
            digest=digest,
            object_index=object_index,
            seed=seed,
            amodal_mask=store.put_mask(key("amodal_mask.png"), view.mask),
            amodal_rgb=store.put_image(key("amodal_rgb.png"), view.rgb),
            crop=(int(view.crop[0]), int(view.crop[1]), int(view.crop[2]), int(view.crop[3])),
        )

    return run_cached(store, config, (frame_ref, segmentation, object_index, seed), InpaintResult, compute, budget)


def generate_shape(
    store: ArtifactStore,
    config: BackendConfig,
    frame_ref: FrameRef,
    segmentation: SegmentResult,
    inpainted: InpaintResult,
    *,
    budget: FrameBudget | None = None,
) -> GenerateResult:
    """Stage 4: a closed mesh of the whole object from its amodal view, for one seed."""
    seed = inpainted.seed

    def compute(digest: str, key: Callable[[str], str]) -> GenerateResult:
        request = load_generation_input(store, frame_ref, segmentation, inpainted)
        shape: GeneratedShape = backend(config).generate(request, seed)
        return GenerateResult(
            digest=digest,
            object_index=inpainted.object_index,
            seed=seed,
            mesh=store.put_mesh(key("mesh.ply"), shape.mesh),
            view_pose=shape.view_pose,
            view_intrinsics=shape.view_intrinsics,
            metric=shape.metric,
        )

    return run_cached(store, config, (frame_ref, segmentation, inpainted), GenerateResult, compute, budget)


def _shape(store: ArtifactStore, generated: GenerateResult) -> GeneratedShape:
    return GeneratedShape(
        mesh=store.get_mesh(generated.mesh),
        view_pose=generated.view_pose,
        view_intrinsics=generated.view_intrinsics,
        metric=generated.metric,
    )


def scale_shape(
    store: ArtifactStore,
    config: BackendConfig,
    frame_ref: FrameRef,
    segmentation: SegmentResult,
    inpainted: InpaintResult,
    generated: GenerateResult,
    *,
    budget: FrameBudget | None = None,
) -> ScaleResult:
    """Stage 5: the factor that takes the generated mesh to metres."""

    def compute(digest: str, key: Callable[[str], str]) -> ScaleResult:
        request = load_generation_input(store, frame_ref, segmentation, inpainted)
        factor = float(backend(config).scale(request, _shape(store, generated)))
        if not np.isfinite(factor) or factor <= 0:
            raise ValueError(f"{config.name} scale backend returned an invalid scale {factor}")
        return ScaleResult(digest=digest, object_index=generated.object_index, seed=generated.seed, scale=factor)

    return run_cached(store, config, (frame_ref, segmentation, inpainted, generated), ScaleResult, compute, budget)


def register_shape(
    store: ArtifactStore,
    config: BackendConfig,
    frame_ref: FrameRef,
    segmentation: SegmentResult,
    inpainted: InpaintResult,
    generated: GenerateResult,
    scaled: ScaleResult,
    *,
    budget: FrameBudget | None = None,
) -> RegisterResult:
    """Stage 6: the metric mesh's 6-DoF pose against the object's partial cloud.

    The stored mesh is re-centred on its bounding-box centre so that the object frame is
    meaningful to a user (the pose's translation is where the object is).
    """

    def compute(digest: str, key: Callable[[str], str]) -> RegisterResult:
        request = load_generation_input(store, frame_ref, segmentation, inpainted)
        mesh = store.get_mesh(generated.mesh)
        mesh.apply_scale(scaled.scale)
        initial = initial_pose(generated, mesh, request.points)
        registration: Registration = backend(config).register(request, mesh, initial)
        centre = mesh.bounds.mean(axis=0)
        mesh.apply_translation(-centre)
        recentre = np.eye(4)
        recentre[:3, 3] = centre
        pose = Pose.from_matrix(registration.pose.as_matrix() @ recentre)
        return RegisterResult(
            digest=digest,
            object_index=generated.object_index,
            seed=generated.seed,
            mesh=store.put_mesh(key("mesh.ply"), mesh),
            pose=pose,
            fitness=float(registration.fitness),
            rmse=float(registration.rmse),
            watertight=bool(mesh.is_watertight),
        )

    return run_cached(store, config, (frame_ref, segmentation, inpainted, generated, scaled), RegisterResult, compute, budget)


def initial_pose(generated: GenerateResult, metric_mesh: Any, points: np.ndarray) -> Pose:
    """Where registration starts: the generator's default view, placed on the observation.

    A metric generator working in the observing camera's frame already placed its mesh
    (identity view). Otherwise the default view gives the rotation only — its camera is a
    virtual one — and the translation puts the mesh's centre behind the observed points'
    centre by a quarter of the mesh's size along the viewing ray, since the camera sees the
    front half of an object.
    """
    view = generated.view_pose.as_matrix()
    if generated.metric or len(points) == 0:
        return generated.view_pose
    rotation = view[:3, :3]
    observed_centre = np.asarray(points, dtype=np.float64).mean(axis=0)
    ray = observed_centre / np.linalg.norm(observed_centre)
    size = float(np.linalg.norm(metric_mesh.extents))
    target = observed_centre + ray * size / 4
    return Pose.from_rotation_translation(rotation, target - rotation @ metric_mesh.bounds.mean(axis=0))


def select_scene(
    store: ArtifactStore,
    config: BackendConfig,
    frame_ref: FrameRef,
    segmentation: SegmentResult,
    registered: Sequence[RegisterResult],
    *,
    budget: FrameBudget | None = None,
) -> SelectResult:
    """Selection: rank every object's hypotheses, jointly across objects."""
    ordered = sorted(registered, key=lambda r: (r.object_index, r.seed))

    def compute(digest: str, key: Callable[[str], str]) -> SelectResult:
        context = load_context(store, frame_ref, segmentation)
        candidates = []
        for result in ordered:
            mesh = store.get_mesh(result.mesh)
            mesh.apply_transform(result.pose.as_matrix())
            candidates.append(
                Candidate(
                    object_index=result.object_index,
                    hypothesis_index=result.seed,
                    mesh_in_camera=mesh,
                    registration=Registration(pose=result.pose, fitness=result.fitness, rmse=result.rmse),
                )
            )
        selection = backend(config).select(context, candidates)
        return SelectResult(
            digest=digest,
            ranking={index: tuple(order) for index, order in selection.ranking.items()},
            scores={f"{o}/{h}": float(s) for (o, h), s in selection.scores.items()},
            terms={f"{o}/{h}": {k: float(v) for k, v in t.items()} for (o, h), t in selection.terms.items()},
            samples=tuple(
                SampledScene(choice=dict(sample.choice), score=float(sample.score), weight=float(sample.weight))
                for sample in selection.samples
            ),
        )

    return run_cached(store, config, (frame_ref, segmentation, registered), SelectResult, compute, budget)


def simulate_scene(
    store: ArtifactStore,
    config: BackendConfig,
    frame_ref: FrameRef,
    segmentation: SegmentResult,
    registered: Sequence[RegisterResult],
    selection: SelectResult,
    *,
    budget: FrameBudget | None = None,
) -> SimulateResult:
    """Export for simulators: the selected scene (and, where the backend's ``export_samples`` asks,
    each further sample selection drew) as MJCF, URDFs and meshes on the table plane, each with its
    settle check (``scenecomplete.simulation``)."""
    from scenecomplete.simulation import SimObject

    by_key = {(r.object_index, r.seed): r for r in registered}
    prompts = {mask.object_index: mask.prompt.text for mask in segmentation.masks}
    top = {index: order[0] for index, order in selection.ranking.items() if order}
    choices: list[tuple[int | None, dict[int, int]]] = [(None, top)]
    if getattr(config, "export_samples", False):
        # Off by default: a settled export per sample cost more than the rest of the pipeline.
        choices += [(k, dict(sample.choice)) for k, sample in enumerate(selection.samples) if k > 0]
    plane = None if segmentation.table_plane is None else np.asarray(segmentation.table_plane, dtype=np.float64)

    def compute(digest: str, key: Callable[[str], str]) -> SimulateResult:
        exports = []
        for sample, choice in choices:
            objects = [
                SimObject(index, prompts[index], store.get_mesh(by_key[(index, seed)].mesh), by_key[(index, seed)].pose.as_matrix())
                for index, seed in sorted(choice.items())
            ]
            made = backend(config).export(objects, plane)
            folder = "top" if sample is None else f"sample_{sample:03d}"
            files = {name: store.put_bytes(key(f"{folder}/{name}"), data, _MEDIA.get(name.rsplit(".", 1)[-1])) for name, data in made.files.items()}
            exports.append(SceneExport(sample=sample, files=files, report=made.report))
        return SimulateResult(digest=digest, exports=tuple(exports))

    return run_cached(store, config, (frame_ref, segmentation, registered, selection), SimulateResult, compute, budget)


_MEDIA = {"xml": "application/xml", "urdf": "application/xml", "obj": "model/obj", "json": "application/json"}


# ---------------------------------------------------------------------------- the step table

STEPS: tuple[Step, ...] = (
    Step("enumerate", enumerate_objects, EnumerateResult, "enumerated", ("frame_ref",),
         key=(FrameKey("frame_ref", as_read=True),)),
    Step("segment", segment_objects, SegmentResult, "segmentation", ("frame_ref", "enumerated"),
         key=(FrameKey("frame_ref", as_read=True), DigestKey("enumerated"))),
    Step("inpaint", inpaint_object, InpaintResult, "inpainted", ("frame_ref", "segmentation", "object_index", "seed"),
         key=(FrameKey("frame_ref"), DigestKey("segmentation"), IndexKey("object_index", "object")),
         seed="seed", per="hypothesis"),
    Step("generate", generate_shape, GenerateResult, "generated", ("frame_ref", "segmentation", "inpainted"),
         key=(DigestKey("inpainted"),), seed="inpainted", per="hypothesis"),
    Step("scale", scale_shape, ScaleResult, "scaled", ("frame_ref", "segmentation", "inpainted", "generated"),
         key=(DigestKey("generated"),), seed="generated", per="hypothesis"),
    Step("register", register_shape, RegisterResult, "registered",
         ("frame_ref", "segmentation", "inpainted", "generated", "scaled"),
         key=(DigestKey("scaled"),), seed="scaled", per="hypothesis"),
    Step("select", select_scene, SelectResult, "selection", ("frame_ref", "segmentation", "registered"),
         key=(FrameKey("frame_ref"), DigestKey("segmentation"), DigestKey("registered"))),
    # The selection's digest already follows the frame, the segmentation (plane, prompts) and
    # every hypothesis it chose among, so it is the whole identity of what is exported.
    Step("simulate", simulate_scene, SimulateResult, "simulation", ("frame_ref", "segmentation", "registered", "selection"),
         key=(DigestKey("selection"),)),
)  # fmt: skip
"""The pipeline, in order: the scene graph, cache keys, tasks and counts all read it."""



def stage_names() -> tuple[str, ...]:
    """The stages, in the table's order (read at call time, so a row added to the table counts)."""
    return tuple(step.stage for step in STEPS)


def step_of(stage: str) -> Step:
    """The table's row of a stage."""
    for step in STEPS:
        if step.stage == stage:
            return step
    raise KeyError(f"no step of the pipeline runs the {stage!r} stage (stages: {', '.join(stage_names())})")
