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
feasible grasp when any object left was. Taking a graspable object out can only free space, so
the objects a kinematic oracle could clear from the stop in some order are found by passes: the
graspable ones are taken out of the true scene (of the check only; the world is not touched) and
the others asked again, until a pass frees none (*clearable*; the fixed point, whatever the
order). ``clearable`` added to the round's cleared objects is its GCR had the stop gone on as
far as any grasp of this hand could take it (``GCR_ceiling`` of
:func:`training.evalmetrics.ceiling_totals`). This is a property of the scene and the hand, not of a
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
    exists, and which objects could be cleared in sequence (module docstring). Returns
    ``{"objects_left", "graspable" (count), "graspable_ids", "clearable" (count, >= graspable),
    "clearable_ids", "clear_passes" (passes that freed an object), "pairs" (antipodal pairs
    checked), "poses" (poses checked), "feasible_poses" (free among them)}``: an object's pairs
    are checked until one is free, so the counts say how far the search went, not how many
    grasps an object has."""
    from datagen.collision import HandCollisionChecker
    from datagen.pairs import below_floor
    from training.detector import true_contact_pairs

    g = world.gripper
    left = world.in_tray()
    out: dict[str, Any] = {
        "objects_left": int(left.sum()),
        "graspable": 0,
        "graspable_ids": [],
        "clearable": 0,
        "clearable_ids": [],
        "clear_passes": 0,
        "pairs": 0,
        "poses": 0,
        "feasible_poses": 0,
    }
    if not left.any():
        return out
    meshes, idx = world.true_meshes(left)
    angles = geo.approach_angles(APPROACH_ANGLES)
    rng = np.random.default_rng(seed)
    grasps = {}  # object index -> (T0, opening) of its antipodal pairs, farthest-point order
    for mesh, k in zip(meshes, idx, strict=True):  # objects left (few); each object's pairs are vectorised
        p1, p2, n1, n2 = true_contact_pairs([mesh], CONTACTS_PER_OBJECT, g.max_opening_m, seed=int(rng.integers(2**31)))
        width = np.linalg.norm(p2 - p1, axis=1)
        keep = (width >= min_width_m) & (geo.antipodal_score(p1, p2, n1, n2) >= MIN_ANTIPODAL)
        p1, p2, width = p1[keep], p2[keep], width[keep]
        if len(p1):
            # pairs in farthest-point order of their centres (the first ones spread over the
            # whole object), checked in growing chunks until one pose is free
            order = geo.farthest_point_indices(0.5 * (p1 + p2), min(len(p1), MAX_PAIRS_PER_OBJECT), start=0)
            p1, p2, width = p1[order], p2[order], width[order]
            grasps[int(k)] = (geo.grasp_frames(p1, p2, np.zeros(1))[:, 0], np.minimum(width + width_margin_m, g.max_opening_m))

    def has_free_pose(k: int, checker) -> bool:
        T0, opening = grasps[k]
        start, step = 0, 32
        while start < len(T0):
            sl = slice(start, start + step)
            free = ~below_floor(g, T0[sl], angles, opening[sl])
            free &= ~checker.grasp_collisions(T0[sl], angles, opening[sl], poses=free)  # only the poses still free
            out["pairs"] += int(len(free))
            out["poses"] += int(free.size)
            out["feasible_poses"] += int(free.sum())
            if free.any():
                return True
            start, step = start + step, 2 * step
        return False

    def graspable_among(present: np.ndarray, ask: list[int]) -> list[int]:
        # the true scene with only the ``present`` objects: the walls and their meshes
        checker = HandCollisionChecker(g)
        checker.set_environment(*world.environment(present))
        return [k for k in ask if k in grasps and has_free_pose(k, checker)]

    freed, passes = clear_in_passes(left, graspable_among)
    first = freed[0] if freed else []
    out["graspable"], out["graspable_ids"] = len(first), [world.records[k].id for k in first]
    cleared = [k for p in freed for k in p]
    out["clearable"], out["clearable_ids"] = len(cleared), [world.records[k].id for k in cleared]
    out["clear_passes"] = passes
    return out


def clear_in_passes(present, graspable_among) -> tuple[list[list[int]], int]:
    """The objects a kinematic oracle could clear, by passes: ``graspable_among(present, ask)``
    returns those of ``ask`` (object indices) graspable while the ``present`` mask's objects
    stand; each pass takes its graspable objects out and asks the rest again, until a pass frees
    none. Taking an object out only frees space, so the result is the one fixed point whatever
    the order. Returns (the objects freed by each pass, in pass order; the passes that freed
    any)."""
    present = np.asarray(present, dtype=bool).copy()
    order: list[list[int]] = []
    while True:
        ask = [int(k) for k in np.flatnonzero(present)]
        if not ask:
            break
        freed = graspable_among(present.copy(), ask)
        if not freed:
            break
        order.append(sorted(freed))
        present[freed] = False
    return order, len(order)
