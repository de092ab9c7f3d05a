"""The ``scenecomplete`` command line."""

from __future__ import annotations

import sys
from typing import Annotated, Optional

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from scenecomplete.errors import SceneCompleteError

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
console = Console(stderr=True)
out = Console()


@app.callback()
def _root() -> None:
    """Single-view 3D scene completion for robot manipulation (see --help of each command)."""


def _fail(error: Exception) -> None:
    console.print(f"[bold red]error:[/] {error}")
    raise typer.Exit(code=2)


@app.command()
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

    try:
        reader = open_dataset(path, layout)
        scene_ids = reader.scene_ids()
        out.print(f"[bold]{path}[/]: {reader.name} layout, {len(scene_ids)} frame(s)")
        for scene_id in scene_ids[:limit]:
            _describe(reader.read(scene_id))
        if len(scene_ids) > limit:
            out.print(f"... and {len(scene_ids) - limit} more (use --limit)")
    except SceneCompleteError as error:
        _fail(error)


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
    out.print(table)


def main() -> None:  # pragma: no cover - console entry point wrapper
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
