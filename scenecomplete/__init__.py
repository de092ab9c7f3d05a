"""SceneComplete: single-view 3D scene completion for robot manipulation.

The library layer: data model, stages, backends, geometry, storage, datasets and evaluation.
It never imports Prefect; orchestration lives in the top-level ``tasks`` and ``flows`` packages.
"""

__version__ = "0.1.0"
