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
"""

from __future__ import annotations

import json
import resource
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from scenecomplete.benchmark import report
from scenecomplete.benchmark.physics import physics_summary, reconstruction_row
from scenecomplete.datasets.io import join_url, read_json, read_label_image
from scenecomplete.errors import InputError
from scenecomplete.evaluation.matching import mask_iou_matrix, match_by_masks
from scenecomplete.evaluation.volume import MeshOccupancy
from scenecomplete.geometry.camera import backproject
from scenecomplete.geometry.plane import plane_basis, signed_distance
from scenecomplete.model import CameraIntrinsics, SceneFailure, SceneSample
from scenecomplete.pipeline.dataset import failure_reason, in_process, run_scenes, store_recorder
from scenecomplete.pipeline.executor import failing_as
from scenecomplete.storage.s3 import url_to_fs

SURFACE_TOL = 0.005
"""Metres: an observed point within this distance of a reconstructed surface is covered."""
FAR_DISTANCE = 0.03
"""Metres: a piece with no reference point this close to its surface is a far piece."""
OVERSIZE_EXTENT = 0.45
"""Metres: no tabletop object this benchmark expects is longer than this (OBB edge)."""
TABLE_BAND = (0.01, 0.40)
"""Metres above the table plane that the table-band reference takes as object points."""
TABLE_INLIER_DISTANCE = 0.01
"""Metres from the plane within which a pixel counts as the table's own surface."""
TABLE_MARGIN = -0.01
"""Metres the table's footprint hull is grown by before testing "over the table" (negative:
shrunk, so that a curtain or wall hanging at the table's edge, whose drop lies on the hull's
boundary, is not taken for objects)."""
MAX_REFERENCE_POINTS = 20_000
"""Reference points kept per frame (a fixed random subset; a share of 20k has a standard error
under 0.4 %), so a 1280x720 frame of many pieces stays cheap to score."""
VOLUME_SAMPLES = 200_000
"""Uniform samples for the free-space and below-table volumes (standard error ~0.2 % of the box)."""
MASK_MIN_IOU = 0.1
"""Smallest IoU at which a predicted mask counts as matching a ground-truth instance."""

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


# ---------------------------------------------------------------------------- ground truth


@dataclass(frozen=True)
class FrameTruth:
    """What a real frame's ``gt/`` folder says.

    Attributes:
        counted: objects on the table (``n_objects``, else ``n_objects_by_eye``), or None.
        count_field: which of the two gave ``counted``.
        source: the source repository (``info.json``'s ``source_repo``), else the folder prefix.
        sensor: as ``info.json`` names it ("" when absent).
        instance: ``(H, W)`` int, 0 background, 1..N objects, or None.
        foreground: ``(H, W)`` bool, or None.
    """

    counted: int | None
    count_field: str | None
    source: str
    sensor: str = ""
    instance: np.ndarray | None = field(default=None, repr=False)
    foreground: np.ndarray | None = field(default=None, repr=False)


SOURCE_PREFIXES = ("ucn_demo", "deepim_demo", "6dofgn", "gqcnn_primesense_clutter", "scenecomplete_example")


def source_from_name(scene_id: str) -> str:
    """The source a frame folder's name prefix names (``"ucn_demo_000003"`` -> ``"ucn_demo"``)."""
    for prefix in SOURCE_PREFIXES:
        if scene_id.startswith(prefix):
            return prefix
    return scene_id.rsplit("_", 1)[0] if "_" in scene_id else scene_id


def read_frame_truth(folder_url: str, scene_id: str, shape: tuple[int, int]) -> FrameTruth:
    """The ``gt/`` folder of a frame folder; missing files are simply absent truth.

    Args:
        folder_url: the frame folder.
        scene_id: its scene id (the fallback for the source).
        shape: ``(H, W)`` of the frame; a mask of another size is an :class:`InputError`.
    """
    info_url = join_url(folder_url, "gt", "info.json")
    info: dict[str, Any] = read_json(info_url) if _exists(info_url) else {}
    counted, count_field = None, None
    for key in ("n_objects", "n_objects_by_eye"):
        if info.get(key) is not None:
            counted, count_field = int(info[key]), key
            break
    instance = _optional_label(join_url(folder_url, "gt", "instance.png"), shape)
    foreground = _optional_label(join_url(folder_url, "gt", "foreground_mask.png"), shape)
    return FrameTruth(
        counted=counted,
        count_field=count_field,
        source=str(info.get("source_repo") or source_from_name(scene_id)),
        sensor=str(info.get("sensor") or ""),
        instance=None if instance is None else instance.astype(np.int64),
        foreground=None if foreground is None else foreground > 0,
    )


def _exists(url: str) -> bool:
    fs, path = url_to_fs(url)
    return fs.exists(path)


def _optional_label(url: str, shape: tuple[int, int]) -> np.ndarray | None:
    """A label image that may be absent; one that is there but unreadable is an error."""
    if not _exists(url):
        return None
    image = read_label_image(url)
    if image.shape != tuple(shape):
        raise InputError(url, f"mask is {image.shape[1]}x{image.shape[0]}, the frame {shape[1]}x{shape[0]}")
    return image


# ---------------------------------------------------------------------------- metric helpers


def count_ok(pieces: int, counted: int | None) -> bool | None:
    """``|pieces - counted| <= max(1, 0.25 counted)``; None when the frame has no count."""
    if counted is None:
        return None
    return abs(pieces - counted) <= max(1.0, 0.25 * counted)


def table_band_mask(
    depth: np.ndarray,
    intrinsics: CameraIntrinsics,
    plane: np.ndarray,
    *,
    band: tuple[float, float] = TABLE_BAND,
    inlier_distance: float = TABLE_INLIER_DISTANCE,
    margin: float = TABLE_MARGIN,
) -> np.ndarray:
    """``(H, W)`` bool: pixels whose point is ``band`` metres above the table and over it, in
    8-connected pieces that do not go on above the band (a curtain or a wall over the table).

    The table's own surface is the largest 8-connected region of pixels within
    ``inlier_distance`` of ``plane`` (one region, so a distant floor patch or a wall's foot
    that happens to touch the plane does not stretch it). "Over the table" means that a point's
    drop onto the plane falls inside the convex hull of that region's drops, each hull edge
    moved out by ``margin``.

    Args:
        depth: ``(H, W)`` metres, non-positive / non-finite = no measurement.
        intrinsics: the camera of ``depth``.
        plane: ``(4,)`` camera-frame ``n . x + d = 0``, ``n`` pointing up towards the objects.
        band: (low, high) heights above the plane, metres.
        inlier_distance: metres; the table surface's thickness either side of the plane.
        margin: metres the footprint hull is grown by.
    """
    import cv2
    from scipy.spatial import ConvexHull, QhullError

    plane = np.asarray(plane, dtype=np.float64)
    plane = plane / np.linalg.norm(plane[:3])
    valid = np.isfinite(depth) & (depth > 0)
    out = np.zeros(depth.shape, dtype=bool)
    v, u = np.nonzero(valid)
    if len(v) == 0:
        return out
    points = backproject(depth, intrinsics)  # row-major over valid pixels, as (v, u)
    height = signed_distance(points, plane)
    inlier = np.zeros(depth.shape, dtype=np.uint8)
    inlier[v, u] = np.abs(height) < inlier_distance
    n_labels, labels, stats, _ = cv2.connectedComponentsWithStats(inlier, connectivity=8)
    if n_labels < 2:
        return out
    table_label = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    table = labels[v, u] == table_label
    basis = plane_basis(plane[:3])
    flat = points @ basis  # (N, 2) drops onto the plane, in-plane coordinates
    try:
        hull = ConvexHull(flat[table])
    except (QhullError, ValueError):  # fewer than three or collinear table pixels: no footprint
        return out
    # qhull's facet equations have unit normals: a @ x + b <= 0 inside, so <= margin grows it.
    over = np.all(flat @ hull.equations[:, :2].T + hull.equations[:, 2] <= margin, axis=1)
    keep = over & (height >= band[0]) & (height <= band[1])
    out[v[keep], u[keep]] = True
    # What goes on above the band (a curtain, a wall, a person over the table) is not an object
    # point even in its lower part: drop the band's pieces that touch it.
    higher = np.zeros(depth.shape, dtype=np.uint8)
    higher[v[over & (height > band[1])], u[over & (height > band[1])]] = 1
    if higher.any():
        n_pieces, pieces = cv2.connectedComponents(out.astype(np.uint8), connectivity=8)
        touching = np.unique(pieces[cv2.dilate(higher, np.ones((3, 3), np.uint8)).astype(bool)])
        out &= ~np.isin(pieces, touching[touching > 0])
    return out


def piece_distances(points: np.ndarray, meshes: Sequence[trimesh.Trimesh], horizon: float = FAR_DISTANCE) -> np.ndarray:
    """``(M, N)`` unsigned distance, metres, from each of ``N`` points to each of ``M`` surfaces.

    Only distances up to ``horizon`` are exact: a point outside a mesh's bounding box grown by
    ``horizon`` is farther than that from its surface and gets ``inf`` without a query, which
    keeps a frame of many pieces as cheap as one piece.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    out = np.full((len(meshes), len(points)), np.inf)
    for i, mesh in enumerate(meshes):
        lo, hi = np.asarray(mesh.bounds) + np.array([[-horizon], [horizon]])
        near = np.flatnonzero(np.all((points >= lo) & (points <= hi), axis=1))
        if len(near):
            out[i, near] = MeshOccupancy(mesh).distance(points[near])
    return out


def coverage_of(distances: np.ndarray, tol: float = SURFACE_TOL) -> float:
    """Share of points (columns of ``(M, N)`` ``distances``) within ``tol`` of any surface.

    NaN without points; 0 with points but no surface.
    """
    if distances.shape[1] == 0:
        return float("nan")
    if distances.shape[0] == 0:
        return 0.0
    return float(np.mean(distances.min(axis=0) <= tol))


def far_piece_indices(distances: np.ndarray, far: float = FAR_DISTANCE) -> list[int]:
    """Rows of ``(M, N)`` ``distances`` with no point within ``far`` metres: pieces that
    explain nothing the frame shows (every piece is far when there are no points)."""
    if distances.shape[1] == 0:
        return list(range(distances.shape[0]))
    return [int(i) for i in np.flatnonzero(~(distances.min(axis=1) <= far))]


def largest_extent(mesh: trimesh.Trimesh) -> float:
    """Metres: the longest edge of the mesh's minimum-volume oriented bounding box.

    Oriented rather than axis-aligned, so the number does not depend on the yaw of a frame the
    table plane leaves free.
    """
    return float(np.max(mesh.bounding_box_oriented.primitive.extents))


def instance_agreement(instance: np.ndarray, predicted: np.ndarray, *, min_iou: float = MASK_MIN_IOU) -> dict[str, Any]:
    """Predicted masks against an instance image, one to one (Hungarian on IoU).

    Args:
        instance: ``(H, W)`` int, 0 background, 1..N objects (absent labels are skipped).
        predicted: ``(R, H, W)`` bool.
        min_iou: smallest IoU of a match.

    Returns:
        ``mean_iou`` (over the ground-truth instances; an unmatched one counts 0), ``per_instance``
        IoUs, ``unmatched_predicted`` (predicted masks matching no instance) and the counts.
    """
    labels = [int(k) for k in np.unique(instance) if k > 0]
    gt = np.stack([instance == k for k in labels]) if labels else np.zeros((0, *instance.shape), bool)
    result: dict[str, Any] = {"kind": "instance", "gt_instances": len(labels), "predicted": int(len(predicted))}
    if not labels:
        result.update(mean_iou=float("nan"), per_instance=[], unmatched_predicted=int(len(predicted)))
        return result
    per_instance = np.zeros(len(labels))
    unmatched = int(len(predicted))
    if len(predicted):
        matching = match_by_masks(gt, predicted, min_iou=min_iou)
        for (g, _), score in zip(matching.pairs, matching.scores, strict=True):
            per_instance[g] = score
        unmatched = len(matching.unmatched_recon)
    result.update(mean_iou=float(per_instance.mean()), per_instance=per_instance.tolist(), unmatched_predicted=unmatched)
    return result


def foreground_agreement(foreground: np.ndarray, predicted: np.ndarray) -> dict[str, Any]:
    """IoU of the union of ``(R, H, W)`` predicted masks with a ``(H, W)`` foreground mask."""
    union = np.any(predicted, axis=0) if len(predicted) else np.zeros(foreground.shape, bool)
    iou = float(mask_iou_matrix(foreground[None], union[None])[0, 0])
    return {"kind": "foreground", "iou": iou, "predicted": int(len(predicted))}


def reference_mask(
    truth: FrameTruth,
    depth: np.ndarray,
    intrinsics: CameraIntrinsics,
    plane: np.ndarray | None,
    pipeline_masks: np.ndarray,
) -> tuple[np.ndarray, str]:
    """``(H, W)`` bool pixels of the frame's object points, and which reference gave them:
    ``gt_instance``, ``gt_foreground``, ``table_band`` or ``pipeline_masks`` (the last only when
    there is neither a ground-truth mask nor a table, so it is flagged in the record)."""
    if truth.instance is not None:
        return truth.instance > 0, "gt_instance"
    if truth.foreground is not None:
        return truth.foreground, "gt_foreground"
    if plane is not None:
        return table_band_mask(depth, intrinsics, plane), "table_band"
    union = np.any(pipeline_masks, axis=0) if len(pipeline_masks) else np.zeros(depth.shape, bool)
    return union, "pipeline_masks"


def reference_points(depth: np.ndarray, intrinsics: CameraIntrinsics, mask: np.ndarray, *, limit: int = MAX_REFERENCE_POINTS) -> np.ndarray:
    """``(N, 3)`` camera-frame points (metres) of valid depth under ``mask``, at most ``limit``
    (a fixed random subset, so the same frame gives the same points)."""
    points = backproject(depth, intrinsics, mask)
    if len(points) > limit:
        points = points[np.sort(np.random.default_rng(0).choice(len(points), limit, replace=False))]
    return points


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
    from scenecomplete.evaluation import observation_metrics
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
    far = far_piece_indices(distances)
    extents = [largest_extent(m) for m in meshes]
    oversize = [i for i, e in enumerate(extents) if e > OVERSIZE_EXTENT]
    record.update(
        piece_extent_m=extents,
        oversize_pieces=len(oversize),
        oversize_indices=[indices[i] for i in oversize],
        far_pieces=len(far),
        far_indices=[indices[i] for i in far],
    )

    closed = [i for i, m in enumerate(meshes) if _is_closed(m)]
    record["open_pieces"] = len(meshes) - len(closed)
    volumes = dict(free_space_violation=float("nan"), free_space_volume=float("nan"), recon_volume=0.0,
                   below_table_volume=float("nan"), below_table_fraction=float("nan"),
                   interpenetration_volume=float("nan"), surface_agreement_own_masks=float("nan"))
    if closed:
        by_index = {m.object_index: m for m in ordered}
        own_masks = np.stack([store.get_mask(by_index[indices[i]].mask) for i in closed])
        observed = observation_metrics(depth, K, own_masks, [meshes[i] for i in closed], plane,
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
    record.update(volumes)

    if truth.instance is not None:
        record["mask_agreement"] = instance_agreement(truth.instance, predicted)
    elif truth.foreground is not None:
        record["mask_agreement"] = foreground_agreement(truth.foreground, predicted)
    else:
        record["mask_agreement"] = None
    record["physics"] = {"pipeline": reconstruction_row(store, manifest)}
    record["metric_seconds"] = time.perf_counter() - started
    return FrameOutcome(
        record=_jsonable(record), rgb=np.asarray(frame.rgb), intrinsics=K, masks=predicted,
        mask_indices=[m.object_index for m in ordered], meshes=meshes, mesh_indices=indices,
    )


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
