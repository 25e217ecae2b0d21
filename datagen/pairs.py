"""The labelled pairs of a clutter scene: carried into the world, re-paired, checked against the
whole scene for hand collisions, their kinds assigned (:func:`scene_pairs`).

The collision checkers hold what recurs across scenes and shards, built once per process: the
tray walls (:func:`wall_checker`) and each object in its own frame (:func:`object_checker`).
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from datagen import geometry as geo
from datagen.workunit import SkipUnit


def scene_pairs(cfg, records, labels, drop, rng, gripper) -> dict:
    """Labelled pairs of the kept objects in the world frame, with kinds and approach_free.

    Returns arrays p1, p2, n1, n2 (M,3) float64, object (M,) int (index among the kept
    objects), kind (M,) uint8, quality (M,) float32, approach_free (M,A) bool, angles (A,), and
    T0 (M,4,4) the world grasp frame at angle 0 (the object-frame reference of the label files,
    carried by the pose; approach angle a is T0 turned by angles[a] about its y axis)."""
    from datagen.scene import (
        KIND_REPAIRED,
        assign_kinds,
        below_floor,
        bounding_radius,
        hand_reach_m,
        repair_contacts,
        transfer_pairs,
    )

    kept = np.flatnonzero(drop.kept)
    angles = None
    parts = {k: [] for k in ("p1", "p2", "n1", "n2", "object", "label", "tried", "quality", "repaired",
                             "T0", "good")}
    threshold = cfg.label.quality_threshold
    for new_k, k in enumerate(kept):  # loop over objects; each object's pairs are vectorised
        rec = records[k]
        lab = labels[rec.id]
        a = np.asarray(lab["approach_angles"], dtype=np.float64)
        if angles is None:
            angles = a
        elif a.shape != angles.shape or not np.allclose(a, angles):
            raise SkipUnit(f"label files disagree on approach_angles ({rec.id}: {len(a)} angles, "
                           f"others: {len(angles)}); re-run stage=analyze with one setting")
        T = drop.T_world_object[k]
        rows = np.flatnonzero(lab["tried"])
        p1, p2, n1, n2 = transfer_pairs(T, lab["p1"][rows], lab["p2"][rows], lab["n1"][rows], lab["n2"][rows])
        # Grasp frames at angle 0 built in the object frame and carried by the pose, so angle
        # index a means the same hand pose here as in the label file's physics/* columns.
        parts["T0"].append(T @ geo.grasp_frames(lab["p1"][rows], lab["p2"][rows], np.zeros(1))[:, 0])
        trials, success = lab["physics/trials"][rows], lab["physics/success"][rows]
        parts["good"].append((trials > 0) & (success >= threshold * np.maximum(trials, 1)))
        parts["p1"].append(p1), parts["p2"].append(p2), parts["n1"].append(n1), parts["n2"].append(n2)
        parts["object"].append(np.full(len(rows), new_k))
        parts["label"].append(lab["label"][rows]), parts["tried"].append(np.ones(len(rows), bool))
        parts["quality"].append(lab["quality"][rows].astype(np.float32))
        parts["repaired"].append(np.zeros(len(rows), bool))
        # re-paired negatives: positive first contacts with another contact of this object
        pos = np.flatnonzero(lab["label"])
        R = min(cfg.scenes.repaired_per_object, len(pos))
        if R > 0:
            src = rng.choice(pos, size=R, replace=False)
            pool_p = np.concatenate([lab["p1"], lab["p2"]])
            pool_n = np.concatenate([lab["n1"], lab["n2"]])
            g = geo.normalize(lab["p2"][src].astype(np.float64) - lab["p1"][src])
            sel, q, nq = repair_contacts(lab["p1"][src], lab["n1"][src], g, pool_p, pool_n, rng,
                                         min_width_m=cfg.analyze.min_width_m, max_width_m=gripper.max_opening_m,
                                         antipodal_max=cfg.scenes.repaired_antipodal_max,
                                         min_angle_deg=cfg.scenes.repaired_min_angle_deg)
            rp1, rq, rn1, rnq = transfer_pairs(T, lab["p1"][src][sel], q, lab["n1"][src][sel], nq)
            parts["p1"].append(rp1), parts["p2"].append(rq), parts["n1"].append(rn1), parts["n2"].append(rnq)
            parts["object"].append(np.full(len(sel), new_k))
            parts["label"].append(np.zeros(len(sel), bool)), parts["tried"].append(np.zeros(len(sel), bool))
            parts["quality"].append(np.zeros(len(sel), np.float32))
            parts["repaired"].append(np.ones(len(sel), bool))
            parts["T0"].append(T @ geo.grasp_frames(lab["p1"][src][sel], q, np.zeros(1))[:, 0])
            parts["good"].append(np.zeros((len(sel), len(a)), bool))
    if angles is None:
        angles = np.zeros(0)
    empty = {"p1": (0, 3), "p2": (0, 3), "n1": (0, 3), "n2": (0, 3), "T0": (0, 4, 4), "good": (0, len(angles))}
    cat = {k: (np.concatenate(v) if v else np.zeros(empty.get(k, 0))) for k, v in parts.items()}
    M = len(cat["p1"])
    approach_free = np.zeros((M, len(angles)), dtype=bool)
    if M and len(angles):
        T0 = cat["T0"]
        # the hand approaches open by the clearance on each side, as in the per-object analysis
        width = np.minimum(np.linalg.norm(cat["p2"] - cat["p1"], axis=1) + 2 * cfg.gripper.clearance_m,
                           gripper.max_opening_m)
        approach_free = ~below_floor(gripper, T0, angles, width)
        # the scene check decides the kind of physically good pairs; the others are negatives
        # whatever it says, so they are checked only on request (else approach_free is False)
        checked = cat["label"] | bool(cfg.scenes.check_negatives)
        approach_free[~checked] = False
        todo = np.flatnonzero(approach_free.any(axis=1))
        if len(todo):
            approach_free[todo] &= ~wall_checker(gripper, tuple(cfg.scenes.tray_size_m)).grasp_collisions(
                T0[todo], angles, width[todo])
        # objects one by one, each in its own frame with a checker built once per process: the
        # result is the OR over environment items either way, and no per-scene set-up is needed
        reach = hand_reach_m(gripper)
        for k in kept:
            rec = records[k]
            T_wo = drop.T_world_object[k]
            near = np.linalg.norm(T0[:, :3, 3] - T_wo[:3, 3], axis=1) <= reach + bounding_radius(rec)
            todo = np.flatnonzero(near & approach_free.any(axis=1))
            if len(todo):
                checker = object_checker(gripper, rec, cfg.analyze.collision_geometry, cfg.analyze.cover_spacing_m)
                T_og = geo.invert(T_wo) @ T0[todo]
                approach_free[todo] &= ~checker.grasp_collisions(T_og, angles, width[todo])
    kind = assign_kinds(cat["label"], cat["tried"], approach_free, cat["good"])
    kind[cat["repaired"]] = KIND_REPAIRED
    keep = kind != 255
    return {"p1": cat["p1"][keep], "p2": cat["p2"][keep], "n1": cat["n1"][keep], "n2": cat["n2"][keep],
            "object": cat["object"][keep].astype(np.int16), "kind": kind[keep],
            "quality": cat["quality"][keep].astype(np.float32), "approach_free": approach_free[keep],
            "T0": cat["T0"][keep],
            "angles": angles.astype(np.float32)}


WALL_COVER_SPACING_M = 0.01   # the walls' pre-filter points: speed only, never the result


@lru_cache(maxsize=4)
def wall_checker(gripper, tray_size_m: tuple):
    """A checker holding the tray walls, built once per process: they are the same in every
    scene, and as large flat boxes they are the costliest part of an environment to set up."""
    import mujoco

    from datagen.collision import HandCollisionChecker
    from datagen.mjcf import tray, world
    from datagen.scene import tray_walls

    model = mujoco.MjModel.from_xml_string(world(tray(tray_size_m)))
    checker = HandCollisionChecker(gripper, cover_spacing_m=WALL_COVER_SPACING_M)
    checker.set_environment(*tray_walls(model))
    return checker


_OBJECT_CHECKERS: dict = {}
OBJECT_CHECKERS_MAX = 256     # checkers kept per process (one per object and setting)


def object_checker(gripper, rec, geometry: str, cover_spacing_m: float):
    """A checker holding one object in its own frame (visual mesh or hulls, as the analysis),
    built once per process and object: objects recur across scenes and shards."""
    from datagen.collision import HandCollisionChecker

    key = (gripper, str(rec.dir), rec.content_hash, geometry, float(cover_spacing_m))
    checker = _OBJECT_CHECKERS.get(key)
    if checker is None:
        if len(_OBJECT_CHECKERS) >= OBJECT_CHECKERS_MAX:
            _OBJECT_CHECKERS.pop(next(iter(_OBJECT_CHECKERS)))
        checker = HandCollisionChecker(gripper, cover_spacing_m=cover_spacing_m)
        checker.set_environment([rec.load_hulls() if geometry == "hulls" else rec.load_mesh()])
        _OBJECT_CHECKERS[key] = checker
    return checker
