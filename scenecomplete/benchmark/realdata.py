"""The real-data benchmark: the pipeline on real RGB-D frames that have no ground-truth meshes.

The frames are in the upstream layout (``rgb.png``, ``depth.png``, ``cam_K.txt`` per folder),
each with a ``gt/`` folder holding what little truth there is: ``info.json`` (the number of
objects, ``n_objects`` or ``n_objects_by_eye``; the source repository and sensor) and, for some,
``instance.png`` (0 background, 1..N objects) or ``foreground_mask.png`` (binary). Without
meshes, a reconstruction is judged by how it explains its own frame (see ``docs/realdata.md``):

- ``table_found``: the segmentation stage returned a table plane (its message says why not);
- ``pieces`` (objects reconstructed) against ``counted``; ``count_ok`` when
  ``|pieces - counted| <= max(1, 0.25 counted)``;
- ``coverage``: the share of the *reference points* within 5 mm of a reconstructed surface.
  The reference points are the object points of the frame: the depth under the ground-truth
  mask where there is one, else the points 1-40 cm above the pipeline's table plane that lie
  over the table (:func:`table_band_mask`), else (no table either) the points under the
  pipeline's own masks, flagged;
- free-space violation, below-table and interpenetration volumes, from
  :func:`scenecomplete.evaluation.observation_metrics`;
- ``oversize_pieces``: the largest extent of a piece's oriented bounding box over 0.45 m;
- ``far_pieces``: no point of the reference within 3 cm of the piece's surface;
- ``mask_agreement`` against ``instance.png`` or ``foreground_mask.png``;
- process CPU seconds of the reconstruction, per frame and per counted object.

The frames are evaluation-only data: this module reads them where they lie and copies nothing.
The frame truth is read in :mod:`~scenecomplete.benchmark.realdata_truth`, the per-frame scores
are computed in :mod:`~scenecomplete.benchmark.realdata_scores`; their names are importable from
here too. This module runs the frames and aggregates their records.
"""

from __future__ import annotations

import json
import resource
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from scenecomplete.benchmark import report
from scenecomplete.benchmark.physics import physics_summary, reconstruction_row
from scenecomplete.benchmark.realdata_scores import FAR_DISTANCE as FAR_DISTANCE
from scenecomplete.benchmark.realdata_scores import MASK_MIN_IOU as MASK_MIN_IOU
from scenecomplete.benchmark.realdata_scores import MAX_REFERENCE_POINTS as MAX_REFERENCE_POINTS
from scenecomplete.benchmark.realdata_scores import OVERSIZE_EXTENT as OVERSIZE_EXTENT
from scenecomplete.benchmark.realdata_scores import SURFACE_TOL as SURFACE_TOL
from scenecomplete.benchmark.realdata_scores import TABLE_BAND as TABLE_BAND
from scenecomplete.benchmark.realdata_scores import TABLE_INLIER_DISTANCE as TABLE_INLIER_DISTANCE
from scenecomplete.benchmark.realdata_scores import TABLE_MARGIN as TABLE_MARGIN
from scenecomplete.benchmark.realdata_scores import VOLUME_SAMPLES as VOLUME_SAMPLES
from scenecomplete.benchmark.realdata_scores import count_ok as count_ok
from scenecomplete.benchmark.realdata_scores import coverage_of as coverage_of
from scenecomplete.benchmark.realdata_scores import far_piece_indices as far_piece_indices
from scenecomplete.benchmark.realdata_scores import foreground_agreement as foreground_agreement
from scenecomplete.benchmark.realdata_scores import instance_agreement as instance_agreement
from scenecomplete.benchmark.realdata_scores import largest_extent as largest_extent
from scenecomplete.benchmark.realdata_scores import piece_distances as piece_distances
from scenecomplete.benchmark.realdata_scores import reference_mask as reference_mask
from scenecomplete.benchmark.realdata_scores import reference_points as reference_points
from scenecomplete.benchmark.realdata_scores import table_band_mask as table_band_mask
from scenecomplete.benchmark.realdata_truth import SOURCE_PREFIXES as SOURCE_PREFIXES
from scenecomplete.benchmark.realdata_truth import FrameTruth as FrameTruth
from scenecomplete.benchmark.realdata_truth import read_frame_truth as read_frame_truth
from scenecomplete.benchmark.realdata_truth import source_from_name as source_from_name
from scenecomplete.model import CameraIntrinsics, SceneFailure, SceneSample
from scenecomplete.pipeline.dataset import failure_reason, in_process, run_scenes, store_recorder
from scenecomplete.pipeline.executor import failing_as

BARS: dict[str, tuple[str, float, str]] = {
    "count_ok_fraction": (">=", 0.85, "count within tolerance on >= 85 % of frames"),
    "oversize_pieces": ("<=", 0, "no oversize piece on any frame"),
    "far_pieces": ("<=", 0, "no far piece on any frame"),
    "table_found_fraction": (">=", 1.0, "table found on every frame"),
    "coverage": (">=", 0.93, "mean coverage >= 0.93"),
    "free_space_violation": ("<=", 0.01, "mean free-space violation <= 0.01"),
    "cpu_seconds_per_object": ("<=", 2.0, "<= 2 CPU-s per counted object"),
}
"""The issue's bars: summary key -> (comparison, threshold, wording)."""


# ---------------------------------------------------------------------------- one frame


def _is_closed(mesh: trimesh.Trimesh) -> bool:
    from scenecomplete.evaluation._checks import boundary_edge_count

    return len(mesh.faces) > 0 and boundary_edge_count(mesh) == 0 and mesh.volume > 0


def segmentation_of(store: Any, config: Any, frame_ref: Any) -> Any:
    """The segmentation stage's stored result (masks, table plane, message) for a frame.

    The manifest does not name it, so its cache key is rebuilt the way the steps build it: from
    the frame and the enumeration result.
    """
    from scenecomplete.pipeline import steps
    from scenecomplete.pipeline.results import EnumerateResult, SegmentResult

    enumerated = store.get_model(steps.result_key(config.stage("enumerate"), frame_ref), EnumerateResult)
    return store.get_model(steps.result_key(config.stage("segment"), frame_ref, enumerated), SegmentResult)


@dataclass(eq=False)
class FrameOutcome:
    """One frame's record (JSON-ready) and what its contact sheet draws."""

    record: dict[str, Any]
    rgb: np.ndarray
    intrinsics: CameraIntrinsics | None = None
    masks: np.ndarray = field(default_factory=lambda: np.zeros((0, 1, 1), bool))
    mask_indices: list[int] = field(default_factory=list)
    meshes: list[trimesh.Trimesh] = field(default_factory=list)
    mesh_indices: list[int] = field(default_factory=list)


def evaluate_frame(sample: SceneSample, pipeline: Any) -> FrameOutcome:
    """Reconstruct one real frame with ``pipeline`` (a :class:`~scenecomplete.benchmark.run.PipelineMethod`)
    and score it against the frame itself; see the module docstring for each metric."""
    from scenecomplete.pipeline.steps import load_frame

    frame = sample.frame
    depth = np.asarray(frame.depth, dtype=np.float64)
    K = frame.intrinsics
    truth = read_frame_truth(frame.source, frame.scene_id, frame.shape)
    record: dict[str, Any] = {
        "scene_id": frame.scene_id,
        "source": truth.source,
        "sensor": truth.sensor,
        "size": [K.width, K.height],
        "counted": truth.counted,
        "count_field": truth.count_field,
        "failed": False,
    }
    cpu0, wall0 = time.process_time(), time.perf_counter()
    produced = pipeline(sample)
    record["cpu_seconds"] = time.process_time() - cpu0
    record["wall_seconds"] = time.perf_counter() - wall0
    record["cpu_seconds_per_object"] = record["cpu_seconds"] / truth.counted if truth.counted else float("nan")
    record["stage_seconds"] = pipeline.last_timings
    manifest = pipeline.last_manifest
    store, config = pipeline.store, pipeline.config
    started = time.perf_counter()

    segmentation = segmentation_of(store, config, manifest.frame)
    plane = None if segmentation.table_plane is None else np.asarray(segmentation.table_plane, dtype=np.float64)
    ordered = sorted(segmentation.masks, key=lambda m: m.object_index)
    predicted = np.stack([store.get_mask(m.mask) for m in ordered]) if ordered else np.zeros((0, *frame.shape), bool)
    meshes = list(produced["pipeline"].meshes)
    indices = [obj.object_index for obj in manifest.objects]
    record.update(
        status=manifest.status.value,
        manifest_message=manifest.message,
        table_found=plane is not None,
        table_plane=None if plane is None else plane.tolist(),
        segmentation_message=segmentation.message,
        predicted_masks=len(ordered),
        pieces=len(meshes),
        count_ok=count_ok(len(meshes), truth.counted),
    )

    mask, reference = reference_mask(truth, depth, K, plane, predicted)
    points = reference_points(depth, K, mask)
    distances = piece_distances(points, meshes)
    record.update(
        reference=reference,
        reference_flagged=reference == "pipeline_masks",
        reference_points=int(len(points)),
        coverage=coverage_of(distances),
    )
    # The pipeline may filter depth at ingest; coverage of what it was given, beside the sensor's.
    ingested = np.asarray(load_frame(store, manifest.frame).depth, dtype=np.float64)
    if np.array_equal(np.nan_to_num(ingested), np.nan_to_num(depth)):
        record["coverage_ingested"] = record["coverage"]
    else:
        record["coverage_ingested"] = coverage_of(piece_distances(reference_points(ingested, K, mask), meshes))
    record.update(_piece_flags(distances, meshes, indices))
    closed = [i for i, m in enumerate(meshes) if _is_closed(m)]
    record["open_pieces"] = len(meshes) - len(closed)
    by_index = {m.object_index: m for m in ordered}
    own_masks = [store.get_mask(by_index[indices[i]].mask) for i in closed]
    record.update(_volume_metrics(depth, K, plane, own_masks, [meshes[i] for i in closed]))
    record["mask_agreement"] = _mask_agreement(truth, predicted)
    record["physics"] = {"pipeline": reconstruction_row(store, manifest)}
    record["metric_seconds"] = time.perf_counter() - started
    return FrameOutcome(
        record=_jsonable(record), rgb=np.asarray(frame.rgb), intrinsics=K, masks=predicted,
        mask_indices=[m.object_index for m in ordered], meshes=meshes, mesh_indices=indices,
    )


def _piece_flags(distances: Any, meshes: list[Any], indices: list[int]) -> dict[str, Any]:
    """Each piece's largest extent, and the pieces too large or too far from the reference points."""
    far = far_piece_indices(distances)
    extents = [largest_extent(m) for m in meshes]
    oversize = [i for i, e in enumerate(extents) if e > OVERSIZE_EXTENT]
    return dict(
        piece_extent_m=extents,
        oversize_pieces=len(oversize),
        oversize_indices=[indices[i] for i in oversize],
        far_pieces=len(far),
        far_indices=[indices[i] for i in far],
    )


def _volume_metrics(
    depth: np.ndarray, K: CameraIntrinsics, plane: np.ndarray | None, own_masks: list[np.ndarray], closed: list[Any]
) -> dict[str, float]:
    """Free-space, below-table and interpenetration volumes of the closed pieces (NaN with none)."""
    from scenecomplete.evaluation import observation_metrics

    volumes = dict(free_space_violation=float("nan"), free_space_volume=float("nan"), recon_volume=0.0,
                   below_table_volume=float("nan"), below_table_fraction=float("nan"),
                   interpenetration_volume=float("nan"), surface_agreement_own_masks=float("nan"))
    if not closed:
        return volumes
    observed = observation_metrics(depth, K, np.stack(own_masks), closed, plane,
                                   surface_tol=SURFACE_TOL, n_samples=VOLUME_SAMPLES, rng=0)
    ip = observed.interpenetration
    below = ip.total_below_table if plane is not None else float("nan")
    volumes.update(
        free_space_violation=observed.free_space_fraction,
        free_space_volume=observed.free_space_volume,
        recon_volume=observed.recon_volume,
        below_table_volume=below,
        below_table_fraction=below / observed.recon_volume if observed.recon_volume > 0 else float("nan"),
        interpenetration_volume=ip.total_pairwise,
        surface_agreement_own_masks=observed.surface_fraction,
    )
    return volumes


def _mask_agreement(truth: FrameTruth, predicted: np.ndarray) -> Any:
    """Agreement of the predicted masks with the frame's instance masks, else its foreground; None without either."""
    if truth.instance is not None:
        return instance_agreement(truth.instance, predicted)
    if truth.foreground is not None:
        return foreground_agreement(truth.foreground, predicted)
    return None


# ---------------------------------------------------------------------------- the run


def is_real_dataset(dataset_url: str, layout: str | None = None) -> bool:
    """True when the dataset's reader carries no ground-truth meshes (the upstream layout)."""
    from scenecomplete.datasets import open_dataset

    return open_dataset(dataset_url, layout).name == "upstream"


def run_real_benchmark(
    out_dir: Path,
    dataset_url: str,
    *,
    layout: str | None = None,
    profile: str = "classical",
    seeds: int = 4,
    limit: int | None = None,
    workers: int = 1,
    overrides: dict[str, Any] | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Reconstruct and score every frame; write ``scenes/<id>.json``, ``contact/<id>.png``,
    ``contact_sheet.png``, ``summary.json`` and ``report.md`` under ``out_dir``; return the summary.

    A frame that fails is recorded with its error and the run goes on.
    """
    from scenecomplete.benchmark.run import PipelineMethod
    from scenecomplete.datasets import open_dataset

    out_dir = Path(out_dir)
    (out_dir / "scenes").mkdir(parents=True, exist_ok=True)
    pipeline = PipelineMethod(out_dir, profile, seeds, overrides, workers=workers)
    reader = open_dataset(dataset_url, layout, limits=pipeline.config.ingest.limits)
    scene_ids = reader.scene_ids()[: limit or None]
    records: list[dict[str, Any]] = []
    tiles: list[np.ndarray] = []

    def keep(outcome: FrameOutcome) -> str:
        scene_id = outcome.record["scene_id"]
        path = out_dir / "scenes" / f"{scene_id}.json"
        path.write_text(json.dumps(outcome.record, indent=1))
        tile = report.write_contact(out_dir / "contact" / f"{scene_id}.png", outcome)
        records.append(outcome.record)
        tiles.append(tile)
        return str(path)

    def evaluate(scene_id: str) -> FrameOutcome:
        if progress:
            progress(scene_id)
        with failing_as("read"):
            sample = reader.read(scene_id)
        outcome = evaluate_frame(sample, pipeline)
        keep(outcome)
        return outcome

    in_store = store_recorder(pipeline.store, pipeline.config)

    def record(scene_id: str, failure: SceneFailure) -> str:
        in_store(scene_id, failure)
        return keep(_failed_outcome(reader, scene_id, failure))

    run_scenes(in_process(scene_ids, evaluate), record, scene_ids=scene_ids)
    summary = aggregate_real(records)
    summary.update(
        dataset=str(dataset_url), profile=profile, seeds=seeds, workers=workers,
        peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    )
    (out_dir / "summary.json").write_text(json.dumps(_jsonable(summary), indent=1))
    report.write_contact_sheet(out_dir / "contact_sheet.png", tiles)
    report.write_real_report(out_dir, summary, records)
    return summary


def _failed_outcome(reader: Any, scene_id: str, failure: SceneFailure) -> FrameOutcome:
    """A failed frame's record (its error, and its source and count where they can be read) and a blank tile."""
    rgb = np.zeros((48, 64, 3), np.uint8)
    record: dict[str, Any] = {"scene_id": scene_id, "source": source_from_name(scene_id), "failed": True}
    try:  # what the frame's folder still tells, for the per-source table; the failure stands either way
        sample = reader.read(scene_id)
        rgb = np.asarray(sample.frame.rgb)
        truth = read_frame_truth(sample.frame.source, scene_id, sample.frame.shape)
        record.update(source=truth.source, counted=truth.counted)
    except Exception:  # noqa: BLE001 - the frame that failed may well fail to read again
        pass
    record.update(
        error=failure_reason(failure),
        failure=failure.model_dump(mode="json"),
        traceback=failure.traceback,
        count_ok=False if record.get("counted") is not None else None,
        table_found=False,
    )
    return FrameOutcome(record=_jsonable(record), rgb=rgb)


# ---------------------------------------------------------------------------- aggregation


def _mean(values: list[Any]) -> float:
    finite = [float(v) for v in values if v is not None and np.isfinite(v)]
    return float(np.mean(finite)) if finite else float("nan")


def summarise(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Means and counts over ``records`` (failed frames count as failing the count and table
    bars, and are left out of the means)."""
    done = [r for r in records if not r.get("failed")]
    counted = [r for r in records if r.get("counted") is not None]
    cpu = sum(r["cpu_seconds"] for r in done)
    objects = sum(r["counted"] for r in done if r.get("counted") is not None)
    instance = [r["mask_agreement"] for r in done if (r.get("mask_agreement") or {}).get("kind") == "instance"]
    foreground = [r["mask_agreement"] for r in done if (r.get("mask_agreement") or {}).get("kind") == "foreground"]
    return {
        "frames": len(records),
        "failed": len(records) - len(done),
        "table_found": sum(bool(r.get("table_found")) for r in records),
        "table_found_fraction": _fraction(sum(bool(r.get("table_found")) for r in records), len(records)),
        "count_ok": sum(bool(r.get("count_ok")) for r in counted),
        "count_ok_fraction": _fraction(sum(bool(r.get("count_ok")) for r in counted), len(counted)),
        "pieces": sum(r["pieces"] for r in done),
        "counted": sum(r["counted"] for r in counted),
        "coverage": _mean([r["coverage"] for r in done]),
        "coverage_ingested": _mean([r.get("coverage_ingested") for r in done]),
        "coverage_flagged_frames": sum(bool(r.get("reference_flagged")) for r in done),
        "free_space_violation": _mean([r["free_space_violation"] for r in done]),
        "below_table_volume": _mean([r["below_table_volume"] for r in done]),
        "below_table_fraction": _mean([r["below_table_fraction"] for r in done]),
        "oversize_pieces": sum(r["oversize_pieces"] for r in done),
        "frames_with_oversize": sum(r["oversize_pieces"] > 0 for r in done),
        "far_pieces": sum(r["far_pieces"] for r in done),
        "frames_with_far": sum(r["far_pieces"] > 0 for r in done),
        "open_pieces": sum(r["open_pieces"] for r in done),
        "instance_mean_iou": _mean([m["mean_iou"] for m in instance]),
        "instance_unmatched_predicted": sum(m["unmatched_predicted"] for m in instance),
        "instance_frames": len(instance),
        "foreground_iou": _mean([m["iou"] for m in foreground]),
        "foreground_frames": len(foreground),
        # A ratio of sums, so a frame with many objects weighs as much as its objects.
        "cpu_seconds_per_object": cpu / objects if objects else float("nan"),
        "cpu_seconds": _mean([r["cpu_seconds"] for r in done]),
        "wall_seconds": _mean([r["wall_seconds"] for r in done]),
    }


def _fraction(k: int, n: int) -> float:
    return k / n if n else float("nan")


def check_bars(overall: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Each of :data:`BARS` with the overall value and whether it passes (NaN fails)."""
    out = {}
    for key, (op, threshold, wording) in BARS.items():
        value = overall[key]
        ok = bool(np.isfinite(value) and (value >= threshold if op == ">=" else value <= threshold))
        out[key] = {"value": value, "op": op, "threshold": threshold, "wording": wording, "pass": ok}
    return out


def aggregate_real(records: list[dict[str, Any]]) -> dict[str, Any]:
    """``overall`` and ``per_source`` summaries (see :func:`summarise`) and the ``bars``."""
    sources = sorted({r["source"] for r in records})
    overall = summarise(records)
    return {
        "kind": "realdata",
        "frames": len(records),
        "overall": overall,
        "per_source": {s: summarise([r for r in records if r["source"] == s]) for s in sources},
        "bars": check_bars(overall),
        "physics": physics_summary(records),
    }


def _jsonable(value: Any) -> Any:
    """Plain JSON types; NaN stays NaN (``json`` writes it), numpy scalars become Python ones."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return value
