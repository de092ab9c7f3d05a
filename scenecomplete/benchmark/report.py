"""The benchmark's Markdown report, plots and preview images."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from scenecomplete.benchmark import physics
from scenecomplete.benchmark.baselines import LABELS, VARIANTS, base_method
from scenecomplete.datasets.meshes import object_mesh_in_camera
from scenecomplete.pipeline.export import instance_panel
from scenecomplete.storage.codecs import encode_png


def _label(method: str) -> str:
    base = base_method(method)
    if base != method:
        return f"{LABELS.get(base, base)} ({VARIANTS[method[len(base):]]})"
    return LABELS.get(method, method)


def _fmt(value: float | None, scale: float = 1.0, digits: int = 3) -> str:
    return "n/a" if value is None or not np.isfinite(value) else f"{value * scale:.{digits}f}"


def _ratio(value: float | None) -> str:
    """A ratio to the baseline, ``2.27x``; ``n/a`` where either side has no value."""
    text = _fmt(value, 1, 2)
    return text if text == "n/a" else f"{text}x"


def write_report(out_dir: Path, summary: dict[str, Any], per_scene: list[dict[str, Any]]) -> Path:
    table = summary["methods"]
    lines = [
        "# SceneComplete benchmark",
        "",
        f"Dataset: `{summary['dataset']}` — {summary['scenes']} scene(s)."
        + (
            f" Pipeline profile `{summary['profile']}`, {summary['seeds']} seed(s), {summary.get('workers', 1)} thread(s)."
            if summary.get("profile")
            else ""
        ),
        "",
        "| Method | MIoU ↑ | CD ×1e4 ↓ | MMD-EMD ×1e2 ↓ | GC % ↓ | objects | s / scene (method) | s / scene (metrics) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for method, row in table.items():
        lines.append(
            f"| {_label(method)} | {_fmt(row['miou'])} | {_fmt(row['cd'], 1e4)} | {_fmt(row['mmd_emd'], 1e2)} | "
            f"{_fmt(row['gc'], 1, 1)} | {row['objects']} | {_fmt(row['method_seconds'], 1, 2)} | {_fmt(row['metric_seconds'], 1, 2)} |"
        )
    if summary.get("ratios_vs_partial"):
        lines += ["", "Ratios to PartialDecomp (paper: MIoU 2.9x, CD 0.49x, GC 0.31x):", "",
                  "| Method | MIoU | CD | GC |", "|---|---|---|---|"]
        for method, ratio in summary["ratios_vs_partial"].items():
            lines.append(f"| {_label(method)} | {_ratio(ratio['miou'])} | {_ratio(ratio['cd'])} | {_ratio(ratio['gc'])} |")
    categories = sorted({c for cats in summary["category_iou"].values() for c in cats})
    if categories:
        lines += ["", "Per-category object IoU (matched by visible mask; unmatched count 0):", "",
                  "| Method | " + " | ".join(f"{c} (n={max(summary['category_counts'][m].get(c, 0) for m in summary['category_counts'])})" for c in categories) + " |",
                  "|---|" + "---|" * len(categories)]
        for method, cats in summary["category_iou"].items():
            lines.append(f"| {_label(method)} | " + " | ".join(_fmt(cats.get(c, float('nan'))) for c in categories) + " |")
    lines += _sample_lines(summary.get("samples"))
    stage_rows = [record["stage_seconds"] for record in per_scene if record.get("stage_seconds")]
    if stage_rows:
        stages = list(stage_rows[0])
        objects = sum(len(r["objects"]) for r in per_scene if r.get("stage_seconds"))
        lines += ["", "Pipeline time per stage (compute seconds, mean per scene):", "", "| " + " | ".join(stages) + " | total | s / object |",
                  "|" + "---|" * (len(stages) + 2)]
        means = [np.mean([r.get(s, 0.0) for r in stage_rows]) for s in stages]
        total = sum(sum(r.values()) for r in stage_rows)
        lines.append("| " + " | ".join(f"{m:.2f}" for m in means) + f" | {sum(means):.2f} | {total / max(objects, 1):.2f} |")
    lines += physics.report_lines(summary.get("physics", {}))
    lines += ["", f"Peak resident memory of the benchmark process: {summary['peak_rss_mb']:.0f} MB.", "",
              "![MIoU vs visible fraction](iou_vs_visible.png)", ""]
    if stage_rows:
        lines.append("![time per stage](stage_times.png)")
    _plots(out_dir, summary, per_scene)
    path = out_dir / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _sample_lines(rows: dict[str, Any] | None) -> list[str]:
    """The samples' table (``--set select.samples=N``): coverage, diversity, fidelity, calibration, GC, cost."""
    if not rows:
        return []
    ratio = rows["gc_robust"] / rows["gc_top1"] if rows["gc_top1"] else float("nan")
    return [
        "", f"Samples ({rows['samples_mean']:.1f} drawn scenes per scene on average, {rows['scenes']} scenes; "
        "sample 0 is the top-1 scene):", "",
        "| row | top-1 | samples |", "|---|---|---|",
        f"| scene MIoU (best of N) ↑ | {_fmt(rows['top1_miou'])} | {_fmt(rows['best_of_n_miou'])} |",
        f"| scene CD ×1e4 (best of N) ↓ | {_fmt(rows['top1_cd'], 1e4)} | {_fmt(rows['best_of_n_cd'], 1e4)} |",
        f"| free-space violation (share of volume; mean over samples) ↓ | {_fmt(rows['free_space_top1'], 1, 4)} | "
        f"{_fmt(rows['free_space_samples'], 1, 4)} |",
        f"| depth disagreement mm (mean over samples) ↓ | {_fmt(rows['depth_disagreement_top1'], 1e3, 2)} | "
        f"{_fmt(rows['depth_disagreement_samples'], 1e3, 2)} |",
        f"| GC % (top-1 grasps / robust grasps) ↓ | {_fmt(rows['gc_top1'], 1, 1)} | {_fmt(rows['gc_robust'], 1, 1)} "
        f"({_ratio(ratio)}) |",
        f"| diversity (mean pairwise 1 - IoU per object) | | {_fmt(rows['diversity'])} |",
        f"| calibration: Spearman(uncertainty, 1 - IoU), {rows['calibration_objects']} objects ↑ | | "
        f"{_fmt(rows['calibration_spearman'])} |",
        f"| pipeline seconds per sample | | {_fmt(rows['seconds_per_sample'], 1, 2)} |",
    ]


def _plots(out_dir: Path, summary: dict[str, Any], per_scene: list[dict[str, Any]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6, 4))
    for method in summary["methods"]:
        xs, ys = [], []
        for record in per_scene:
            result = record["methods"].get(method)
            if not result:
                continue
            for pair in result.get("per_object", []):
                fraction = record["objects"][pair["gt_index"]]["visible_fraction"]
                if fraction is not None:
                    xs.append(fraction)
                    ys.append(pair["iou"])
        axis.scatter(xs, ys, s=10, label=_label(method), alpha=0.7)
    axis.set_xlabel("visible fraction of the object")
    axis.set_ylabel("object volume IoU")
    axis.set_ylim(0, 1.02)
    axis.legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(out_dir / "iou_vs_visible.png", dpi=110)
    plt.close(figure)
    stage_rows = [record["stage_seconds"] for record in per_scene if record.get("stage_seconds")]
    if stage_rows:
        stages = list(stage_rows[0])
        figure, axis = plt.subplots(figsize=(6, 3))
        axis.bar(stages, [np.mean([r.get(s, 0.0) for r in stage_rows]) for s in stages])
        axis.set_ylabel("seconds per scene")
        figure.tight_layout()
        figure.savefig(out_dir / "stage_times.png", dpi=110)
        plt.close(figure)


def depth_colour(depth: np.ndarray) -> np.ndarray:
    import cv2

    valid = depth > 0
    out = np.zeros((*depth.shape, 3), np.uint8)
    if valid.any():
        low, high = np.quantile(depth[valid], [0.02, 0.98])
        scaled = np.clip((depth - low) / max(high - low, 1e-6) * 255, 0, 255).astype(np.uint8)
        out = cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO)[:, :, ::-1]
        out[~valid] = 0
    return out


def write_preview(path: Path, sample, reconstructions: dict[str, Any]) -> None:
    """Input RGB, depth, ground truth and each method's reconstruction, rendered from the camera."""
    frame = sample.frame
    gt = [object_mesh_in_camera(o) for o in sample.ground_truth.objects]
    panels = [np.asarray(frame.rgb), depth_colour(np.asarray(frame.depth)), instance_panel(gt, frame.intrinsics, frame.rgb)]
    for recon in reconstructions.values():
        panels.append(instance_panel(recon.meshes, frame.intrinsics, frame.rgb))
    row = np.concatenate(panels, axis=1)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(encode_png(row))


# ---------------------------------------------------------------------------- real frames

TILE_WIDTH = 720
"""Pixels: width of one frame's row in ``contact_sheet.png`` (three panels of 240)."""
SHEET_COLUMNS = 4


def mask_overlay(rgb: np.ndarray, masks: np.ndarray, indices: list[int]) -> np.ndarray:
    """``(H, W, 3)`` uint8: ``rgb`` with mask ``k`` blended in ``PALETTE[indices[k]]`` and outlined,
    so touching masks of one colour family still read as two."""
    import cv2

    from scenecomplete.pipeline.export import PALETTE

    out = np.asarray(rgb).astype(np.float32) * 0.45
    for mask, index in zip(masks, indices, strict=True):
        colour = PALETTE[index % len(PALETTE)].astype(np.float32)
        out[mask] = out[mask] * 0.4 + colour * 0.75
    out = np.clip(out, 0, 255).astype(np.uint8)
    for mask in masks:
        contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out, contours, -1, (255, 255, 255), 1)
    return out


def _caption(lines: list[tuple[str, tuple[int, int, int]]], width: int) -> np.ndarray:
    """A white strip ``width`` wide with one coloured text line per entry, scaled to the width."""
    import cv2

    scale = max(width / 1400, 0.4)
    step = int(30 * scale) + 6
    strip = np.full((step * len(lines) + 6, width, 3), 255, np.uint8)
    for row, (text, colour) in enumerate(lines):
        cv2.putText(strip, text, (6, step * (row + 1) - 4), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, max(1, int(2 * scale)),
                    cv2.LINE_AA)
    return strip


def _contact_caption(record: dict[str, Any]) -> list[tuple[str, tuple[int, int, int]]]:
    red, green, black = (200, 0, 0), (0, 130, 0), (0, 0, 0)
    if record.get("failed"):
        return [(f"{record['scene_id']}  FAILED", red), (str(record.get("error", ""))[:110], red)]
    ok = record.get("count_ok")
    first = (f"{record['scene_id']}   pieces {record['pieces']}/{record['counted']}   table "
             f"{'yes' if record['table_found'] else 'NO'}   coverage {_fmt(record['coverage'], 1, 2)} ({record['reference']})")
    flags = (f"oversize {record['oversize_pieces']}  far {record['far_pieces']}  free-space {_fmt(record['free_space_violation'], 1, 3)}"
             f"  cpu {record['cpu_seconds']:.1f}s")
    agreement = record.get("mask_agreement") or {}
    if agreement.get("kind") == "instance":
        flags += f"  mask IoU {_fmt(agreement['mean_iou'], 1, 2)} (+{agreement['unmatched_predicted']} unmatched)"
    elif agreement.get("kind") == "foreground":
        flags += f"  fg IoU {_fmt(agreement['iou'], 1, 2)}"
    bad = ok is False or not record["table_found"] or record["oversize_pieces"] or record["far_pieces"]
    return [(first, green if ok and record["table_found"] else red), (flags, red if bad else black)]


def contact_row(outcome: Any, width: int | None = None) -> np.ndarray:
    """One frame as ``(H', width, 3)`` uint8: input RGB | segment masks | reconstruction rendered
    from the camera (the preview's renderer), above a caption; ``width`` None keeps full size."""
    import cv2

    rgb = outcome.rgb
    record = outcome.record
    if record.get("failed") or not len(outcome.masks):
        panels = [rgb, (rgb * 0.35).astype(np.uint8), (rgb * 0.35).astype(np.uint8)]
    else:
        panels = [rgb, mask_overlay(rgb, outcome.masks, outcome.mask_indices)]
        panels.append(instance_panel(outcome.meshes, outcome.intrinsics, rgb, outcome.mesh_indices))
    row = np.concatenate(panels, axis=1)
    if width is not None and row.shape[1] != width:
        row = cv2.resize(row, (width, round(row.shape[0] * width / row.shape[1])), interpolation=cv2.INTER_AREA)
    return np.concatenate([row, _caption(_contact_caption(record), row.shape[1])], axis=0)


def write_contact(path: Path, outcome: Any) -> np.ndarray:
    """Write a frame's full-size contact row to ``path``; return its small tile for the sheet."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(encode_png(contact_row(outcome)))
    return contact_row(outcome, TILE_WIDTH)


def write_contact_sheet(path: Path, tiles: list[np.ndarray], columns: int = SHEET_COLUMNS) -> None:
    """All tiles in a grid, ``columns`` across, each cell as tall as the tallest tile."""
    if not tiles:
        return
    height = max(t.shape[0] for t in tiles)
    width = max(t.shape[1] for t in tiles)
    rows = -(-len(tiles) // columns)
    sheet = np.full((rows * (height + 4), min(columns, len(tiles)) * (width + 4), 3), 255, np.uint8)
    for k, tile in enumerate(tiles):
        r, c = divmod(k, columns)
        sheet[r * (height + 4) : r * (height + 4) + tile.shape[0], c * (width + 4) : c * (width + 4) + tile.shape[1]] = tile
    path.write_bytes(encode_png(sheet))


_REAL_COLUMNS = (
    ("frames", "frames", None), ("failed", "failed", None), ("table found", "table_found_fraction", 2),
    ("count ok", "count_ok_fraction", 2), ("pieces / counted", None, None), ("coverage", "coverage", 3),
    ("coverage (ingested)", "coverage_ingested", 3), ("free-space viol.", "free_space_violation", 4),
    ("below table cm³", "below_table_volume", None), ("below table frac.", "below_table_fraction", 4),
    ("oversize", "oversize_pieces", None), ("far", "far_pieces", None), ("mask IoU (inst.)", "instance_mean_iou", 3),
    ("unmatched masks", "instance_unmatched_predicted", None), ("fg IoU", "foreground_iou", 3),
    ("CPU s / object", "cpu_seconds_per_object", 2), ("wall s / frame", "wall_seconds", 1),
)


def _real_cell(row: dict[str, Any], key: str | None, digits: int | None) -> str:
    if key is None:
        return f"{row['pieces']} / {row['counted']}"
    value = row[key]
    if key == "below_table_volume":
        return _fmt(value, 1e6, 1)
    if key.endswith("_iou") and key.startswith("instance") and not row["instance_frames"]:
        return "–"
    if key == "instance_unmatched_predicted" and not row["instance_frames"]:
        return "–"
    if key == "foreground_iou" and not row["foreground_frames"]:
        return "–"
    return str(value) if digits is None else _fmt(value, 1, digits)


def write_real_report(out_dir: Path, summary: dict[str, Any], records: list[dict[str, Any]]) -> Path:
    """``report.md`` of a real-data run: the bars, a per-source table and a per-frame table."""
    overall = summary["overall"]
    lines = [
        "# SceneComplete on real frames",
        "",
        f"Dataset: `{summary['dataset']}` — {overall['frames']} frame(s), {overall['failed']} failed. Pipeline profile "
        f"`{summary['profile']}`, {summary['seeds']} seed(s), {summary['workers']} thread(s). No ground-truth meshes: "
        "each frame is judged against its own depth (definitions in `docs/realdata.md`).",
        "",
        "## Bars",
        "",
        "| bar | value | pass |",
        "|---|---|---|",
    ]
    for bar in summary["bars"].values():
        value = bar["value"]
        shown = str(value) if isinstance(value, int) else _fmt(value, 1, 3)
        lines.append(f"| {bar['wording']} | {shown} | {'yes' if bar['pass'] else '**no**'} |")
    header = [name for name, *_ in _REAL_COLUMNS]
    lines += ["", "## Per source", "", "| source | " + " | ".join(header) + " |", "|---|" + "---|" * len(header)]
    for source, row in [*summary["per_source"].items(), ("**all**", overall)]:
        lines.append(f"| {source} | " + " | ".join(_real_cell(row, key, d) for _, key, d in _REAL_COLUMNS) + " |")
    lines += ["", "## Per frame", "",
              "| frame | table | pieces / counted | count ok | coverage | reference | free-space | oversize | far | mask | CPU s | note |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in records:
        if r.get("failed"):
            lines.append(f"| {r['scene_id']} | | | | | | | | | | | failed: {str(r.get('error', '')).replace('|', '/')[:160]} |")
            continue
        agreement = r.get("mask_agreement") or {}
        mask = {"instance": lambda a: f"IoU {_fmt(a['mean_iou'], 1, 2)}, +{a['unmatched_predicted']}",
                "foreground": lambda a: f"fg {_fmt(a['iou'], 1, 2)}"}.get(agreement.get("kind", ""), lambda a: "")(agreement)
        note = r["segmentation_message"] if not r["table_found"] else ""
        lines.append(
            f"| [{r['scene_id']}](contact/{r['scene_id']}.png) | {'yes' if r['table_found'] else 'no'} | {r['pieces']} / {r['counted']} | "
            f"{'yes' if r['count_ok'] else 'no'} | {_fmt(r['coverage'], 1, 3)} | {r['reference']}{' (flagged)' if r['reference_flagged'] else ''} | "
            f"{_fmt(r['free_space_violation'], 1, 4)} | {r['oversize_pieces']} | {r['far_pieces']} | {mask} | {r['cpu_seconds']:.1f} | {note.replace('|', '/')} |"
        )
    lines += physics.report_lines(summary.get("physics", {}))
    lines += ["", f"Peak resident memory of the benchmark process: {summary['peak_rss_mb']:.0f} MB.", "",
              "![all frames](contact_sheet.png)", ""]
    path = out_dir / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
