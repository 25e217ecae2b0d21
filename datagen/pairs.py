"""The labelled pairs of a clutter scene: carried into the world, re-paired, checked against the
whole scene for hand collisions, their kinds assigned (:func:`scene_pairs`).

The collision checkers hold what recurs across scenes and shards, built once per process: the
tray walls (:func:`wall_checker`) and each object in its own frame (:func:`object_checker`).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from datagen import geometry as geo
from datagen.catalog import bounding_radius
from datagen.collision import HandCollisionChecker
from datagen.collision.boxes import BoxChecker
from datagen.gripper import collision_meshes
from datagen.mjcf import tray, tray_walls, world
from datagen.workunit import SkipUnit

# pairs/kind values (docs/dataset-format.md)
KIND_POSITIVE = 0
KIND_FAILED = 1  # physically failed (tried, label false)
KIND_COLLIDES = 2  # physically good, but no physically good approach is free in the scene
KIND_REPAIRED = 3  # re-paired contacts of a positive pair
KIND_NAMES = {KIND_POSITIVE: "positive", KIND_FAILED: "failed", KIND_COLLIDES: "collides", KIND_REPAIRED: "repaired"}


def transfer_pairs(T_world_object: np.ndarray, p1, p2, n1, n2):
    """Contacts and normals (N,3) in the object frame -> world frame by one pose (4,4).

    Returns p1, p2, n1, n2 (N,3) float64 in the world frame."""
    T = np.asarray(T_world_object, dtype=np.float64)
    return (geo.transform_points(T, p1), geo.transform_points(T, p2), geo.transform_vectors(T, n1), geo.transform_vectors(T, n2))


def repair_contacts(
    src_p,
    src_n,
    src_dir,
    pool_p,
    pool_n,
    rng: np.random.Generator,
    *,
    min_width_m: float,
    max_width_m: float,
    antipodal_max: float,
    min_angle_deg: float,
):
    """Re-pair contacts: each source contact with another contact of the same object.

    src_p, src_n (R,3): the first contacts (and normals) of positive pairs; src_dir (R,3) their
    unit grasp directions. pool_p, pool_n (P,3): candidate partner contacts of the same object.
    A partner is valid when the new width is within [min_width_m, max_width_m], the new
    direction differs from the old by at least ``min_angle_deg`` (either sign) and the new pair
    is clearly not antipodal (score < ``antipodal_max``). One valid partner is drawn uniformly
    per source. Returns (rows (R',) int index into the sources, q (R',3), nq (R',3))."""
    src_p = np.asarray(src_p, dtype=np.float64)
    pool_p = np.asarray(pool_p, dtype=np.float64)
    if len(src_p) == 0 or len(pool_p) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.zeros((0, 3))
    d = pool_p[None, :, :] - src_p[:, None, :]  # (R,P,3)
    width = np.linalg.norm(d, axis=-1)
    g = d / np.maximum(width[..., None], 1e-12)
    s = np.abs(np.einsum("rpk,rk->rp", g, geo.normalize(src_n))) * np.abs(np.einsum("rpk,pk->rp", g, geo.normalize(pool_n)))
    turn = np.abs(np.einsum("rpk,rk->rp", g, geo.normalize(src_dir)))
    valid = (
        (width >= max(min_width_m, 1e-6))
        & (width <= max_width_m)
        & (s < antipodal_max)
        & (turn <= np.cos(np.deg2rad(min_angle_deg)))
    )
    pick = np.argmax(rng.random(valid.shape) * valid, axis=1)
    rows = np.flatnonzero(valid[np.arange(len(src_p)), pick])
    j = pick[rows]
    return rows, pool_p[j], np.asarray(pool_n, dtype=np.float64)[j]


def assign_kinds(
    label: np.ndarray, tried: np.ndarray, approach_free: np.ndarray, good_angle: np.ndarray | None = None
) -> np.ndarray:
    """Kinds of transferred labelled pairs: (M,) bool label/tried, (M,A) bool -> (M,) uint8.

    0: label and at least one approach free in the scene (with ``good_angle`` (M,A): at least one
    angle both physically good in isolation and free in the scene); 2: label but no such approach;
    1: tried and failed. Untried pairs get 255 (the caller leaves them out)."""
    free = np.asarray(approach_free, dtype=bool)
    if good_angle is not None:
        free = free & np.asarray(good_angle, dtype=bool)
    any_free = free.any(axis=1)
    label = np.asarray(label, dtype=bool)
    tried = np.asarray(tried, dtype=bool)
    kind = np.full(len(label), 255, dtype=np.uint8)
    kind[tried & ~label] = KIND_FAILED
    kind[label & any_free] = KIND_POSITIVE
    kind[label & ~any_free] = KIND_COLLIDES
    return kind


# --------------------------------------------------------------------------- the hand against the floor
@lru_cache(maxsize=8)
def hand_reach_m(gripper) -> float:
    """Radius about the grasp frame's origin containing the whole hand at any opening (m)."""

    hand, finger = collision_meshes(gripper)
    Tgh = gripper.T_grasp_hand
    # a linkage's fingers follow an arc: its points between the ends too
    openings = [0.0, gripper.max_opening_m] if gripper.linkage is None else np.linspace(0.0, gripper.max_opening_m, 17)
    left, right = gripper.finger_transforms(np.array(openings))
    pts = [geo.transform_points(Tgh, np.asarray(hand.vertices))]
    for T in (left, right):
        for Tk in T:
            pts.append(geo.transform_points(Tgh @ Tk, np.asarray(finger.vertices)))
    return float(np.linalg.norm(np.concatenate(pts), axis=1).max())


def _hull_vertices(mesh) -> np.ndarray:
    from scipy.spatial import ConvexHull

    v = np.asarray(mesh.vertices, dtype=np.float64)
    return v[ConvexHull(v).vertices]


@lru_cache(maxsize=8)
def _part_hull_vertices(gripper) -> tuple[np.ndarray, np.ndarray]:
    """The hand's and a finger's convex hull vertices, once per gripper."""
    hand, finger = collision_meshes(gripper)
    return _hull_vertices(hand), _hull_vertices(finger)


FLOOR_MARGIN_M = 1e-9  # the bounds decide a pose only this far from touching; nearer: every vertex
_DIAGONALS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)


@lru_cache(maxsize=8)
def _part_bounds(gripper) -> tuple:
    """Per part (hand, finger), in its own frame: its hull vertices' box (centre, half extents)
    and the vertices farthest along the 8 diagonal directions (its "corners"), once per gripper."""
    out = []
    for v in _part_hull_vertices(gripper):
        lo, hi = v.min(0), v.max(0)
        corners = v[np.unique(np.argmax(v @ _DIAGONALS.T, axis=0))]
        out.append((0.5 * (lo + hi), 0.5 * (hi - lo), corners))
    return tuple(out)


def below_floor(gripper, T_world_grasp0: np.ndarray, angles, width_m) -> np.ndarray:
    """Hand poses that reach below the floor plane z = 0: (N,4,4), (A,), (N,) -> (N,A) bool.

    The floor is MuJoCo's infinite plane, so a pose collides with it exactly when a vertex of
    a part's convex hull is below z = 0 (a linear function's minimum over a solid is at a hull
    vertex). Pose (n, a) is ``T_world_grasp0[n] @ rot_y(angles[a])``, the hand
    ``gripper.T_grasp_hand`` behind it (as ``HandCollisionChecker.grasp_collisions``).

    Most poses are decided by two bounds on that minimum: a part's hull lies in its vertices'
    box, so the box's lowest corner bounds it from below (above the floor by more than
    ``FLOOR_MARGIN_M``: free), and any vertex bounds it from above (a part's corner vertices
    below by more than the margin: a collision). Only the poses the bounds leave open, those
    within a part's box of touching, are asked every vertex."""

    hv, fv = _part_hull_vertices(gripper)
    T0 = np.asarray(T_world_grasp0, dtype=np.float64).reshape(-1, 4, 4)
    angles = np.asarray(angles, dtype=np.float64).reshape(-1)
    N, A = len(T0), len(angles)
    out = np.zeros((N, A), dtype=bool)
    if N == 0 or A == 0:
        return out
    left, right = gripper.finger_transforms(np.broadcast_to(np.asarray(width_m, dtype=np.float64), (N,)))  # (N,4,4)
    Tgh = gripper.T_grasp_hand
    parts = [(np.broadcast_to(Tgh, (N, 4, 4)), 0), (Tgh @ left, 1), (Tgh @ right, 1)]  # part -> base grasp frame
    # world z of a point q of the base grasp frame turned by a about y: oz + d(n, a) . q with
    # d = rot_y(a)^T r2, r2 the third row of R0 (a unit vector: the world's z in that frame)
    r2, oz = T0[:, 2, :3], T0[:, 2, 3]
    c, s = np.cos(angles), np.sin(angles)
    d = np.empty((N, A, 3))
    d[..., 0] = c * r2[:, None, 0] - s * r2[:, None, 2]
    d[..., 1] = r2[:, None, 1]
    d[..., 2] = s * r2[:, None, 0] + c * r2[:, None, 2]
    bounds = _part_bounds(gripper)
    # a part's point v (its own frame, placed by R, t) is at oz + (R^T d) . v + d . t
    Dp, dt = [], []
    for T, _ in parts:
        R, t = T[:, :3, :3], T[:, :3, 3]
        Dp.append(d @ R)  # (N,A,3)
        dt.append(np.einsum("nak,nk->na", d, t) + oz[:, None])
    low = np.full((N, A), np.inf)  # the lowest box corner over the parts: a lower bound
    high = np.full((N, A), np.inf)  # the lowest corner vertex: an upper bound
    for (_, k), D, o in zip(parts, Dp, dt, strict=True):
        centre, half, corners = bounds[k]
        np.minimum(low, D @ centre - np.abs(D) @ half + o, out=low)
        np.minimum(high, (corners @ D.reshape(-1, 3).T).min(0).reshape(N, A) + o, out=high)  # rows: corners
    out[high < -FLOOR_MARGIN_M] = True
    pn, pa = np.nonzero((low <= FLOOR_MARGIN_M) & (high >= -FLOOR_MARGIN_M))
    if len(pn):  # the poses the bounds left open: every vertex
        z = np.full(len(pn), np.inf)
        for (_, k), D, o in zip(parts, Dp, dt, strict=True):
            np.minimum(z, (D[pn, pa] @ (hv if k == 0 else fv).T).min(1) + o[pn, pa], out=z)
        out[pn, pa] = z < 0.0
    return out


# --------------------------------------------------------------------------- a scene's pairs
def analysis_angles(stored) -> np.ndarray:
    """The approach angles (A,) float64 a label file's float32 ``approach_angles`` stand for: the
    analysis' evenly spaced angles (:func:`datagen.geometry.approach_angles`) where the file's are
    exactly those rounded to float32, else the file's as stored. The hand poses are then the very
    poses the analysis asked about the object alone, and the collision checks see evenly spaced
    angles (their certificates' fast path: runs of angles instead of every angle tried)."""
    a = np.asarray(stored)
    nominal = geo.approach_angles(len(a))
    if a.ndim == 1 and np.array_equal(a.astype(np.float32), nominal.astype(np.float32)):
        return nominal
    return a.astype(np.float64)


def scene_pairs(cfg, records, labels, drop, rng, gripper) -> dict:
    """Labelled pairs of the kept objects in the world frame, with kinds and approach_free.

    Returns arrays p1, p2, n1, n2 (M,3) float64, object (M,) int (index among the kept
    objects), kind (M,) uint8, quality (M,) float32, approach_free (M,A) bool, angle_trials and
    angle_success (M,A) uint8 (the label file's ``physics/trials`` and ``physics/success`` of the
    pair's row; 0 for re-paired pairs), angles (A,), and T0 (M,4,4) the world grasp frame at
    angle 0 (the object-frame reference of the label files, carried by the pose; approach angle
    a is T0 turned by angles[a] about its y axis)."""
    kept = np.flatnonzero(drop.kept)
    angles = None
    keys = "p1 p2 n1 n2 object label tried quality repaired T0 good trials success own_free own_known"
    parts = {k: [] for k in keys.split()}
    threshold = cfg.label.quality_threshold
    for new_k, k in enumerate(kept):  # loop over objects; each object's pairs are vectorised
        rec = records[k]
        lab = labels[rec.id]
        a = analysis_angles(lab["approach_angles"])
        if angles is None:
            angles = a
        elif a.shape != angles.shape or not np.allclose(a, angles):
            raise SkipUnit(
                f"label files disagree on approach_angles ({rec.id}: {len(a)} angles, "
                f"others: {len(angles)}); re-run stage=analyze with one setting"
            )
        T = drop.T_world_object[k]
        rows = np.flatnonzero(lab["tried"])
        p1, p2, n1, n2 = transfer_pairs(T, lab["p1"][rows], lab["p2"][rows], lab["n1"][rows], lab["n2"][rows])
        # Grasp frames at angle 0 built in the object frame and carried by the pose, so angle
        # index a means the same hand pose here as in the label file's physics/* columns.
        parts["T0"].append(T @ geo.grasp_frames(lab["p1"][rows], lab["p2"][rows], np.zeros(1))[:, 0])
        trials, success = lab["physics/trials"][rows], lab["physics/success"][rows]
        parts["good"].append((trials > 0) & (success >= threshold * np.maximum(trials, 1)))
        parts["trials"].append(trials.astype(np.uint8)), parts["success"].append(success.astype(np.uint8))
        parts["p1"].append(p1), parts["p2"].append(p2), parts["n1"].append(n1), parts["n2"].append(n2)
        parts["object"].append(np.full(len(rows), new_k))
        parts["label"].append(lab["label"][rows]), parts["tried"].append(np.ones(len(rows), bool))
        parts["quality"].append(lab["quality"][rows].astype(np.float32))
        parts["repaired"].append(np.zeros(len(rows), bool))
        # the hand against this object alone at every angle, when the label file carries its
        # analysis' answer made under this run's settings (load_labels): the same poses in the
        # object's frame, so the own-object check below is not asked again
        own = lab.get("collision_free")
        parts["own_known"].append(np.full(len(rows), own is not None))
        parts["own_free"].append(own[rows] if own is not None else np.ones((len(rows), len(a)), bool))
        # re-paired negatives: positive first contacts with another contact of this object
        pos = np.flatnonzero(lab["label"])
        R = min(cfg.scenes.repaired_per_object, len(pos))
        if R > 0:
            src = rng.choice(pos, size=R, replace=False)
            pool_p = np.concatenate([lab["p1"], lab["p2"]])
            pool_n = np.concatenate([lab["n1"], lab["n2"]])
            g = geo.normalize(lab["p2"][src].astype(np.float64) - lab["p1"][src])
            sel, q, nq = repair_contacts(
                lab["p1"][src],
                lab["n1"][src],
                g,
                pool_p,
                pool_n,
                rng,
                min_width_m=cfg.analyze.min_width_m,
                max_width_m=gripper.max_opening_m,
                antipodal_max=cfg.scenes.repaired_antipodal_max,
                min_angle_deg=cfg.scenes.repaired_min_angle_deg,
            )
            rp1, rq, rn1, rnq = transfer_pairs(T, lab["p1"][src][sel], q, lab["n1"][src][sel], nq)
            parts["p1"].append(rp1), parts["p2"].append(rq), parts["n1"].append(rn1), parts["n2"].append(rnq)
            parts["object"].append(np.full(len(sel), new_k))
            parts["label"].append(np.zeros(len(sel), bool)), parts["tried"].append(np.zeros(len(sel), bool))
            parts["quality"].append(np.zeros(len(sel), np.float32))
            parts["repaired"].append(np.ones(len(sel), bool))
            parts["T0"].append(T @ geo.grasp_frames(lab["p1"][src][sel], q, np.zeros(1))[:, 0])
            parts["good"].append(np.zeros((len(sel), len(a)), bool))
            parts["trials"].append(np.zeros((len(sel), len(a)), np.uint8))
            parts["success"].append(np.zeros((len(sel), len(a)), np.uint8))
            parts["own_known"].append(np.zeros(len(sel), bool))  # new pairs: never analysed
            parts["own_free"].append(np.ones((len(sel), len(a)), bool))
    if angles is None:
        angles = np.zeros(0)
    empty = {"p1": (0, 3), "p2": (0, 3), "n1": (0, 3), "n2": (0, 3), "T0": (0, 4, 4)}
    empty.update({k: (0, len(angles)) for k in ("good", "trials", "success", "own_free")})
    cat = {k: (np.concatenate(v) if v else np.zeros(empty.get(k, 0))) for k, v in parts.items()}
    M = len(cat["p1"])
    approach_free = np.zeros((M, len(angles)), dtype=bool)
    if M and len(angles):
        T0 = cat["T0"]
        # the hand approaches open by the clearance on each side, as in the per-object analysis
        width = np.minimum(np.linalg.norm(cat["p2"] - cat["p1"], axis=1) + 2 * cfg.gripper.clearance_m, gripper.max_opening_m)
        # the scene check decides the kind of physically good pairs; the others are negatives
        # whatever it says, so they are checked only on request (else approach_free is False)
        checked = np.flatnonzero(cat["label"] | bool(cfg.scenes.check_negatives))
        approach_free[checked] = ~below_floor(gripper, T0[checked], angles, width[checked]) & cat["own_free"][checked]
        todo = np.flatnonzero(approach_free.any(axis=1))
        if len(todo):
            # each check is asked only the poses still free: a pose's answer is the OR over the
            # floor, the walls and the objects, so one that collides needs no further answer
            approach_free[todo] &= ~wall_checker(gripper, tuple(cfg.scenes.tray_size_m)).grasp_collisions(
                T0[todo], angles, width[todo], poses=approach_free[todo]
            )
        # objects one by one, each in its own frame with a checker built once per process: the
        # result is the OR over environment items either way, and no per-scene set-up is needed.
        # Each pair meets its own object first (the hand is around it: most collisions are
        # there, ~20 % fewer poses left to ask the others), then the other objects; a pair
        # whose label file carried its own-object answer (own_known) was given it above
        reach = hand_reach_m(gripper)
        centre_dist = np.linalg.norm(T0[:, None, :3, 3] - drop.T_world_object[kept][None, :, :3, 3], axis=-1)  # (M,K)
        known = np.asarray(cat["own_known"], dtype=bool)
        for own_first in (True, False):
            for new_k, k in enumerate(kept):
                rec = records[k]
                own = cat["object"] == new_k
                near = (own & ~known if own_first else ~own) & (centre_dist[:, new_k] <= reach + bounding_radius(rec))
                todo = np.flatnonzero(near & approach_free.any(axis=1))
                if len(todo):
                    checker = object_checker(gripper, rec, cfg.analyze.collision_geometry, cfg.analyze.cover_spacing_m)
                    T_og = geo.invert(drop.T_world_object[k]) @ T0[todo]
                    approach_free[todo] &= ~checker.grasp_collisions(T_og, angles, width[todo], poses=approach_free[todo])
    kind = assign_kinds(cat["label"], cat["tried"], approach_free, cat["good"])
    kind[cat["repaired"]] = KIND_REPAIRED
    keep = kind != 255
    return {
        "p1": cat["p1"][keep],
        "p2": cat["p2"][keep],
        "n1": cat["n1"][keep],
        "n2": cat["n2"][keep],
        "object": cat["object"][keep].astype(np.int16),
        "kind": kind[keep],
        "quality": cat["quality"][keep].astype(np.float32),
        "approach_free": approach_free[keep],
        "angle_trials": cat["trials"][keep].astype(np.uint8),
        "angle_success": cat["success"][keep].astype(np.uint8),
        "T0": cat["T0"][keep],
        "angles": angles.astype(np.float32),
    }


WALL_COVER_SPACING_M = 0.01  # the walls' FCL fallback checker's points: built once, never read


@lru_cache(maxsize=4)
def wall_checker(gripper, tray_size_m: tuple) -> BoxChecker:
    """A checker holding the tray walls, built once per process: they are the same in every
    scene. The walls are boxes aligned with the world's axes, so the hand's triangles meet them
    directly (:class:`datagen.collision.boxes.BoxChecker`, plain FCL's answers)."""
    import mujoco

    model = mujoco.MjModel.from_xml_string(world(tray(tray_size_m)))
    walls, transforms = tray_walls(model)
    return BoxChecker(gripper, walls, transforms, fallback_cover_spacing_m=WALL_COVER_SPACING_M)


_OBJECT_CHECKERS: dict = {}
OBJECT_CHECKERS_MAX = 256  # checkers kept per process (one per object and setting)


def object_checker(gripper, rec, geometry: str, cover_spacing_m: float):
    """A checker holding one object in its own frame (visual mesh or hulls, as the analysis),
    built once per process and object: objects recur across scenes and shards."""

    key = (gripper, str(rec.dir), rec.content_hash, geometry, float(cover_spacing_m))
    checker = _OBJECT_CHECKERS.get(key)
    if checker is None:
        if len(_OBJECT_CHECKERS) >= OBJECT_CHECKERS_MAX:
            _OBJECT_CHECKERS.pop(next(iter(_OBJECT_CHECKERS)))
        checker = HandCollisionChecker(gripper, cover_spacing_m=cover_spacing_m)
        checker.set_environment([rec.load_hulls() if geometry == "hulls" else rec.load_mesh()])
        _OBJECT_CHECKERS[key] = checker
    return checker
