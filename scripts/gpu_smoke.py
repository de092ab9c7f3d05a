"""GPU check of the `foundation` profile: seconds and peak GPU memory per stage, and quality figures.

Two parts, everything under ``--out`` (``report.md``, ``summary.json``, inputs, stores, reports):

1. **The whole profile** (:func:`run_profile`): its preflight, then 3 generated YCB scenes scored
   against their ground truth beside HullExtrude, and 3 real frames of ``../shared/realdata``
   scored on the observation; one row per stage of the step table with its computed calls,
   seconds and peak GPU memory (:func:`stage_costs`).
2. **Each backend once** (:func:`run_smoke`) on a small rendered tabletop: load s, run s, peak GPU
   GiB. Where a backend's weights are absent, a randomly initialised model of the real size
   (``scenecomplete.backends.foundation.stand_ins``) is loaded through the backend's ordinary
   loading code, so time and memory are the real architecture's. InstantMesh, Hunyuan3D-2 and
   FoundationPose need their code installed and are measured only where it is.

Usage::

    python scripts/gpu_smoke.py --out gpu-smoke                        # GPU machine, weights fetched
    python scripts/gpu_smoke.py --out gpu-smoke --profile foundation-offline
    python scripts/gpu_smoke.py --tiny --device cpu --out /tmp/smoke   # anywhere: tiny random models on CPU

``--tiny`` replaces the VLM, InstantMesh and FoundationPose (remote, or CUDA-only clones) by the
classical backends and checks the wiring and its cost, not quality. A backend that is not set up
is a row saying why; the exit status is 1 when a backend broke, a scene failed, or the
preflight found something missing (see docs/foundation.md).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import os
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from scenecomplete.backends.foundation.stand_ins import (  # noqa: F401 - re-exported: tests build their models here
    byte_level_clip_tokenizer,
    random_dinov2,
    random_grounding_dino,
    random_inpainting_pipeline,
    random_sam2,
)

log = logging.getLogger("gpu_smoke")

# ---------------------------------------------------------------------------- the scene


@dataclasses.dataclass(frozen=True)
class SmokeScene:
    """A rendered tabletop with two boxes, the red one (0) partly hidden by the blue one (1)."""

    frame: Any  # RGBDFrame
    masks: np.ndarray  # (2, H, W) visible
    amodal: np.ndarray  # (2, H, W)
    meshes: tuple  # object-frame trimeshes, metres
    poses: tuple  # (4, 4) camera-from-object
    table_plane: np.ndarray
    prompts: tuple[str, ...] = ("red box", "blue box")


def smoke_scene(tiny: bool) -> SmokeScene:
    """Render the scene at 640x480 (a D435's colour camera) or 128x96 for ``--tiny``."""
    import trimesh

    from scenecomplete.geometry.render import render_meshes
    from scenecomplete.geometry.transforms import look_at, rigid_inverse
    from scenecomplete.model import CameraIntrinsics, RGBDFrame

    width, height = (128, 96) if tiny else (640, 480)
    focal = 615.0 * width / 640
    camera = CameraIntrinsics(fx=focal, fy=focal, cx=(width - 1) / 2, cy=(height - 1) / 2, width=width, height=height)
    camera_from_world = rigid_inverse(look_at([0.0, -0.45, 0.45], [0.0, 0.0, 0.04]))
    table = trimesh.creation.box((1.5, 1.5, 0.02))
    table.visual.face_colors = (170, 150, 120, 255)
    red = trimesh.creation.box((0.08, 0.06, 0.12))
    red.visual.face_colors = (200, 40, 40, 255)
    blue = trimesh.creation.box((0.12, 0.04, 0.07))
    blue.visual.face_colors = (40, 80, 200, 255)

    def placed(x: float, y: float, z: float) -> np.ndarray:
        world = np.eye(4)
        world[:3, 3] = (x, y, z)
        return camera_from_world @ world

    poses = (placed(0.0, 0.03, 0.06), placed(0.03, -0.05, 0.035))
    render = render_meshes([table, red, blue], camera, [placed(0, 0, -0.01), *poses])
    masks = np.stack([render.instance == 1, render.instance == 2])
    amodal = np.stack([render_meshes([m], camera, [p]).mask for m, p in zip((red, blue), poses, strict=True)])
    depth = render.depth.astype(np.float32)
    normal = camera_from_world[:3, :3] @ np.array([0.0, 0.0, 1.0])
    plane = np.append(normal, -normal @ camera_from_world[:3, 3])
    frame = RGBDFrame("gpu-smoke", render.rgb, depth, camera)
    return SmokeScene(frame, masks, amodal, (red, blue), poses, plane)


def _generation_input(scene: SmokeScene, index: int = 0) -> Any:
    from scenecomplete.stages.contracts import AmodalView, GenerationInput, SceneContext
    from scenecomplete.stages.shared import bounding_box, lift_mask

    frame = scene.frame
    amodal_mask = scene.amodal[index]
    rgb = np.full_like(frame.rgb, 255)
    rgb[amodal_mask] = frame.rgb[amodal_mask]  # the occluded part shows the occluder's colour: fine here
    context = SceneContext(frame=frame, table_plane=scene.table_plane, masks=scene.masks)
    view = AmodalView(mask=amodal_mask, rgb=rgb, crop=bounding_box(amodal_mask))
    points = lift_mask(frame.depth, frame.intrinsics, scene.masks[index])
    return GenerationInput(object_index=index, context=context, amodal=view, points=points)


def view_agreement(shape: Any, amodal: Any, foreground_ratio: float = 0.85) -> float:
    """IoU of the generated mesh's silhouette in its default view with the input's silhouette,
    both cropped to their boxes and framed alike: a check, on real weights, that the default
    view's convention is right (a mirrored or side view of an asymmetric object scores low)."""
    import cv2

    from scenecomplete.backends.foundation.image_to_3d import object_image
    from scenecomplete.geometry.render import render_mesh
    from scenecomplete.stages.contracts import AmodalView

    render = render_mesh(shape.mesh, shape.view_intrinsics, shape.view_pose.as_matrix())
    if not render.mask.any():
        return 0.0
    size = 256
    seen = render.rgb.copy()
    seen[~render.mask] = 255
    framed_render = object_image(AmodalView(render.mask, seen, (0, 0, 1, 1)), size, foreground_ratio)[..., 3] > 127
    framed_input = object_image(amodal, size, foreground_ratio)[..., 3] > 127
    framed_render = cv2.resize(framed_render.astype(np.uint8), (size, size)).astype(bool)
    union = (framed_render | framed_input).sum()
    return float((framed_render & framed_input).sum() / union) if union else 0.0


# ---------------------------------------------------------------------------- measuring


@dataclasses.dataclass
class StageResult:
    """One row of the report."""

    stage: str
    backend: str
    weights: str = ""
    load_s: float | None = None
    run_s: float | None = None
    peak_gib: float | None = None
    held_after_release_gib: float | None = None
    status: str = "ok"
    note: str = ""

    @property
    def ran(self) -> bool:
        return self.status == "ok"


class _Gpu:
    """Peak-memory and synchronisation helpers that do nothing off CUDA."""

    def __init__(self, device: str) -> None:
        import torch

        self.torch = torch
        self.cuda = device.startswith("cuda") and torch.cuda.is_available()

    def reset(self) -> None:
        if self.cuda:
            self.torch.cuda.synchronize()
            self.torch.cuda.reset_peak_memory_stats()

    def sync(self) -> None:
        if self.cuda:
            self.torch.cuda.synchronize()

    def peak_gib(self) -> float | None:
        return self.torch.cuda.max_memory_allocated() / 2**30 if self.cuda else None

    def held_gib(self) -> float | None:
        return self.torch.cuda.memory_allocated() / 2**30 if self.cuda else None


def _weights(config_class: Any, field: str, builder: Callable[..., Path], scratch: Path, tiny: bool, half: bool) -> tuple[str, str]:
    """The configured weights folder for ``field``, else a random model of the real size."""
    from scenecomplete.errors import BackendUnavailable

    if not tiny:
        try:
            return str(config_class().weights_path(field)), "real"
        except BackendUnavailable:
            pass
    started = time.perf_counter()
    path = builder(scratch / field, tiny=tiny, half=half)
    log.info("wrote a random %s model for %s.%s in %.1f s", "tiny" if tiny else "full-size", config_class.__name__, field, time.perf_counter() - started)
    return str(path), "random tiny" if tiny else "random full-size"


def measure(
    stage: str,
    backend: str,
    device: str,
    make_config: Callable[[], tuple[Any, str]],
    load: Callable[[Any], Any],
    run: Callable[[Any], Any],
) -> StageResult:
    """Build, load and run one backend; time each part and read the GPU's peak memory."""
    from scenecomplete.backends.foundation import _common
    from scenecomplete.errors import BackendUnavailable, SceneCompleteError

    gpu = _Gpu(device)
    result = StageResult(stage, backend)
    try:
        config, result.weights = make_config()
        gpu.reset()
        started = time.perf_counter()
        built = config.build()
        load(built)
        gpu.sync()
        result.load_s = time.perf_counter() - started
        started = time.perf_counter()
        try:
            outcome = run(built)
            result.note = str(outcome)
        except SceneCompleteError as error:  # ran, but random weights give nothing to use
            result.note = f"no result: {type(error).__name__}: {error}"[:160]
        gpu.sync()
        result.run_s = time.perf_counter() - started
        result.peak_gib = gpu.peak_gib()
        releaser = getattr(built, "release", None)
        if callable(releaser):
            releaser()
        del built
        _common.empty_device_cache()
        result.held_after_release_gib = gpu.held_gib()
    except BackendUnavailable as error:
        result.status, result.note, result.weights = "unavailable", str(error), ""
    except Exception as error:  # noqa: BLE001 - a smoke test reports every failure and goes on
        result.status, result.note = "failed", f"{type(error).__name__}: {error}"
        log.debug("%s.%s failed:\n%s", stage, backend, traceback.format_exc())
    return result


def run_smoke(device: str, tiny: bool, only: set[str] | None = None, scratch: Path | None = None) -> list[StageResult]:
    """Run every foundation backend once on the smoke scene; one :class:`StageResult` each."""
    from scenecomplete.backends.foundation._common import resolve_device
    from scenecomplete.backends.foundation.dino_scale import Dinov2ScaleConfig
    from scenecomplete.backends.foundation.foundationpose import FoundationPoseConfig
    from scenecomplete.backends.foundation.grounded_sam import GroundedSam2Config
    from scenecomplete.backends.foundation.image_to_3d import (
        Hunyuan3DConfig,
        InstantMeshConfig,
    )
    from scenecomplete.backends.foundation.inpaint import (
        DiffusionInpaintConfig,
        load_pipeline,
    )
    from scenecomplete.model import ObjectPrompt, Pose
    from scenecomplete.stages.contracts import GeneratedShape, SceneContext

    device = resolve_device(device)
    half = device.startswith("cuda")
    scene = smoke_scene(tiny)
    request = _generation_input(scene)
    context = SceneContext(frame=scene.frame, table_plane=scene.table_plane, masks=scene.masks)
    with contextlib.ExitStack() as stack:
        if scratch is None:
            scratch = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="gpu-smoke-")))
        results = []

        def wanted(stage: str) -> bool:
            return only is None or stage in only

        if wanted("segment"):

            def segment_config() -> tuple[Any, str]:
                dino, kind = _weights(GroundedSam2Config, "grounding_dino_dir", random_grounding_dino, scratch, tiny, half)
                sam, kind2 = _weights(GroundedSam2Config, "sam2_dir", random_sam2, scratch, tiny, half)
                return GroundedSam2Config(grounding_dino_dir=dino, sam2_dir=sam, device=device), ", ".join(sorted({kind, kind2}))

            results.append(
                measure(
                    "segment", "grounded_sam2", device, segment_config, lambda b: b.models(),
                    lambda b: f"{len(b.segment(scene.frame, [ObjectPrompt(text=t) for t in scene.prompts]).segments)} segments",
                )
            )
        if wanted("inpaint"):

            def inpaint_config() -> tuple[Any, str]:
                model, kind = _weights(DiffusionInpaintConfig, "model_dir", random_inpainting_pipeline, scratch, tiny, half)
                extra = dict(resolution=32, steps=2) if tiny else {}
                return DiffusionInpaintConfig(model_dir=model, device=device, **extra), kind

            results.append(
                measure(
                    "inpaint", "diffusion", device, inpaint_config, lambda b: load_pipeline(b.config),
                    lambda b: f"amodal {int(b.inpaint(context, 0, seed=0).mask.sum())} px from visible {int(scene.masks[0].sum())} px",
                )
            )
        if wanted("scale"):

            def scale_config() -> tuple[Any, str]:
                path, kind = _weights(Dinov2ScaleConfig, "dinov2_dir", random_dinov2, scratch, tiny, half)
                extra = dict(resolution=56) if tiny else {}
                return Dinov2ScaleConfig(dinov2_dir=path, device=device, **extra), kind

            # The red box at 5x its size, seen from where the camera is: the true scale is 0.2.
            view = scene.poses[0].copy()
            view[:3, 3] *= 5.0
            shape = GeneratedShape(
                mesh=scene.meshes[0].copy().apply_scale(5.0), view_pose=Pose.from_matrix(view),
                view_intrinsics=scene.frame.intrinsics, metric=False,
            )
            results.append(
                measure("scale", "dinov2", device, scale_config, lambda b: b.model(), lambda b: f"scale {b.scale(request, shape):.3f} (true 0.200)")
            )
        if wanted("generate"):
            for config_class, name in ((InstantMeshConfig, "instantmesh"), (Hunyuan3DConfig, "hunyuan3d")):
                results.append(
                    measure(
                        "generate", name, device, lambda c=config_class: (c(device=device), "real"), lambda b: b.models(),
                        lambda b: _describe_shape(b.generate(request, seed=0), request.amodal),
                    )
                )
        if wanted("register"):
            initial = Pose.from_matrix(scene.poses[0])
            results.append(
                measure(
                    "register", "foundationpose", device, lambda: (FoundationPoseConfig(device=device), "real"),
                    lambda b: b.networks(),
                    lambda b: f"fitness {b.register(request, scene.meshes[0], initial).fitness:.2f}",
                )
            )
    return results


def _describe_shape(shape: Any, amodal: Any) -> str:
    return (
        f"{len(shape.mesh.faces)} faces, watertight {shape.mesh.is_watertight}, "
        f"default-view silhouette IoU {view_agreement(shape, amodal):.2f}"
    )


def markdown(results: list[StageResult], device: str, tiny: bool) -> str:
    """The report: one table row per backend, then the notes of the rows that did not run."""
    import platform

    import torch

    gpu = torch.cuda.get_device_name(0) if device.startswith("cuda") and torch.cuda.is_available() else "none"

    def number(value: float | None, digits: int = 2) -> str:
        return "—" if value is None else f"{value:.{digits}f}"

    lines = [
        f"GPU smoke test: device `{device}` ({gpu}), {'tiny' if tiny else 'full-size'} models, torch {torch.__version__}, "
        f"Python {platform.python_version()}",
        "",
        "| stage | backend | weights | load s | run s | peak GPU GiB | GPU GiB held after release | status | result |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        note = r.note if r.ran else "see below"
        lines.append(
            f"| {r.stage} | {r.backend} | {r.weights or '—'} | {number(r.load_s, 1)} | {number(r.run_s, 2)} | "
            f"{number(r.peak_gib)} | {number(r.held_after_release_gib)} | {r.status} | {note.replace('|', '/')} |"
        )
    skipped = [r for r in results if not r.ran]
    if skipped:
        lines += ["", "Not run:", ""]
        lines += [f"- `{r.stage}.{r.backend}` ({r.status}): {r.note}" for r in skipped]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------- the whole profile

REPO = Path(__file__).resolve().parents[1]
# The real frames are evaluation-only and never in the repository: beside the checkout, or where
# SCENECOMPLETE_REALDATA points (as for the tests).
REALDATA = Path(os.environ.get("SCENECOMPLETE_REALDATA", REPO.parent / "shared" / "realdata"))


@dataclasses.dataclass
class StageCost:
    """What one stage's computed steps cost over the whole run."""

    backend: str
    calls: int = 0
    seconds: float = 0.0
    peak_gib: float | None = None


@contextlib.contextmanager
def stage_costs(device: str) -> Iterator[dict[str, StageCost]]:
    """Seconds and peak GPU memory of every computed step, by stage, while the block runs.

    Wraps the steps' one caching core (``steps.run_cached``) around its computation, so stored
    results cost nothing and model loading counts in the first call. Steps must run one at a time
    (``workers=1``) for the peaks to be one stage's.
    """
    from scenecomplete.pipeline import steps

    gpu = _Gpu(device)
    costs: dict[str, StageCost] = {}
    original = steps.run_cached

    def measured(store: Any, config: Any, args: Any, result_type: Any, compute: Any, budget: Any) -> Any:
        def timed(digest: str, key: Any) -> Any:
            gpu.reset()
            started = time.perf_counter()
            try:
                return compute(digest, key)
            finally:
                gpu.sync()
                cost = costs.setdefault(config.stage, StageCost(config.name))
                cost.calls += 1
                cost.seconds += time.perf_counter() - started
                if gpu.peak_gib() is not None:
                    cost.peak_gib = max(cost.peak_gib or 0.0, gpu.peak_gib())

        return original(store, config, args, result_type, timed, budget)

    steps.run_cached = measured
    try:
        yield costs
    finally:
        steps.run_cached = original


TINY_CHEAP = {  # the CPU-only stages' cheapest settings, where the stage's backend has them
    "register": {"global_starts": 0, "table_turns": 1, "principal_flips": False},
    "simulate": {"decomposition": "convex_hull", "settle_s": 0.2},
}


def tiny_overrides(weights: Path) -> dict[str, Any]:
    """The foundation profile on CPU with tiny random models; the stages whose models need a code
    clone and CUDA (InstantMesh, FoundationPose) and the remote VLM run their classical backends,
    and the CPU-only stages their cheapest settings: a check of the wiring and its cost, in minutes."""
    from scenecomplete.pipeline.config import load_pipeline_config

    overrides: dict[str, Any] = {
        "enumerate.backend": "classical",
        "generate.backend": "classical",
        "register.backend": "classical",
        "segment.grounding_dino_dir": str(random_grounding_dino(weights / "grounding-dino", tiny=True)),
        "segment.sam2_dir": str(random_sam2(weights / "sam2", tiny=True)),
        "segment.device": "cpu",
        "segment.max_detections": 1,
        "inpaint.model_dir": str(random_inpainting_pipeline(weights / "sd-inpainting", tiny=True)),
        "inpaint.device": "cpu",
        "inpaint.resolution": 32,
        "inpaint.steps": 2,
        "scale.dinov2_dir": str(random_dinov2(weights / "dinov2", tiny=True)),
        "scale.device": "cpu",
        "scale.resolution": 56,
    }
    pipeline = load_pipeline_config("foundation", overrides=overrides)
    for stage, cheap in TINY_CHEAP.items():
        fields = type(pipeline.stage(stage)).model_fields if stage in pipeline.stages else {}
        overrides.update({f"{stage}.{name}": value for name, value in cheap.items() if name in fields})
    return overrides


def run_profile(out: Path, args: argparse.Namespace, device: str) -> dict[str, Any]:
    """The whole profile on ``args.scenes`` generated scenes and ``args.real`` real frames, under ``out``."""
    from scenecomplete.benchmark.realdata import run_real_benchmark
    from scenecomplete.benchmark.run import ensure_default_set, run_benchmark
    from scenecomplete.benchmark.scenes import DEFAULT_SEEDS
    from scenecomplete.evaluation import MetricsConfig
    from scenecomplete.pipeline.config import load_pipeline_config
    from scenecomplete.pipeline.doctor import preflight

    overrides = tiny_overrides(out / "tiny-weights") if args.tiny else {}
    preflight(load_pipeline_config(args.profile, seeds=args.seeds, overrides=overrides))
    summary: dict[str, Any] = {"profile": args.profile, "seeds": args.seeds, "tiny": args.tiny, "overrides": overrides}
    with stage_costs(device) as costs:
        if args.scenes:
            started = time.perf_counter()
            generated = ensure_default_set(out / "input" / "generated", seeds=DEFAULT_SEEDS[: args.scenes])
            summary["generation_s"] = time.perf_counter() - started
            # --tiny: the pipeline alone, scored on fewer samples (random models' figures only show the scoring runs).
            fewer = MetricsConfig(n_volume_samples=100_000, n_object_volume_samples=10_000, n_surface_points=512)
            methods, metrics = (["pipeline"], fewer) if args.tiny else (["pipeline", "hull_extrude"], None)
            summary["generated"] = run_benchmark(
                out / "generated", dataset_url=str(generated), methods=methods, profile=args.profile,
                seeds=args.seeds, limit=args.scenes, overrides=overrides, workers=1, metrics=metrics,
            )
        if args.real and Path(args.realdata).is_dir():
            summary["real"] = run_real_benchmark(
                out / "real", str(args.realdata), profile=args.profile, seeds=args.seeds, limit=args.real,
                overrides=overrides, workers=1,
            )
        elif args.real:
            summary["real_skipped"] = f"no real frames at {args.realdata}"
    summary["stages"] = {stage: dataclasses.asdict(cost) for stage, cost in costs.items()}
    return summary


def profile_markdown(summary: dict[str, Any]) -> str:
    """Seconds and peak GPU memory per stage, then the quality figures of both sets."""
    lines = [f"## The {summary['profile']} profile, {summary['seeds']} seed(s)" + (" (tiny random models, CPU)" if summary["tiny"] else ""),
             "", "| stage | backend | computed calls | seconds | s per call | peak GPU GiB |", "|---|---|---|---|---|---|"]
    for stage, cost in summary["stages"].items():
        peak = "—" if cost["peak_gib"] is None else f"{cost['peak_gib']:.2f}"
        lines.append(f"| {stage} | {cost['backend']} | {cost['calls']} | {cost['seconds']:.1f} | "
                     f"{cost['seconds'] / max(cost['calls'], 1):.2f} | {peak} |")
    generated = summary.get("generated")
    if generated:
        lines += ["", f"Generated scenes: {generated['scenes']} (report: generated/report.md)", "",
                  "| method | MIoU | CD x1e4 | MMD-EMD x1e2 | GC % |", "|---|---|---|---|---|"]
        for name, row in generated["methods"].items():
            lines.append(f"| {name} | {row['miou']:.3f} | {row['cd'] * 1e4:.2f} | {row['mmd_emd'] * 1e2:.2f} | {row['gc']:.1f} |")
        lines += [f"- scene {scene} failed: {reason}" for scene, reason in generated["failed"].items()]
    real = summary.get("real")
    if real:
        row = real["overall"]
        lines += ["", f"Real frames: {real['frames']} (report: real/report.md)", "",
                  "| frames | failed | table found | count ok | coverage | free-space | oversize | far |", "|---|---|---|---|---|---|---|---|",
                  f"| {row['frames']} | {row['failed']} | {row['table_found_fraction']:.2f} | {row['count_ok_fraction']:.2f} | "
                  f"{row['coverage']:.3f} | {row['free_space_violation']:.4f} | {row['oversize_pieces']} | {row['far_pieces']} |"]
    if summary.get("real_skipped"):
        lines += ["", f"Real frames: skipped ({summary['real_skipped']})"]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="The foundation profile on a few scenes: seconds and GPU memory per stage, quality.")
    parser.add_argument("--out", default="gpu-smoke", help="Output folder: report.md, summary.json and every result under it.")
    parser.add_argument("--device", default="auto", help="auto (CUDA if present), cpu, cuda, cuda:N")
    parser.add_argument("--tiny", action="store_true", help="Tiny random models on CPU (checks the wiring in under 2 minutes).")
    parser.add_argument("--profile", default="foundation", help="Profile of the whole-pipeline part (foundation, foundation-offline).")
    parser.add_argument("--seeds", type=int, default=1, help="Hypotheses per object in the whole-pipeline part.")
    parser.add_argument("--scenes", type=int, default=3, help="Generated scenes (0: none).")
    parser.add_argument("--real", type=int, default=3, help="Real frames (0: none).")
    parser.add_argument("--realdata", default=str(REALDATA), help="Folder of real frames (upstream layout).")
    parser.add_argument("--only", nargs="*", default=None, help="Backends part: only these stages (segment inpaint scale generate register).")
    parser.add_argument("--skip-pipeline", action="store_true", help="Only the per-backend part.")
    parser.add_argument("--verbose", action="store_true", help="Log model loading and failures' tracebacks.")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING, format="%(name)s: %(message)s")
    from scenecomplete.backends.foundation._common import resolve_device
    from scenecomplete.errors import SceneCompleteError

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    device = resolve_device(args.device)
    started = time.perf_counter()
    results = run_smoke(device, args.tiny, set(args.only) if args.only else None, scratch=out / "backend-models")
    report = markdown(results, device, args.tiny)
    failed = any(r.status == "failed" for r in results)  # a backend that is not set up is reported, not an error
    if not args.skip_pipeline:
        try:
            summary = run_profile(out, args, device)
        except SceneCompleteError as error:  # the preflight's list, or a set that could not be built
            report += f"\n## The {args.profile} profile: not run\n\n{error}\n"
            failed = True
        else:
            (out / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
            report = profile_markdown(summary) + "\n## Each backend once\n\n" + report
            failed |= bool(summary.get("generated", {}).get("failed")) or bool(summary.get("real", {}).get("overall", {}).get("failed"))
    report += f"\nTotal {time.perf_counter() - started:.1f} s; everything is under {out}/.\n"
    print(report)
    (out / "report.md").write_text(report)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
