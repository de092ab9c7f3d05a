"""SceneComplete: single-view 3D scene completion for robot manipulation.

The library layer: data model, stages, backends, geometry, storage, datasets and evaluation.
It never imports Prefect; orchestration lives in the top-level ``tasks`` and ``flows`` packages.
"""

__version__ = "0.1.0"


def __getattr__(name: str):
    # Lazy, so that importing the package stays cheap: the reader pulls in storage and trimesh.
    if name == "load_scene":
        from scenecomplete.pipeline.completed import load_scene

        return load_scene
    raise AttributeError(f"module 'scenecomplete' has no attribute {name!r}")
