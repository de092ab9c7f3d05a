"""The benchmark's Markdown report, plots and preview images."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from scenecomplete.benchmark.baselines import LABELS
from scenecomplete.pipeline.export import instance_panel
from scenecomplete.storage.codecs import encode_png


def _label(method: str) -> str:
    from scenecomplete.benchmark.run import VARIANTS, base_method

    base = base_method(method)
    if base != method:
        return f"{LABELS.get(base, base)} ({VARIANTS[method[len(base):]]})"
    return LABELS.get(method, method)


def _fmt(value: float, scale: float = 1.0, digits: int = 3) -> str:
    return "n/a" if value is None or not np.isfinite(value) else f"{value * scale:.{digits}f}"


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
            lines.append(f"| {_label(method)} | {_fmt(ratio['miou'], 1, 2)}x | {_fmt(ratio['cd'], 1, 2)}x | {_fmt(ratio['gc'], 1, 2)}x |")
    categories = sorted({c for cats in summary["category_iou"].values() for c in cats})
    if categories:
        lines += ["", "Per-category object IoU (matched by visible mask; unmatched count 0):", "",
                  "| Method | " + " | ".join(f"{c} (n={max(summary['category_counts'][m].get(c, 0) for m in summary['category_counts'])})" for c in categories) + " |",
                  "|---|" + "---|" * len(categories)]
        for method, cats in summary["category_iou"].items():
            lines.append(f"| {_label(method)} | " + " | ".join(_fmt(cats.get(c, float('nan'))) for c in categories) + " |")
    stage_rows = [record["stage_seconds"] for record in per_scene if record.get("stage_seconds")]
    if stage_rows:
        stages = list(stage_rows[0])
        objects = sum(len(r["objects"]) for r in per_scene if r.get("stage_seconds"))
        lines += ["", "Pipeline time per stage (compute seconds, mean per scene):", "", "| " + " | ".join(stages) + " | total | s / object |",
                  "|" + "---|" * (len(stages) + 2)]
        means = [np.mean([r.get(s, 0.0) for r in stage_rows]) for s in stages]
        total = sum(sum(r.values()) for r in stage_rows)
        lines.append("| " + " | ".join(f"{m:.2f}" for m in means) + f" | {sum(means):.2f} | {total / max(objects, 1):.2f} |")
    lines += ["", f"Peak resident memory of the benchmark process: {summary['peak_rss_mb']:.0f} MB.", "",
              "![MIoU vs visible fraction](iou_vs_visible.png)", ""]
    if stage_rows:
        lines.append("![time per stage](stage_times.png)")
    _plots(out_dir, summary, per_scene)
    path = out_dir / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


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
    gt = [o.mesh_in_camera() for o in sample.ground_truth.objects]
    panels = [np.asarray(frame.rgb), depth_colour(np.asarray(frame.depth)), instance_panel(gt, frame.intrinsics, frame.rgb)]
    for recon in reconstructions.values():
        panels.append(instance_panel(recon.meshes, frame.intrinsics, frame.rgb))
    row = np.concatenate(panels, axis=1)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(encode_png(row))
