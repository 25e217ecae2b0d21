"""The exhaustive ceiling of a "no grasp" stop: is any object left graspable by this hand at all?

When a clutter-removal round (or a single-grasp scene) ends because the detector found no grasp
while objects are left, the eval asks the truth, exhaustively, per object left in the tray:

* contacts sampled uniformly on the object's **true** mesh (``CONTACTS_PER_OBJECT``, posed in
  the world), each paired with the far side of the same solid along its inverse normal
  (:func:`training.detector.true_contact_pairs`), kept when the pair fits the opening and is
  antipodal (the analytic score of the true normals at least ``MIN_ANTIPODAL``, the threshold
  of the analytic and upper-bound methods);
* every such pair at ``APPROACH_ANGLES`` approach angles over the full circle about its grasp
  axis, the hand opened to the pair's width plus the eval's margin, checked against the **true
  scene** (tray walls and every object left, :meth:`datagen.world.ClutterWorld.environment`; the
  hand collision checker's answers are exact FCL's) and the floor (:func:`datagen.pairs.below_floor`).

An object with at least one collision-free antipodal grasp is *graspable*; the stop had a
feasible grasp when any object left was. This is a property of the scene and the hand, not of a
detector: no view, volume or score enters it (the upper bound ``truth_antipodal`` still sees
the scene through the views and screens its approaches in the observed volume). It is kinematic
only (no physics): a feasible grasp here may still slip, so the share of stops with a feasible
grasp bounds from above what a better detector could have done at those stops.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from datagen import geometry as geo

CONTACTS_PER_OBJECT = 2000  # true-surface samples per object left
APPROACH_ANGLES = 64  # approach angles over the full circle per pair
MIN_ANTIPODAL = 0.93  # the analytic score of the true normals (the analytic methods' threshold)
MAX_PAIRS_PER_OBJECT = 1024  # the most antipodal pairs checked per object (spread over its surface)


def stop_ceiling(world, width_margin_m: float, min_width_m: float, seed: int = 0) -> dict:
    """Per object left in the tray, whether a collision-free antipodal grasp of the true scene
    exists (module docstring). Returns ``{"objects_left", "graspable" (count), "graspable_ids",
    "pairs" (antipodal pairs checked), "poses" (poses checked), "feasible_poses" (free among
    them)}``: an object's pairs are checked until one is free, so the counts say how far the
    search went, not how many grasps an object has."""
    from datagen.collision import HandCollisionChecker
    from datagen.pairs import below_floor
    from training.detector import true_contact_pairs

    g = world.gripper
    left = np.flatnonzero(world.in_tray())
    out: dict[str, Any] = {
        "objects_left": int(len(left)),
        "graspable": 0,
        "graspable_ids": [],
        "pairs": 0,
        "poses": 0,
        "feasible_poses": 0,
    }
    if not len(left):
        return out
    meshes, idx = world.true_meshes(world.in_tray())
    checker = HandCollisionChecker(g)  # the true scene as it stands: the walls and every object left
    checker.set_environment(*world.environment())
    angles = geo.approach_angles(APPROACH_ANGLES)
    rng = np.random.default_rng(seed)
    for mesh, k in zip(meshes, idx, strict=True):  # objects left (few); each object's pairs are vectorised
        p1, p2, n1, n2 = true_contact_pairs([mesh], CONTACTS_PER_OBJECT, g.max_opening_m, seed=int(rng.integers(2**31)))
        width = np.linalg.norm(p2 - p1, axis=1)
        keep = (width >= min_width_m) & (geo.antipodal_score(p1, p2, n1, n2) >= MIN_ANTIPODAL)
        p1, p2, width = p1[keep], p2[keep], width[keep]
        if not len(p1):
            continue
        # pairs in farthest-point order of their centres (the first ones spread over the whole
        # object), checked in growing chunks until one pose is free: "graspable" needs one
        order = geo.farthest_point_indices(0.5 * (p1 + p2), min(len(p1), MAX_PAIRS_PER_OBJECT), start=0)
        p1, p2, width = p1[order], p2[order], width[order]
        opening = np.minimum(width + width_margin_m, g.max_opening_m)
        T0 = geo.grasp_frames(p1, p2, np.zeros(1))[:, 0]
        start, step = 0, 32
        while start < len(p1):
            sl = slice(start, start + step)
            free = ~below_floor(g, T0[sl], angles, opening[sl])
            free &= ~checker.grasp_collisions(T0[sl], angles, opening[sl], poses=free)  # only the poses still free
            out["pairs"] += int(len(free))
            out["poses"] += int(free.size)
            out["feasible_poses"] += int(free.sum())
            if free.any():
                out["graspable"] += 1
                out["graspable_ids"].append(world.records[int(k)].id)
                break
            start, step = start + step, 2 * step
    return out
