"""The synthetic benchmark: YCB models in procedurally generated, physically plausible clutter.

- :mod:`~scenecomplete.benchmark.ycb`: the 78 YCB models as closed meshes (repaired, cached),
  their categories, object ids and stable resting poses.
- :mod:`~scenecomplete.benchmark.scenes`: :func:`~scenecomplete.benchmark.scenes.generate_scene`
  (seed -> objects dropped and settled on a table, a wrist-camera view, renders, noise) and
  the BOP writers of a benchmark set (:data:`~scenecomplete.benchmark.scenes.DEFAULT_SEEDS`).
- :mod:`~scenecomplete.benchmark.render`: exact ray-cast RGB, depth, normals, visible and
  amodal masks.
- :mod:`~scenecomplete.benchmark.noise`: a RealSense-D435-like depth noise model.

Submodules are imported on use; importing this package loads nothing heavy.
"""
