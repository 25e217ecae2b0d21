"""Batched collision checks of the parallel-jaw hand (palm + two fingers) against an environment.

Shared by stage=analyze (hand vs one object), stage=scenes (hand vs a whole scene) and the eval
(collision-free rate). Every answer is *exactly* what plain FCL says on the real meshes, one
``fcl.collide`` per part and environment item, OR-ed (``in_collision_fcl`` is that reference):

* environment meshes are FCL ``BVHModel`` triangle soups: a collision is a triangle of the hand
  touching a triangle of the mesh (FCL's semantics: a part wholly inside a mesh, or a mesh
  wholly inside a part, touches no triangle and is free);
* convex hull lists become one FCL ``Convex`` per hull, a solid: a hand triangle inside it collides.

A Python call of ``fcl.collide`` costs ~10-20 us, so the checker first decides what it can with
exact, vectorised certificates, in grasp frames where every part is an axis-aligned box (outer
boxes hold all its triangles, inner boxes lie inside its solid touching none):

1. **hull pass** (every angle of every pair at once): a separating axis between a part's boxes
   and an item's convex hull (box axes with the hull's vertices, hull face planes) means free;
   a surface probe point strictly inside an inner box means collision; for items whose solid
   is convex, an inner box overlapping the hull on every separating axis and reaching outside
   it means collision (overlapping connected solids, each reaching outside the other, have
   crossing surfaces);
2. **sphere hierarchy** for what is still open: the item's surface is covered by *cover points*
   (the vertices of the surface subdivided to ``cover_spacing_m``; ``r`` the exact covering
   radius), grouped in coarse and fine grid cells. A part whose outer boxes, grown by a
   sphere's radius, meet no sphere is free; a sphere inside an inner box, on a surface
   component that reaches outside the part, means collision. In cylindrical coordinates about
   the grasp axis the approach angles at which a point lies in a box are at most four arcs, so
   a pass costs pairs x spheres, not pairs x angles x spheres. Spheres near an angle still open
   are refined a level, while that costs fewer than ``refine_budget`` spheres per open angle;
3. **FCL** for the parts still open at each pose.

Poses come as the grasp analysis produces them: a base grasp frame per pair rotated about its
grasp axis (y) by A approach angles (``grasp_collisions``); ``in_collision`` takes any poses as
pairs with one angle.

The package by job: ``items`` (the per-object geometry the checker holds: cover points in a
sphere hierarchy, hulls, probes, the gripper's outer and inner boxes), ``certificates`` (the
vectorised passes above, every approach angle at once), ``checker``
(:class:`HandCollisionChecker`, its statistics and the FCL fallback) and ``boxes``
(``BoxChecker``: the hand's own triangles against boxes aligned with the reference frame, such
as the tray walls, with the same answers and FCL within 1e-7 m of touching). Both checkers take
``poses=`` (N,A) to be asked only some of the pair x angle poses.
"""

from datagen.collision.checker import CheckStats, HandCollisionChecker
from datagen.collision.items import covering_radius, gripper_parts, mesh_bvh, rot_y

__all__ = ["CheckStats", "HandCollisionChecker", "covering_radius", "gripper_parts", "mesh_bvh", "rot_y"]
