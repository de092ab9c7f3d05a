"""Geometric shape completion from one RGB-D view: the candidate families of the classical generator.

Every family works in the same setting, built by :mod:`.support`, :mod:`.freespace` and
:mod:`.volume`:

- a :class:`~.support.SupportFrame` standing on the table under the object (z up along the
  table normal, x pointing away from the camera), so "rests on the table" is ``z >= 0`` and the
  hidden back of the object is at large x;
- a :class:`~.freespace.FreeSpace` model of what the camera saw empty (a point is known-empty
  when the ray through it reached a surface clearly farther away);
- a :class:`~.volume.VoxelGrid` around the object in which each family proposes an occupancy,
  which :func:`~.volume.finish_occupancy` carves by free space and clips at the floor (the
  table, or the objects this one is stacked on), and :func:`~.volume.occupancy_to_mesh` turns
  into one closed mesh.

Families (one module each): :mod:`.superquadric` (a superquadric standing on its floor —
upright, lying, or tilted when it leans — fitted robustly with a free-space penalty),
:mod:`.shell` (a wall-thickness shell for vessels, plates and lids, with the tests that
recognise them), :mod:`.symmetry` (mirror completion about a vertical plane, Bohg et al. 2011,
surfaced by stacked slice hulls, :mod:`.slices`), :mod:`.revolution` (a solid of revolution
about a vertical axis), :mod:`.extrusion` (the footprint extruded from the floor to the top
and carved) and :mod:`.visualhull` (the amodal silhouette's ray cone behind the observed
surface, up to a thickness prior).
"""
