"""The ``scenecomplete`` command line."""

from __future__ import annotations

import functools
import io
import logging
import os
from collections.abc import Callable
from typing import Annotated, Any, Optional

import numpy as np
import typer
from rich.console import Console
from rich.table import Table
from typer.exceptions import TyperException

from scenecomplete.errors import InputError, SceneCompleteError

app = typer.Typer(
    name="scenecomplete",
    help=(
        "Single-view 3D scene completion for robot manipulation.\n\n"
        "From one RGB-D frame of a tabletop, reconstruct a closed mesh and a 6-DoF pose for every "
        "object. Inputs: an upstream SceneComplete folder (rgb.png, depth.png, cam_K.txt), a "
        "GraspNet-1B root or a BOP dataset, as a local path or an fsspec URL."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
# No markup: messages carry paths and file contents ("[/red]" in a cam_K.txt), printed as they are.
console = Console(stderr=True, markup=False, highlight=False)
DEFAULT_WORKERS = min(4, os.cpu_count() or 1)
stdout = Console(markup=False, highlight=False)

EXIT_FAILED_SCENES = 1
EXIT_ERROR = 2
EXIT_INTERRUPTED = 130  # 128 + SIGINT, as a shell reports a Ctrl-C
_debug = False


@app.callback()
def _root(
    debug: Annotated[bool, typer.Option("--debug", help="Show the traceback of an internal error.")] = False,
) -> None:
    """Single-view 3D scene completion for robot manipulation (see --help of each command)."""
    global _debug
    _debug = debug


def _say(text: str, style: str | None = None, out: Console | None = None) -> None:
    """One line, never wrapped (a terminal's width must not split a message a script greps)."""
    (out or console).print(text, style=style, soft_wrap=True)


def _fail(error: BaseException) -> None:
    from scenecomplete.pipeline.dataset import one_line

    _say(f"error: {one_line(_error_text(error))}", "bold red")
    raise typer.Exit(code=EXIT_ERROR)


def _error_text(error: BaseException) -> str:
    if isinstance(error, SceneCompleteError):
        return str(error)
    if isinstance(error, OSError) and error.strerror:
        # "[Errno 20] Not a directory: '/out/x'" -> "/out/x: Not a directory"
        return f"{error.filename}: {error.strerror}" if error.filename else error.strerror
    return f"internal error: {type(error).__name__}: {error} (rerun with --debug for the traceback)"


def _one_line_errors(command: Callable[..., Any]) -> Callable[..., Any]:
    """Every error a command meets ends it with one line and exit code 2, Ctrl-C with 130."""

    @functools.wraps(command)
    def run(*args: Any, **kwargs: Any) -> Any:
        try:
            return command(*args, **kwargs)
        except (typer.Exit, typer.Abort, TyperException):
            raise  # typer's own: usage errors and exit codes
        except KeyboardInterrupt as interrupt:
            # A dataset loop's interrupt says what it kept; a bare one has nothing to report.
            _say(str(interrupt) or "interrupted", "bold red")
            raise typer.Exit(code=EXIT_INTERRUPTED) from None
        except Exception as error:  # noqa: BLE001 - the one place a command's error becomes a message
            if _debug and not isinstance(error, SceneCompleteError):
                raise
            _fail(error)

    return run


@app.command()
@_one_line_errors
def inspect(
    path: Annotated[str, typer.Argument(help="Dataset root, scene folder, or fsspec URL.")],
    layout: Annotated[Optional[str], typer.Option(help="Reader to use (upstream, graspnet, bop); detected if omitted.")] = None,
    limit: Annotated[int, typer.Option(help="Describe at most this many frames.")] = 5,
) -> None:
    """Read an input with the matching reader and print what it holds.

    For each frame: image size, valid-depth fraction and range, intrinsics, and the ground-truth
    objects where the format has them.
    """
    from scenecomplete.datasets import open_dataset

    reader = open_dataset(path, layout)
    scene_ids = reader.scene_ids()
    _say(f"{path}: {reader.name} layout, {len(scene_ids)} frame(s)", "bold", stdout)
    for scene_id in scene_ids[:limit]:
        _describe(reader.read(scene_id))
    if len(scene_ids) > limit:
        _say(f"... and {len(scene_ids) - limit} more (use --limit)", out=stdout)


def _parse_overrides(values: list[str]) -> dict[str, object]:
    import yaml

    overrides: dict[str, object] = {}
    for item in values:
        key, sep, raw = item.partition("=")
        if not sep:
            raise typer.BadParameter(f"--set takes key=value (a dotted key at any depth: segment.duplicate_iou=0.4), got {item!r}")
        overrides[key.strip()] = yaml.safe_load(raw)
    return overrides


@app.command()
@_one_line_errors
def run(
    input: Annotated[str, typer.Argument(help="A frame folder or dataset (any reader's layout), path or URL.")],
    out: Annotated[str, typer.Option("--out", help="Where results go: a path, file://, s3://bucket/prefix, ...")],
    profile: Annotated[str, typer.Option(help="Backend profile: classical (CPU, default), foundation (GPU), foundation-offline (GPU, no VLM).")] = "classical",
    seeds: Annotated[Optional[int], typer.Option(
        min=1, help="Hypotheses per object (seeds of inpaint and generate); default: the --config file's, else 4.")] = None,
    scene: Annotated[Optional[list[str]], typer.Option(help="Only these scene ids (repeatable).")] = None,
    layout: Annotated[Optional[str], typer.Option(help="Reader to use; detected if omitted.")] = None,
    config: Annotated[Optional[str], typer.Option(help="YAML file of per-stage backend settings.")] = None,
    set_: Annotated[Optional[list[str]], typer.Option(
        "--set", help="Override one setting by its dotted key at any depth: segment.duplicate_iou=0.4, analysis.colour_merge=12, frame_budget_s=600 (docs/configuration.md)."
    )] = None,
    workers: Annotated[int, typer.Option(min=1, help="Threads overlapping a scene's objects and seeds.")] = DEFAULT_WORKERS,
    shard: Annotated[Optional[str], typer.Option(
        help="'i/N': only part i of N of the scenes (by a hash of the scene id), so N processes or machines split INPUT with no scene done twice.")] = None,
    samples: Annotated[Optional[int], typer.Option(
        min=1, max=64, help="Also draw N complete scenes (samples/<k>/scene.glb, samples.json, per-object uncertainty); "
        "without --seeds, max(N, 4) hypotheses per object. Top-1 stays scene.glb.")] = None,
) -> None:
    """Reconstruct every frame of INPUT in this process (no Prefect server needed).

    Each scene's result is OUT/scenes/<scene_id>/manifest.json (written last), which names its
    files under OUT/scenes/<scene_id>/v/<version>/: scene.glb, objects/*.ply, poses.json and
    preview.png (see docs/storage.md), and with --samples N the drawn scenes and their uncertainty
    (docs/samples.md); each scene's line says where its scene.glb is. A scene
    that fails for any reason (a bad file, frame_budget_s (default 300 s) or max_objects
    (default 40) exceeded, an internal error) gets a failed manifest there saying in which
    stage, object and seed, and why; the others go on. OUT/runs/run-<time>.json lists every
    scene's outcome, and .log beside it holds the run's log with any traceback. Exit code: 0 all
    scenes done, 1 some failed, 2 an error stopped the run, 130 interrupted (Ctrl-C).
    """
    from scenecomplete.datasets import open_dataset
    from scenecomplete.pipeline.dataset import Shard
    from scenecomplete.pipeline.executor import failing_as
    from scenecomplete.pipeline.runner import reconstruct_frame
    from scenecomplete.validation import check_scene_id

    if samples is not None:
        seeds = seeds if seeds is not None else max(samples, 4)
        set_ = [*(set_ or []), f"select.samples={samples}"]
    pipeline = _pipeline_config(profile, seeds, set_, config)
    for wanted in scene or []:
        check_scene_id(wanted, "--scene")
    reader = open_dataset(input, layout, limits=pipeline.ingest.limits)
    scene_ids = Shard.parse(shard).select(_chosen_scenes(input, reader, scene))
    _preflight(pipeline)
    store = _open_out(out)

    def reconstruct(scene_id: str):
        with failing_as("read"):
            frame = reader.read(scene_id).frame
        return reconstruct_frame(frame, pipeline, store, workers=workers)

    done, log_uri = _reconstruct_scenes(scene_ids, reconstruct, store, pipeline)
    if done.failed:
        _report_failed(store, done, len(scene_ids), log_uri)
        raise typer.Exit(code=EXIT_FAILED_SCENES)


def _reconstruct_scenes(scene_ids: list[str], reconstruct, store, pipeline):
    """Every scene through the library's dataset loop, one line each as it ends, under a progress
    bar; ``(the run, where its log went)``. Ctrl-C writes what was done and exits 130."""
    from rich.progress import Progress

    from scenecomplete.pipeline.dataset import (
        DatasetInterrupted,
        SceneResult,
        failure_line,
        in_process,
        run_scenes,
        store_recorder,
    )

    with _RunLog() as log_text, Progress(console=console, transient=True) as progress:
        bar = progress.add_task("reconstructing", total=len(scene_ids))

        def report(result: SceneResult) -> None:
            if result.failure is not None:
                _say(failure_line(result.scene_id, result.failure), "red")
            else:
                manifest = result.manifest
                assert manifest is not None  # a scene that did not fail returned its manifest
                note = f" — {manifest.message}" if manifest.message else ""
                glb = manifest.files.get("scene_glb")
                where = store.uri(glb.key) if glb is not None else store.uri(store.scene_prefix(result.scene_id))
                _say(f"{result.scene_id}: {manifest.status.value}, {len(manifest.objects)} object(s) → {where}{note}",
                     out=stdout)
            progress.advance(bar)

        try:
            done = run_scenes(in_process(scene_ids, reconstruct), store_recorder(store, pipeline),
                              scene_ids=scene_ids, on_result=report)
        except DatasetInterrupted as interrupted:
            progress.stop()
            _say(interrupted.message(), "bold red")
            _write_log(store, interrupted.run, log_text)
            raise typer.Exit(code=EXIT_INTERRUPTED) from None
    return done, _write_log(store, done, log_text)


def _chosen_scenes(input: str, reader, scene: Optional[list[str]]) -> list[str]:
    """The dataset's scene ids, or the ``--scene`` ones; a mistyped id is the command's error, not
    a failed scene (which would get a manifest)."""
    scene_ids = reader.scene_ids()
    if not scene:
        return scene_ids
    unknown = [s for s in scene if s not in set(scene_ids)]
    if unknown:
        raise InputError(input, f"no scene {', '.join(map(repr, unknown))} in this {reader.name} dataset "
                                f"({len(scene_ids)} scene(s); `scenecomplete inspect` lists them)")
    return list(scene)


def _report_failed(store, done, total: int, log_uri: str) -> None:
    unrecorded = [r.scene_id for r in done.failed if not r.record]
    _say(f"{len(done.failed)} of {total} scene(s) failed; each has a failed manifest at "
         f"{store.uri('scenes')}/<scene>/manifest.json"
         + (f" (except {', '.join(unrecorded)}, which kept an earlier good result)" if unrecorded else "")
         + f"; this run's log: {log_uri}", "red")


def _preflight(pipeline) -> None:
    """Check every stage's packages, weights, device and endpoint once, before the first scene:
    anything missing ends the command at once with the list (``scenecomplete doctor`` shows all)."""
    from scenecomplete.pipeline.doctor import PreflightFailed, preflight

    try:
        preflight(pipeline)
    except PreflightFailed as failed:
        _say(f"error: {failed.headline()}:", "bold red")
        for problem in failed.problems:
            _say(f"  - {problem}", "red")
        raise typer.Exit(code=EXIT_ERROR) from None


def _pipeline_config(profile: str, seeds: Optional[int], settings: Optional[list[str]], config_file: Optional[str]):
    """The pipeline of the command's options; a value of the wrong type is a configuration error."""
    from scenecomplete.errors import ConfigError
    from scenecomplete.pipeline.config import load_pipeline_config

    try:
        return load_pipeline_config(profile, seeds=seeds, overrides=_parse_overrides(settings or []), config_file=config_file)
    except SceneCompleteError:
        raise
    except (ValueError, TypeError) as error:  # "seeds: many" in a YAML file reaches int() as it is
        where = f" in {config_file}" if config_file else ""
        raise ConfigError(f"invalid pipeline configuration{where}: {error}") from error


def _open_out(out: str):
    """The store at ``--out``; a local path that is a file is named as such, not as "File exists"."""
    from pathlib import Path

    from scenecomplete.storage import ArtifactStore

    local = out.removeprefix("file://")
    if "://" not in local and Path(local).exists() and not Path(local).is_dir():
        raise InputError(out, "--out is a file; it must be a folder or a storage URL")
    try:
        return ArtifactStore(out)
    except ValueError as error:  # fsspec's "Protocol not known: ..."
        raise InputError(out, f"cannot open --out: {error}") from error


class _RunLog:
    """The library's log of one run, at debug level (tracebacks included), kept for OUT/runs/.

    The console shows one line per scene instead, so the library's records stop here rather
    than reaching Python's last-resort handler, which would print them a second time.
    """

    def __enter__(self) -> io.StringIO:
        self.text = io.StringIO()
        self.handler = logging.StreamHandler(self.text)
        self.handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        self.logger = logging.getLogger("scenecomplete")
        self.saved = (self.logger.level, self.logger.propagate)
        self.logger.addHandler(self.handler)
        self.logger.setLevel(logging.DEBUG)
        self.logger.propagate = False
        return self.text

    def __exit__(self, *exc: object) -> None:
        self.logger.removeHandler(self.handler)
        self.logger.setLevel(self.saved[0])
        self.logger.propagate = self.saved[1]


def _write_log(store, run, log_text: io.StringIO) -> str:
    """OUT/runs/run-<time>.json and .log; a store that cannot take them costs the log, not the run's exit code."""
    from scenecomplete.pipeline.dataset import write_run_log

    try:
        return write_run_log(store, run, "run", log=log_text.getvalue())
    except Exception as error:  # noqa: BLE001 - the scenes' own records are already written
        _say(f"warning: could not write the run log under {store.url}: {_error_text(error)}", "yellow")
        return "(not written)"


@app.command()
@_one_line_errors
def doctor(
    profile: Annotated[str, typer.Option(help="Backend profile to check: classical, foundation, foundation-offline.")] = "classical",
    config: Annotated[Optional[str], typer.Option(help="YAML file of per-stage backend settings (as for run).")] = None,
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="Override one setting by its dotted key (as for run).")] = None,
) -> None:
    """Check what the pipeline needs on this machine, one row per stage of the profile.

    For each stage's backend: its packages (importable? version), its weights (found? where?
    content digest), its device (CUDA? free memory against what the backend needs) and, for the
    VLM, its server (one request for the model list, 5 s at most: reachable? authorised? serving
    the model?). Exit code 0 when everything is there, 1 when something is missing (each listed
    with what to do), 2 when the configuration itself is wrong.
    """
    from scenecomplete.pipeline.doctor import diagnose, problems
    from scenecomplete.stages.checks import ASPECTS

    pipeline = _pipeline_config(profile, None, set_, config)
    diagnoses = diagnose(pipeline)
    table = Table(title=f"{pipeline.profile} pipeline on this machine")
    for column in ("stage", "backend", *ASPECTS):
        table.add_column(column, overflow="fold")
    for row in diagnoses:
        table.add_row(row.stage, row.backend, *(row.cell(aspect) for aspect in ASPECTS))
    stdout.print(table)
    missing = problems(diagnoses)
    if not missing:
        _say(f"everything the {pipeline.profile} pipeline needs is here", out=stdout)
        return
    _say(f"{len(missing)} thing(s) missing; what to do:", "bold red", stdout)
    for problem in missing:
        _say(f"- {problem}", out=stdout)
    if any(not check.ok for row in diagnoses for check in row.checks if check.aspect == "weights"):
        _say(f"every checkpoint at once: scenecomplete models fetch --profile {profile} --dir DIR, then "
             "export SCENECOMPLETE_WEIGHTS_DIR=DIR (docs/foundation.md)", out=stdout)
    raise typer.Exit(code=EXIT_FAILED_SCENES)


models_app = typer.Typer(help="The checkpoints of a profile: fetch them into one weights folder.", no_args_is_help=True)
app.add_typer(models_app, name="models")


@models_app.command("fetch")
@_one_line_errors
def models_fetch(
    profile: Annotated[str, typer.Option(help="Profile whose checkpoints to fetch.")] = "foundation",
    dir: Annotated[Optional[str], typer.Option("--dir", help="Weights folder (default: $SCENECOMPLETE_WEIGHTS_DIR, else ./weights).")] = None,
    from_: Annotated[Optional[str], typer.Option("--from", help="Copy from this mirror (a folder an earlier fetch wrote) instead of the hub.")] = None,
    endpoint: Annotated[Optional[str], typer.Option(help="Hub URL (default: $HF_ENDPOINT, else https://huggingface.co).")] = None,
    lock: Annotated[Optional[str], typer.Option(help="A scenecomplete-models.json from another fetch: the same commits and digests.")] = None,
    config: Annotated[Optional[str], typer.Option(help="YAML file of per-stage backend settings (as for run).")] = None,
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="Override one setting by its dotted key (as for run).")] = None,
) -> None:
    """Download every checkpoint the profile's backends read, at pinned revisions, checked against digests.

    Files go to DIR/<model folder>/ (the $SCENECOMPLETE_WEIGHTS_DIR layout); an interrupted fetch
    resumes where it stopped; a file whose digest does not match is deleted and named. DIR/
    scenecomplete-models.json records each model's commit and every file's SHA-256 (pass it as
    --lock elsewhere for the same files). What is not on a hub (code clones, weights behind the
    authors' links) is printed as commands to run. See docs/foundation.md.
    """
    from pathlib import Path

    from scenecomplete.pipeline.fetch import LOCK_NAME, fetch_models

    pipeline = _pipeline_config(profile, None, set_, config)
    target = Path(dir or os.environ.get("SCENECOMPLETE_WEIGHTS_DIR") or "weights")
    report = fetch_models(pipeline, target, endpoint=endpoint, mirror=from_, lock=lock,
                          token=os.environ.get("HF_TOKEN"), say=lambda line: _say(line, out=stdout))
    _say(f"{len(report.downloaded)} file(s) fetched, {len(report.present)} already there, in {len(report.fetched)} "
         f"model folder(s); their commits and digests: {target / LOCK_NAME}", "bold", stdout)
    for step in report.manual:
        _say(f"{step.stage}.{step.backend} is not fetched as weights; run:", "bold", stdout)
        for command in step.commands:
            _say(f"  {command}", out=stdout)
    _say(f"then: export SCENECOMPLETE_WEIGHTS_DIR={target.resolve()}  and check with: scenecomplete doctor --profile {profile}",
         out=stdout)


@app.command()
@_one_line_errors
def benchmark(
    out: Annotated[str, typer.Option("--out", help="Folder for the report, JSON and plots.")] = "benchmark-results",
    dataset: Annotated[Optional[str], typer.Option(help="A BOP or GraspNet-1B root, or upstream-layout real frames; default: the 20 generated scenes.")] = None,
    method: Annotated[Optional[list[str]], typer.Option(help="partial, partial_hull, hull_extrude, oracle, pipeline (repeatable).")] = None,
    profile: Annotated[str, typer.Option(help="Profile of the pipeline method.")] = "classical",
    seeds: Annotated[int, typer.Option(help="Hypotheses per object for the pipeline method.")] = 4,
    limit: Annotated[Optional[int], typer.Option(help="Only the first N scenes.")] = None,
    workers: Annotated[int, typer.Option(min=1, help="Threads overlapping a scene's objects and seeds.")] = DEFAULT_WORKERS,
    split: Annotated[str, typer.Option(help="Generated set without --dataset: test (20 scenes) or dev (40, for tuning).")] = "test",
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="Override one pipeline setting by its dotted key: analysis.colour_merge=12.")] = None,
    appearance: Annotated[str, typer.Option(help="Generated set's objects: flat (one colour each) or printed (labels, text, caps).")] = "flat",
    camera: Annotated[str, typer.Option(help="Generated set's views: oblique, or varied (also top-down and table-edge views with the floor).")] = "oblique",
) -> None:
    """Score methods on a benchmark set: MIoU, CD, MMD-EMD, GC, per object and per category.

    Writes OUT/report.md (the paper's table and the ratios to PartialDecomp), summary.json,
    scenes/*.json, plots and previews/. The generated sets are built once under the user cache;
    tune on ``--split dev`` and report ``--split test``. ``--appearance printed`` and
    ``--camera varied`` build (and cache under their own names) sets that look more like real
    frames; see docs/benchmark.md.

    A --dataset in the upstream layout (real frames, no ground-truth meshes) runs the real-data
    benchmark instead: the pipeline only, scored against each frame's own depth (pieces against
    counted objects, coverage, free-space violation, oversize and far pieces, masks where gt/
    has them), with OUT/contact/<id>.png and OUT/contact_sheet.png; see docs/realdata.md.
    """
    from pathlib import Path

    from rich.progress import Progress

    from scenecomplete.benchmark.run import SPLITS, run_benchmark

    if split not in SPLITS:
        raise typer.BadParameter(f"--split must be one of {', '.join(SPLITS)}, got {split!r}")
    from scenecomplete.benchmark.scenes import APPEARANCES, CAMERAS

    if appearance not in APPEARANCES:
        raise typer.BadParameter(f"--appearance must be one of {', '.join(APPEARANCES)}, got {appearance!r}")
    if camera not in CAMERAS:
        raise typer.BadParameter(f"--camera must be one of {', '.join(CAMERAS)}, got {camera!r}")
    if dataset is not None and (appearance, camera) != ("flat", "oblique"):
        raise typer.BadParameter("--appearance and --camera choose a generated set; they do not apply to --dataset")
    if "pipeline" in (method or ["pipeline"]):
        _preflight(_pipeline_config(profile, seeds, set_, None))  # once, before the first scene
    if dataset is not None and _is_real(dataset):
        if method and set(method) != {"pipeline"}:
            raise typer.BadParameter(
                f"{dataset} has no ground-truth meshes: only --method pipeline can be scored there, got {', '.join(method)}"
            )
        _benchmark_real(Path(out), dataset, profile, seeds, limit, workers, _parse_overrides(set_ or []))
        return
    methods = method or ["partial", "partial_hull", "hull_extrude", "oracle", "pipeline"]
    with Progress(console=console, transient=True) as progress:
        bar = progress.add_task("benchmark", total=limit)

        def advance(scene_id: str) -> None:
            progress.update(bar, description=f"scene {scene_id}", advance=1)

        summary = run_benchmark(Path(out), dataset_url=dataset, methods=methods, profile=profile, seeds=seeds,
                                limit=limit, progress=advance, workers=workers, split=split,
                                overrides=_parse_overrides(set_ or []), appearance=appearance, camera=camera)
    for scene_id, reason in summary["failed"].items():
        _say(f"scene {scene_id} failed: {reason}", "red")
    out_table = Table(title=f"{summary['scenes']} scene(s) — {out}/report.md")
    for column in ("method", "MIoU", "CD x1e4", "MMD-EMD x1e2", "GC %"):
        out_table.add_column(column)
    for name, row in summary["methods"].items():
        out_table.add_row(name, f"{row['miou']:.3f}", f"{row['cd'] * 1e4:.2f}", f"{row['mmd_emd'] * 1e2:.2f}", f"{row['gc']:.1f}")
    stdout.print(out_table)
    if summary["failed"]:
        _say(f"{len(summary['failed'])} scene(s) failed and are left out of the means; their records: "
             f"{out}/scenes/<scene>.json", "red")
        raise typer.Exit(code=EXIT_FAILED_SCENES)


def _is_real(dataset: str) -> bool:
    from scenecomplete.benchmark.realdata import is_real_dataset

    return is_real_dataset(dataset)


def _benchmark_real(out, dataset: str, profile: str, seeds: int, limit: Optional[int], workers: int,
                    overrides: dict[str, object]) -> None:
    from rich.progress import Progress

    from scenecomplete.benchmark.realdata import run_real_benchmark

    with Progress(console=console) as progress:
        bar = progress.add_task("real frames", total=limit)

        def advance(scene_id: str) -> None:
            progress.update(bar, description=f"frame {scene_id}", advance=1)

        summary = run_real_benchmark(out, dataset, profile=profile, seeds=seeds, limit=limit, workers=workers,
                                     overrides=overrides, progress=advance)
    table = Table(title=f"{summary['frames']} real frame(s) — {out}/report.md")
    for column in ("source", "frames", "failed", "table", "count ok", "coverage", "free-space", "oversize", "far", "CPU s/obj"):
        table.add_column(column)
    rows = [*summary["per_source"].items(), ("all", summary["overall"])]
    for source, row in rows:
        table.add_row(source, str(row["frames"]), str(row["failed"]), f"{row['table_found_fraction']:.2f}",
                      f"{row['count_ok_fraction']:.2f}", f"{row['coverage']:.3f}", f"{row['free_space_violation']:.4f}",
                      str(row["oversize_pieces"]), str(row["far_pieces"]), f"{row['cpu_seconds_per_object']:.2f}")
    stdout.print(table)
    failed = [bar for bar in summary["bars"].values() if not bar["pass"]]
    stdout.print(f"bars: {len(summary['bars']) - len(failed)} of {len(summary['bars'])} met"
                 + ("" if not failed else " — not met: " + "; ".join(b["wording"] for b in failed)))


@app.command()
@_one_line_errors
def demo(
    out: Annotated[str, typer.Option("--out", help="Folder for the demo's input and results.")] = "demo-output",
    seed: Annotated[int, typer.Option(help="Seed of the generated tabletop scene.")] = 3,
    seeds: Annotated[int, typer.Option(help="Hypotheses per object.")] = 4,
) -> None:
    """Build one YCB tabletop scene, reconstruct it with the classical profile, score it.

    Writes the scene as a BOP dataset under OUT/input and the reconstruction under
    OUT/pipeline-store/scenes/<id>/ (manifest.json naming scene.glb, objects/*.ply, poses.json
    and preview.png in v/<version>/), and prints the metrics beside the HullExtrude reference and
    the raw partial cloud, and where scene.glb is.
    """
    from pathlib import Path

    from scenecomplete.benchmark.run import ensure_default_set, run_benchmark
    from scenecomplete.storage import ArtifactStore

    root = Path(out)
    with console.status(f"generating scene {seed} (YCB meshes, RealSense-like noise)"):
        dataset = ensure_default_set(root / "input", seeds=[seed])
    with console.status("reconstructing and scoring"):
        summary = run_benchmark(
            root, dataset_url=str(dataset), methods=["partial", "hull_extrude", "pipeline"], seeds=seeds, limit=1,
            workers=DEFAULT_WORKERS,
        )
    for scene_id, reason in summary["failed"].items():
        _fail(InputError(f"demo scene {scene_id}", reason))
    table = Table(title="demo scene")
    for column in ("method", "MIoU ↑", "CD x1e4 ↓", "GC % ↓", "objects"):
        table.add_column(column)
    for name, row in summary["methods"].items():
        table.add_row(name, f"{row['miou']:.3f}", f"{row['cd'] * 1e4:.2f}", f"{row['gc']:.1f}", str(row["objects"]))
    stdout.print(table)
    store = ArtifactStore(str(root / "pipeline-store"))
    [scene_id] = store.committed_scenes()
    manifest = store.read_manifest(scene_id)
    assert manifest is not None  # committed_scenes lists the scenes that have one
    glb = manifest.files["scene_glb"]
    _say(f"reconstruction: {store.path(glb.key)} (objects/, poses.json, preview.png beside it; "
         f"{store.path(store.scene_key(scene_id, 'manifest.json'))} names every file)", out=stdout)
    _say(f"report: {root / 'report.md'}", out=stdout)


def _describe(sample) -> None:
    frame = sample.frame
    depth = frame.depth[frame.valid_depth]
    camera = frame.intrinsics
    table = Table(title=f"scene {frame.scene_id}", show_header=False, title_justify="left")
    table.add_row("size", f"{camera.width} x {camera.height}")
    table.add_row("valid depth", f"{100 * frame.valid_depth.mean():.1f}% of pixels")
    table.add_row("depth range", f"{depth.min():.3f} .. {depth.max():.3f} m (median {np.median(depth):.3f})")
    table.add_row("intrinsics", f"fx={camera.fx:.2f} fy={camera.fy:.2f} cx={camera.cx:.2f} cy={camera.cy:.2f}")
    if sample.ground_truth is None:
        table.add_row("ground truth", "none in this format")
    else:
        for gt in sample.ground_truth.objects:
            visible = "" if gt.visible_fraction is None else f", visible {100 * gt.visible_fraction:.0f}%"
            pixels = "" if gt.visible_mask is None else f", {int(gt.visible_mask.sum())} px"
            t = gt.pose.translation
            table.add_row(
                f"object {gt.instance_id}",
                f"{gt.name} (id {gt.object_id}) at ({t[0]:+.3f}, {t[1]:+.3f}, {t[2]:+.3f}) m{pixels}{visible}",
            )
    stdout.print(table)


def main() -> None:  # pragma: no cover - console entry point wrapper
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
