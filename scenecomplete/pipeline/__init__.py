"""The scene graph: the six stages and selection wired through storage-aware steps.

``graph.reconstruct_scene`` is written once against a tiny executor interface; the in-process
executor here runs it without Prefect, and ``tasks``/``flows`` supply a Prefect executor.
"""
