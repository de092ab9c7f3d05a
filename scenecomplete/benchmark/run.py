"""``scenecomplete benchmark``: run methods on a benchmark set and score them.

The default set is 20 generated YCB tabletop scenes from fixed seeds, written once as a BOP
dataset under the user cache; any BOP or GraspNet-1B directory works the same way. Every method
is scored with the same metrics on the same frames; results are written as per-scene JSON, an
aggregate JSON, a Markdown report, plots and previews.
"""

from __future__ import annotations

import json
import os
import resource
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Protocol, cast

import numpy as np
import trimesh

from scenecomplete.benchmark import physics, report
from scenecomplete.benchmark.baselines import (
    BASELINES,
    VARIANTS,
    Reconstruction,
    base_method,
    estimate_table_plane,
)
from scenecomplete.datasets import open_dataset
from scenecomplete.datasets.io import join_url
from scenecomplete.datasets.meshes import object_mesh_in_camera
from scenecomplete.errors import ConfigError, InputError
from scenecomplete.evaluation import MetricsConfig, sample_metrics, scene_metrics, spearman
from scenecomplete.evaluation.matching import match_by_masks
from scenecomplete.evaluation.volume import object_iou
from scenecomplete.model import SceneFailure, SceneSample
from scenecomplete.pipeline.dataset import Recorder, failure_reason, in_process, run_scenes
from scenecomplete.pipeline.executor import failing_as
from scenecomplete.simulation.params import ExportParams

DEFAULT_SET_VERSION = "v2"


DEV_SEEDS: tuple[int, ...] = tuple(range(100, 140))
"""Seeds of the development set: 40 scenes drawn like the default set's, for tuning, so the
default (test) set's numbers are not tuned on."""

SPLITS = ("test", "dev")


def default_set_root(split: str = "test", appearance: str = "flat", camera: str = "oblique") -> Path:
    """Where the generated set of ``split`` is cached. The default look keeps its historical
    name (``default-v2``, ``dev-v2``); any other look appends itself (``dev-v2-printed-varied``),
    so it can never overwrite, or be mistaken for, the set today's figures were measured on."""
    from scenecomplete.benchmark.scenes import APPEARANCES, CAMERAS

    base = Path(os.environ.get("SCENECOMPLETE_CACHE", Path.home() / ".cache" / "scenecomplete"))
    if split not in SPLITS:
        raise ValueError(f"unknown benchmark split {split!r} (known: {', '.join(SPLITS)})")
    if appearance not in APPEARANCES:
        raise ConfigError(f"unknown appearance {appearance!r} (known: {', '.join(APPEARANCES)})")
    if camera not in CAMERAS:
        raise ConfigError(f"unknown camera {camera!r} (known: {', '.join(CAMERAS)})")
    name = f"default-{DEFAULT_SET_VERSION}" if split == "test" else f"dev-{DEFAULT_SET_VERSION}"
    if appearance != "flat":
        name += f"-{appearance}"
    if camera != "oblique":
        name += f"-{camera}"
    return base / "benchmark" / name


def ensure_default_set(
    root: Path | None = None,
    seeds: Sequence[int] | None = None,
    *,
    split: str = "test",
    appearance: str = "flat",
    camera: str = "oblique",
) -> Path:
    """Write a generated benchmark set once (``split`` "test": the default 20 scenes; "dev":
    the 40 development scenes) with the given object ``appearance`` and ``camera`` (see
    :class:`~scenecomplete.benchmark.scenes.SceneConfig`); a marker written last says it is
    complete."""
    from scenecomplete.benchmark.scenes import DEFAULT_SEEDS, SceneConfig, write_benchmark_set

    if seeds is None and split == "dev":
        seeds = DEV_SEEDS
    root = root or default_set_root(split, appearance, camera)
    marker = root / "COMPLETE.json"
    if marker.exists():
        return root
    root.mkdir(parents=True, exist_ok=True)
    config = SceneConfig(appearance=appearance, camera=camera)  # type: ignore[arg-type]
    summaries = write_benchmark_set(str(root), seeds=tuple(seeds or DEFAULT_SEEDS), config=config)
    marker.write_text(
        json.dumps({"version": DEFAULT_SET_VERSION, "scenes": len(summaries), "appearance": appearance, "camera": camera})
    )
    return root


def _sidecar(dataset_url: str, sample: SceneSample) -> dict[str, Any] | None:
    """The generator's per-scene facts (exact table plane, categories), when the set has them."""
    from scenecomplete.benchmark.scenes import BENCHMARK_SIDECAR

    parts = sample.frame.scene_id.split("-")
    if len(parts) != 3:
        return None
    path = join_url(dataset_url, parts[0], parts[1], BENCHMARK_SIDECAR)
    try:
        with open(path) as handle:
            return json.load(handle)
    except (OSError, ValueError):
        return None


def _category(name: str) -> str:
    from scenecomplete.benchmark.ycb import ycb_category, ycb_object_names

    return ycb_category(name) if name in ycb_object_names() else "other"


class ReconstructionMethod(Protocol):
    """What scoring reads of the pipeline method: :class:`PipelineMethod`, which reconstructs, or
    a committed reconstruction read back (``tasks.evaluate.CommittedReconstruction``)."""

    config: Any
    store: Any
    samples: int
    last_timings: dict[str, float]
    last_manifest: Any
    last_hypotheses: list[list[trimesh.Trimesh]]

    def __call__(self, sample: SceneSample) -> dict[str, Reconstruction]: ...


class PipelineMethod:
    """The pipeline as a benchmark method; also yields the seed-0-only scene for comparison and
    keeps every object's hypotheses (``last_hypotheses``) for the best-of-K row. With
    ``--set select.samples=N`` (N > 1) each scene also gets the sample rows (:func:`score_samples`)."""

    def __init__(
        self, out_dir: Path, profile: str, seeds: int, overrides: dict[str, Any] | None = None, workers: int = 1
    ) -> None:
        from scenecomplete.pipeline.config import load_pipeline_config
        from scenecomplete.storage import ArtifactStore

        self.config = load_pipeline_config(profile, seeds=seeds, overrides=overrides)
        self.samples = int(getattr(self.config.stage("select"), "samples", 1))
        self.store = ArtifactStore(str(out_dir / "pipeline-store"))
        self.last_timings: dict[str, float] = {}
        self.last_manifest: Any = None  # the real-data benchmark reads the stored segmentation through it
        self.last_hypotheses: list[list[trimesh.Trimesh]] = []
        self.workers = workers

    def __call__(self, sample: SceneSample) -> dict[str, Reconstruction]:
        from scenecomplete.pipeline.runner import reconstruct_frame

        manifest = reconstruct_frame(sample.frame, self.config, self.store, workers=self.workers)
        self.last_manifest = manifest
        self.last_timings = {t.stage: t.seconds for t in manifest.timings}
        produced, self.last_hypotheses = manifest_reconstructions(self.store, manifest, sample.frame.shape)
        return produced


def manifest_reconstructions(
    store: Any, manifest: Any, shape: tuple[int, int]
) -> tuple[dict[str, Reconstruction], list[list[trimesh.Trimesh]]]:
    """A committed scene as benchmark rows (``pipeline``, and ``pipeline_seed0`` when there are
    several hypotheses), and every object's placed hypotheses, ranked best first."""

    def placed(hypothesis) -> trimesh.Trimesh:
        mesh = store.get_mesh(hypothesis.mesh)
        mesh.apply_transform(hypothesis.pose.as_matrix())
        return mesh

    chosen, seed0, masks, hypotheses = [], [], [], []
    for obj in manifest.objects:
        masks.append(store.get_mask(obj.mask.mask))
        meshes = [placed(h) for h in obj.hypotheses]
        hypotheses.append(meshes)
        chosen.append(meshes[0])
        first = min(range(len(obj.hypotheses)), key=lambda k: obj.hypotheses[k].provenance.seed or 0)
        seed0.append(meshes[first])
    stack = np.stack(masks) if masks else np.zeros((0, *shape), dtype=bool)
    out = {"pipeline": Reconstruction(chosen, stack, [None] * len(chosen), None)}
    if any(len(obj.hypotheses) > 1 for obj in manifest.objects):
        out["pipeline_seed0"] = Reconstruction(seed0, stack, [None] * len(seed0), None)
    return out, hypotheses


def run_benchmark(
    out_dir: Path,
    *,
    dataset_url: str | None = None,
    layout: str | None = None,
    methods: Sequence[str] = ("partial", "partial_hull", "hull_extrude", "oracle"),
    profile: str = "classical",
    seeds: int = 4,
    limit: int | None = None,
    metrics: MetricsConfig | None = None,
    progress: Callable[[str], None] | None = None,
    previews: int = 3,
    workers: int = 1,
    split: str = "test",
    overrides: dict[str, Any] | None = None,
    appearance: str = "flat",
    camera: str = "oblique",
) -> dict[str, Any]:
    """Score ``methods`` on every frame; write results under ``out_dir``; return the aggregate.

    A frame that fails, for any reason, is recorded (``scenes/<id>.json`` with ``failed`` and
    its failure; see :func:`failure_recorder`) and left out of the means; the summary's
    ``failed`` maps each such frame to its reason, and the other frames go on.

    Without ``dataset_url`` the generated set of ``split``, ``appearance`` and ``camera`` is
    used (:func:`ensure_default_set`); with one, those two must keep their defaults, since they
    describe a set this run would generate. ``overrides`` are the pipeline method's
    ``stage.field`` settings (as ``scenecomplete run --set``).
    """
    out_dir = Path(out_dir)
    (out_dir / "scenes").mkdir(parents=True, exist_ok=True)
    # The configuration first: a bad setting fails before minutes of building a set.
    pipeline = PipelineMethod(out_dir, profile, seeds, overrides, workers=workers) if "pipeline" in methods else None
    generated = dataset_url is None
    if not generated and (appearance, camera) != ("flat", "oblique"):
        raise ConfigError(f"appearance and camera choose a generated set; {dataset_url} is given")
    dataset_url = dataset_url or str(ensure_default_set(split=split, appearance=appearance, camera=camera))
    # Frames are read under the pipeline's ingest limits, as `scenecomplete run` reads them, also
    # when only baselines are scored (they read the same frames).
    if pipeline is not None:
        limits = pipeline.config.ingest.limits
    else:
        from scenecomplete.pipeline.config import load_pipeline_config

        limits = load_pipeline_config(profile, seeds=seeds, overrides=overrides).ingest.limits
    reader = open_dataset(dataset_url, layout, limits=limits)
    scene_ids = reader.scene_ids()[: limit or None]
    metrics = metrics or MetricsConfig()
    per_scene: list[dict[str, Any]] = []

    def score(scene_id: str) -> dict[str, Any]:
        if progress:
            progress(scene_id)
        with failing_as("read"):
            sample = reader.read(scene_id)
        record = score_scene(sample, dataset_url, methods, pipeline, metrics)
        reconstructions = record.pop("_reconstructions")
        per_scene.append(record)
        (out_dir / "scenes" / f"{scene_id}.json").write_text(json.dumps(record, indent=1))
        if len(per_scene) <= previews:
            report.write_preview(out_dir / "previews" / f"{scene_id}.png", sample, reconstructions)
        return record

    done = run_scenes(in_process(scene_ids, score), failure_recorder(out_dir, pipeline), scene_ids=scene_ids)
    summary = aggregate(per_scene, methods)
    summary.update(
        dataset=dataset_url,
        scenes=len(per_scene),
        failed={r.scene_id: failure_reason(r.failure) for r in done.failed if r.failure is not None},
        profile=profile if pipeline else None,
        seeds=seeds if pipeline else None,
        workers=workers if pipeline else None,
        appearance=appearance if generated else None,
        camera=camera if generated else None,
        peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    )
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1, default=float))
    report.write_report(out_dir, summary, per_scene)
    return summary


def failure_recorder(out_dir: Path, pipeline: PipelineMethod | None) -> Recorder:
    """A failed scene's record: ``scenes/<id>.json`` with ``failed`` and its failure, and, where
    the pipeline is benchmarked, its failed manifest in the pipeline's store (as ``run`` writes)."""
    from scenecomplete.pipeline.dataset import store_recorder

    in_store = store_recorder(pipeline.store, pipeline.config) if pipeline is not None else None

    def record(scene_id: str, failure: SceneFailure) -> str:
        if in_store is not None:
            in_store(scene_id, failure)
        path = Path(out_dir) / "scenes" / f"{scene_id}.json"
        document = {"scene_id": scene_id, "failed": True, "error": failure_reason(failure),
                    "failure": failure.model_dump(mode="json")}
        path.write_text(json.dumps(document, indent=1))
        return str(path)

    return record


def best_of_hypotheses(
    gt_meshes: Sequence[trimesh.Trimesh],
    gt_masks: np.ndarray,
    recon: Reconstruction,
    hypotheses: Sequence[Sequence[trimesh.Trimesh]],
    *,
    samples: int = 100_000,
) -> Reconstruction:
    """Each object's hypothesis of highest volume IoU with its matched ground truth.

    It shows how good the generators' hypotheses are, object by object, beside what selection
    (which sees no ground truth) made of them. It is not an upper bound on the scene MIoU,
    which scores the union of all objects: an object's best hypothesis alone can spill into
    its neighbours' volume. An object matched to none keeps its selected hypothesis.
    """
    meshes = list(recon.meshes)
    if len(recon.masks):
        for gt_index, recon_index in match_by_masks(gt_masks, recon.masks).pairs:
            candidates = hypotheses[recon_index]
            if len(candidates) < 2:
                continue
            ious = [
                object_iou(gt_meshes[gt_index], candidate, n_samples=samples, require_closed=False).iou
                for candidate in candidates
            ]
            meshes[recon_index] = candidates[int(np.nanargmax(ious))]
    return Reconstruction(meshes, recon.masks, list(recon.source_index), recon.table_plane)


def score_scene(
    sample: SceneSample,
    dataset_url: str,
    methods: Sequence[str],
    pipeline: ReconstructionMethod | None,
    metrics: MetricsConfig,
) -> dict[str, Any]:
    gt = sample.ground_truth
    if gt is None or not gt.objects:
        raise ValueError(f"{sample.frame.scene_id}: the benchmark needs ground truth")
    sidecar = _sidecar(dataset_url, sample) or {}
    gt_meshes = [object_mesh_in_camera(o) for o in gt.objects]
    visible_masks = [o.visible_mask for o in gt.objects]
    if any(mask is None for mask in visible_masks):
        raise ValueError(f"{sample.frame.scene_id}: the benchmark needs ground-truth visible masks")
    gt_masks = np.stack([mask for mask in visible_masks if mask is not None])
    table: np.ndarray | None  # None: no table found
    if "table_plane_camera" in sidecar:
        table = np.asarray(sidecar["table_plane_camera"], dtype=np.float64)
    else:
        table = gt.table_plane if gt.table_plane is not None else estimate_table_plane(sample.frame, gt_masks)
    if table is None:  # the metrics cannot be computed without it (as_plane would reject it less clearly)
        raise InputError(sample.frame.scene_id, "no table plane: the ground truth has none and too few table pixels")
    objects = [
        {
            "name": o.name,
            "category": _category(o.name),
            "visible_fraction": o.visible_fraction,
        }
        for o in gt.objects
    ]
    record: dict[str, Any] = {"scene_id": sample.frame.scene_id, "objects": objects, "methods": {}, "_reconstructions": {}}
    reconstructions: dict[str, Reconstruction] = {}
    seconds: dict[str, float] = {}
    for method in methods:
        started = time.perf_counter()
        if method == "pipeline":
            assert pipeline is not None  # run_benchmark names the method only with a pipeline to run
            produced = pipeline(sample)
            seconds["pipeline"] = time.perf_counter() - started
            reconstructions.update(produced)
            record["stage_seconds"] = pipeline.last_timings
            # The simulate backends' configs carry the export parameters (simulation.params.ExportParams).
            simulate = cast(ExportParams, pipeline.config.stage("simulate"))
            record["physics"] = physics.physics_record(pipeline.store, pipeline.last_manifest, sample, table, simulate)
            refined = physics.refined_reconstruction(pipeline.store, pipeline.last_manifest, produced["pipeline"])
            if refined is not None:
                reconstructions["pipeline_refined"] = refined
            if "pipeline_seed0" in produced:
                reconstructions["pipeline_best_of_k"] = best_of_hypotheses(
                    gt_meshes, gt_masks, produced["pipeline"], pipeline.last_hypotheses
                )
        else:
            reconstructions[method] = BASELINES[method](sample)
            seconds[method] = time.perf_counter() - started
    if pipeline is not None and pipeline.samples > 1 and "pipeline" in reconstructions:
        record["samples"] = _jsonable(score_samples(sample, pipeline, reconstructions["pipeline"], gt_meshes, gt_masks,
                                                    table))
    for method, recon in reconstructions.items():
        started = time.perf_counter()
        result = scene_metrics(
            gt_meshes, recon.meshes, table, gt_masks=gt_masks, recon_masks=recon.masks if len(recon.masks) else None,
            config=metrics, rng=0,
        )
        result["metric_seconds"] = time.perf_counter() - started
        result["method_seconds"] = seconds.get(method, seconds.get("pipeline", 0.0))
        result["objects_reconstructed"] = len(recon.meshes)
        record["methods"][method] = _jsonable(result)
    record["_reconstructions"] = reconstructions
    return record


def score_samples(
    sample: SceneSample,
    pipeline: ReconstructionMethod,
    top1: Reconstruction,
    gt_meshes: Sequence[trimesh.Trimesh],
    gt_masks: np.ndarray,
    table: np.ndarray,
) -> dict[str, Any]:
    """The sample rows of a scene the pipeline drew samples for (``evaluation.samples``), read
    back through ``load_scene`` as a user would."""
    from scenecomplete.pipeline.completed import load_scene

    scene = load_scene(pipeline.store, sample.frame.scene_id)
    order = [placed.object_index for placed in scene.manifest.objects]
    drawn = [s.meshes() for s in scene.samples] or [scene.meshes()]
    scenes = [[meshes[index] for index in order] for meshes in drawn]
    uncertainty = [scene.uncertainty[index].value if index in scene.uncertainty else 0.0 for index in order]
    started = time.perf_counter()
    result = sample_metrics(gt_meshes, gt_masks, table, scenes, top1.masks, uncertainty, sample.frame.depth,
                            sample.frame.intrinsics, rng=0)
    result["metric_seconds"] = time.perf_counter() - started
    result["weights"] = [s.weight for s in scene.samples]
    return result


def aggregate_samples(per_scene: list[dict[str, Any]]) -> dict[str, Any] | None:
    """The benchmark's sample rows: means over scenes, Spearman over every matched object."""
    rows = [record["samples"] for record in per_scene if "samples" in record]
    if not rows:
        return None
    pairs = [pair for row in rows for pair in row["calibration"]]
    seconds = [record["methods"]["pipeline"]["method_seconds"] / record["samples"]["samples"]
               for record in per_scene if "samples" in record and "pipeline" in record["methods"]]
    return {
        "scenes": len(rows),
        "samples_mean": _finite_mean([row["samples"] for row in rows]),
        "top1_miou": _finite_mean([row["sample_miou"][0] for row in rows]),
        "best_of_n_miou": _finite_mean([row["best_of_n_miou"] for row in rows]),
        "top1_cd": _finite_mean([row["sample_cd"][0] for row in rows]),
        "best_of_n_cd": _finite_mean([row["best_of_n_cd"] for row in rows]),
        "diversity": _finite_mean([row["diversity"] for row in rows]),
        "free_space_top1": _finite_mean([row["free_space"][0] for row in rows]),
        "free_space_samples": _finite_mean([float(np.mean(row["free_space"])) for row in rows]),
        "depth_disagreement_top1": _finite_mean([row["depth_disagreement"][0] for row in rows]),
        "depth_disagreement_samples": _finite_mean([float(np.mean(row["depth_disagreement"])) for row in rows]),
        "calibration_spearman": spearman([p["uncertainty"] for p in pairs], [p["error"] for p in pairs]),
        "calibration_objects": len(pairs),
        "gc_top1": _finite_mean([row["gc_top1"] for row in rows]),
        "gc_robust": _finite_mean([row["gc_robust"] for row in rows]),
        "seconds_per_sample": _finite_mean(seconds),
        "metric_seconds": _finite_mean([row["metric_seconds"] for row in rows]),
    }


def aggregate(per_scene: list[dict[str, Any]], methods: Sequence[str]) -> dict[str, Any]:
    def order(method: str) -> tuple[int, int]:
        base = base_method(method)
        position = list(methods).index(base) if base in methods else len(methods)
        return position, 0 if method == base else 1 + list(VARIANTS).index(method[len(base) :])

    names = sorted({m for record in per_scene for m in record["methods"]}, key=order)
    table: dict[str, dict[str, float]] = {}
    categories: dict[str, dict[str, list[float]]] = {}
    for method in names:
        rows = [record["methods"][method] for record in per_scene if method in record["methods"]]
        table[method] = {
            key: _finite_mean([row[key] for row in rows])
            for key in ("miou", "cd", "emd", "mmd_emd", "gc", "method_seconds", "metric_seconds")
        }
        table[method]["objects"] = int(sum(row["objects_reconstructed"] for row in rows))
        per_category: dict[str, list[float]] = {}
        for record in per_scene:
            for pair in record["methods"].get(method, {}).get("per_object", []):
                category = record["objects"][pair["gt_index"]]["category"]
                per_category.setdefault(category, []).append(pair["iou"])
            for index in record["methods"].get(method, {}).get("unmatched_gt", []):
                per_category.setdefault(record["objects"][index]["category"], []).append(0.0)
        categories[method] = per_category
    ratios = {}
    if "partial" in table:
        base = table["partial"]
        for method, row in table.items():
            ratios[method] = {k: row[k] / base[k] if base[k] else float("nan") for k in ("miou", "cd", "gc")}
    return {
        "methods": table,
        "samples": aggregate_samples(per_scene),
        "ratios_vs_partial": ratios,
        "category_iou": {m: {c: float(np.mean(v)) for c, v in cats.items()} for m, cats in categories.items()},
        "category_counts": {m: {c: len(v) for c, v in cats.items()} for m, cats in categories.items()},
        "physics": physics.physics_summary(per_scene),
    }


def _finite_mean(values: list[float]) -> float:
    """Mean over the scenes where a metric is defined (GC is undefined where no grasp was found)."""
    finite = [float(v) for v in values if v is not None and np.isfinite(v)]
    return float(np.mean(finite)) if finite else float("nan")


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value
