"""Where a BOP dataset keeps its files (see :mod:`scenecomplete.datasets.bop` for the layout): the
file and folder names and the model unit, shared by the reader and the writer."""

from __future__ import annotations

from typing import Any

CAMERA_FILE = "scene_camera.json"
GT_FILE = "scene_gt.json"
GT_INFO_FILE = "scene_gt_info.json"
MODELS_INFO_FILE = "models_info.json"
AMODAL_MASK_FOLDER = "mask"
VISIBLE_MASK_FOLDER = "mask_visib"

MODEL_UNIT_SCALE = 0.001  # BOP models are in millimetres


def _model_file_name(obj_id: int) -> str:
    return f"obj_{obj_id:06d}.ply"


def _mask_file_name(im_id: int, gt_index: int) -> str:
    return f"{im_id:06d}_{gt_index:06d}.png"


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)
