"""What the eval does at a "no grasp" stop besides stopping (``eval.on_no_grasp``).

The plain protocol ends a clutter-removal round (or a single-grasp scene) when the detector
finds no grasp while objects are left (:mod:`training.evaluate`). A real system would not stop
there; ``eval.on_no_grasp`` says what it does instead, reported *beside* the plain protocol
(the plain figures are those of the round up to its first stop, unchanged):

* ``stop`` (default): nothing, the plain protocol alone;
* ``neighbour``: grasp the object that blocks the best candidates' approaches. The detection
  that found no grasp hands on its best blocked candidates (:attr:`training.approach.Grasps.blocked`);
  their sparse screen points (:func:`training.approach.screen_points`) that fall in observed
  occupied space of the volume are attributed to the object whose true surface is nearest
  (within :data:`BLOCKER_RADIUS_M`; the simulator's object identity stands in for a real
  system's instance segmentation), a candidate's own object (nearest its grasp centre) left
  out; the blocker is the object blocking the best-ranked candidate that any other object
  blocks (:func:`blocking_object`). The same method's detector then runs again on the same
  volume with its candidates restricted to that object's region (its posed bounding box grown
  by :data:`FOCUS_PAD_M`, :func:`focus_box`; the detector's ``focus``): the candidates the
  blocked pairs had crowded out of the candidate budget get their approach checked. Its best
  grasp is executed as an attempt; where it finds none, the next blocking object is tried (by
  the best candidate each blocks, at most :data:`NEIGHBOURS_TRIED`). Detectors without a candidate stage to restrict (VGN, VPN,
  the pretrained Contact-GraspNet) have no ``focus``: the option says so and does nothing;
* ``view``: take one more depth view where the best candidates are blocked by space no view has
  seen (:func:`unobserved_view`: the best candidate whose approach at some angle is stopped only
  in unobserved space, not by anything a view cannot change, looked at from back along that
  approach), fuse it into the volume and detect again; its best grasp is executed as an attempt.
  For the detectors that read the volume (the pretrained Contact-GraspNet reads its depth views
  and is not given the extra one: the option says so and does nothing);
* ``push``: push an object stuck at the tray wall away from it. The objects whose best blocked
  candidates the wall stopped (their screen points not free beside the volume, where the walls
  stand: :func:`wall_blocked_objects`, each candidate's own object the nearest to its centre),
  then those whose true mesh comes within :data:`NEAR_WALL_M` of a wall's inner face (nearest
  first): the first with a collision-free push start (:func:`push_start`, checked on the true
  scene: walls, objects, floor) is pushed by the closed fingers ``eval.push_m`` along the wall's inward
  normal at the object's height (:meth:`datagen.world.ClutterWorld.push`, simulated in MuJoCo as
  the grasps are); the round then goes on with a fresh detection. An object against the wall
  leaves no room for the fingers beside it; with ``eval.push_from=side_top`` such an object
  is pushed from its top instead (:func:`top_frames`): the closed fingers come down on its wall
  side until their lowest point is :data:`TOP_PRESS_M` below the highest surface under them and
  move off the wall from there (a rounded top is pushed down and away, the way a hand rolls a
  ball off a wall; a flat top is only rubbed, friction being alike on both sides of it). With
  ``eval.push_skip_unmoved`` an object a push of the round left in place (moved off its wall less
  than :data:`LEFT_IN_PLACE_M`) is not pushed again in that round: the next object at a wall is.

Heavy imports (scipy, trimesh) are inside the functions.
"""

from __future__ import annotations

import numpy as np

from datagen import geometry as geo
from training.approach import GripperPoints, screen_points

BLOCKER_RADIUS_M = 0.02  # a blocked screen point is attributed to an object whose surface is this near
SURFACE_SAMPLES = 600  # true-surface samples per object for that attribution
FOCUS_PAD_M = 0.005  # the neighbour's region: its posed bounding box grown by this
NEIGHBOURS_TRIED = 3  # blocking objects tried in turn until the detector grasps one
NEAR_WALL_M = 0.02  # an object this near a wall's inner face is "at the wall" (push)
PUSH_CLEARANCE_M = 0.003  # the closed fingers start this far from the object's wall-side extent
PUSH_MIN_TIP_Z_M = 0.012  # the fingertip centre at least this high (the pads reach 9 mm below it)
LEFT_IN_PLACE_M = 0.005  # a push that moved its object less than this off the wall left it in place
TOP_PRESS_M = 0.004  # push from the top: the fingers' lowest point this far below the surface under them
TOP_CLEAR_M = 0.002  # its descent is checked free down to this far above that surface
TOP_INSETS_M = (0.012, 0.016, 0.020)  # the fingers' centre this far inside the object's wall-side extent
SIGHT_MARGIN_VOXELS = 1.5  # view: the line of sight is checked up to this many voxels short of its target


# --------------------------------------------------------------------------- neighbour
def _object_surfaces(world, seed: int = 0):
    """(points (N,3), owner (N,) object index) sampled on the true posed meshes of the objects left."""
    import trimesh

    meshes, idx = world.true_meshes()
    pts, own = [], []
    for mesh, k in zip(meshes, idx, strict=True):  # objects left (few)
        p, _ = trimesh.sample.sample_surface(mesh, SURFACE_SAMPLES, seed=seed)
        pts.append(np.asarray(p, dtype=np.float64))
        own.append(np.full(len(p), int(k)))
    if not pts:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    return np.concatenate(pts), np.concatenate(own)


def _pose_screen(volume, points: GripperPoints, blocked, max_angles: int) -> dict:
    """The blocked candidates at up to ``max_angles`` of their approach angles, per pose and
    sparse screen point: ``frames`` (C,A,4,4), ``pts`` (C,A,P,3), and (C,A,P) bool masks
    ``stopped`` (not free, above the floor), ``floor`` (not free, at or below the floor),
    ``occupied`` (stopped in observed occupied space of the volume) and ``wall`` (stopped beside
    the volume's xy extent, where the tray walls stand)."""
    frames, opening = blocked
    C, A = frames.shape[:2]
    frames = frames[:, :: max(1, -(-A // max_angles))]
    A = frames.shape[1]
    pts = screen_points(points, frames.reshape(C * A, 4, 4), np.repeat(np.asarray(opening, dtype=np.float64), A))
    not_free = ~volume.free(pts)
    above = pts[..., 2] >= volume.floor_z + 0.5 * volume.voxel_size_m
    stopped = not_free & above
    xy_in = np.all((pts[..., :2] >= volume.origin[:2]) & (pts[..., :2] <= volume.upper[:2]), axis=-1)
    occupied = stopped & volume.contains(pts)
    if volume.weight is not None:  # what the views saw to be occupied, not unobserved space
        occupied &= volume.observed(pts) > 0.5
    P = pts.shape[1]
    return {
        "frames": frames,
        "pts": pts.reshape(C, A, P, 3),
        "stopped": stopped.reshape(C, A, P),
        "floor": (not_free & ~above).reshape(C, A, P),
        "occupied": occupied.reshape(C, A, P),
        "wall": (stopped & ~xy_in).reshape(C, A, P),
    }


def _screened(world, volume, points: GripperPoints, blocked, max_angles: int):
    """The blocked candidates' sparse screen points and what stops them: (occupied (C,Q) bool:
    in observed occupied space of the volume above the floor, wall (C,Q) bool: not free beside
    the volume's xy extent (where the tray walls stand), pts (C,Q,3), own (C,) each candidate's
    own object, the surface tree and its owners), or None without objects."""
    from scipy.spatial import cKDTree

    s = _pose_screen(volume, points, blocked, max_angles)
    surf, owner = _object_surfaces(world)
    if not len(surf):
        return None
    tree = cKDTree(surf)
    own = owner[tree.query(s["frames"][:, 0, :3, 3])[1]]
    C = len(own)
    return s["occupied"].reshape(C, -1), s["wall"].reshape(C, -1), s["pts"].reshape(C, -1, 3), own, tree, owner


def blocking_object(world, volume, points: GripperPoints, blocked, max_angles: int = 8) -> dict:
    """The object whose body blocks the best blocked candidates' approaches (module docstring).

    ``blocked``: ``(frames (C,A,4,4), opening_m (C,))``, best first (``Grasps.blocked``).
    Returns ``{"object": index or -1, "candidate": the rank of the candidate it blocks (or -1),
    "votes": {object index: blocked screen points over the candidates}, "order": every blocking
    object, by the best candidate it blocks, then by its votes (``object`` first)}``."""
    out: dict = {"object": -1, "candidate": -1, "votes": {}, "order": []}
    if blocked is None or not len(blocked[0]):
        return out
    got = _screened(world, volume, points, blocked, max_angles)
    if got is None:
        return out
    occupied, _, pts, own, tree, owner = got
    C = len(own)
    dist, near = tree.query(pts.reshape(-1, 3))
    who = np.where(occupied.reshape(-1) & (dist <= BLOCKER_RADIUS_M), owner[near], -1).reshape(occupied.shape)
    K = len(world.records)
    counts = (who[..., None] == np.arange(K)).sum(axis=1)  # (C,K) blocked points per object
    counts[np.arange(C), own] = 0
    votes = counts.sum(axis=0)
    out["votes"] = {int(k): int(v) for k, v in enumerate(votes) if v}
    hit = np.flatnonzero(counts.any(axis=1))
    if len(hit):
        c = int(hit[0])
        out["candidate"], out["object"] = c, int(np.argmax(counts[c]))
        # every blocking object by the best candidate it blocks, then by its blocked points
        first = np.where(counts > 0, np.arange(C)[:, None], C).min(axis=0)  # (K,)
        blockers = np.flatnonzero(votes)
        order = [int(k) for k in blockers[np.lexsort((-votes[blockers], first[blockers]))]]
        out["order"] = [out["object"]] + [k for k in order if k != out["object"]]
    return out


def wall_blocked_objects(world, volume, points: GripperPoints, blocked, max_angles: int = 8) -> list[int]:
    """The objects whose best candidates' approaches the tray wall blocks (screen points not free
    beside the volume's xy extent), by the best such candidate, each once; [] without any."""
    if blocked is None or not len(blocked[0]):
        return []
    got = _screened(world, volume, points, blocked, max_angles)
    if got is None:
        return []
    _, wall, _, own, _, _ = got
    return [int(k) for k in dict.fromkeys(own[wall.any(axis=1)].tolist())]


def focus_box(world, k: int, pad_m: float = FOCUS_PAD_M):
    """``f(points (N,3)) -> (N,) bool``: inside object ``k``'s posed bounding box grown by ``pad_m``."""
    meshes, _ = world.true_meshes(np.arange(len(world.records)) == k)
    lo, hi = meshes[0].bounds[0] - pad_m, meshes[0].bounds[1] + pad_m

    def inside(p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
        return np.all((p >= lo) & (p <= hi), axis=1)

    return inside


# --------------------------------------------------------------------------- view
def unobserved_view(volume, points: GripperPoints, blocked, camera, max_angles: int = 16) -> dict:
    """The one more depth view that could free the best candidate blocked only in unobserved
    space (``eval.on_no_grasp=view``).

    ``blocked``: ``(frames (C,A,4,4), opening_m (C,))``, best first (``Grasps.blocked``). A pose
    of a candidate qualifies when some of its sparse screen points are stopped in space no view
    has seen and none is stopped by what a view cannot change: observed occupied space, the
    floor, the walls (:func:`_pose_screen`). Its target is the mean of those unobserved points,
    its view direction back along its approach, tilted up to the camera config's largest polar
    angle from vertical where it is lower, the camera at the middle of the config's radius range;
    and the camera must see the target: no observed occupied space on the line of sight short of
    :data:`SIGHT_MARGIN_VOXELS` voxels before the target (space inside an object is
    unobserved too, and no view shows it). The first pose that passes (best candidate first, then
    its angles in order) is taken. Returns ``{"candidate": rank or -1, "angle", "target" (3,),
    "T_world_camera" (4,4), "unobserved_points", "reason"}``."""
    out: dict = {"candidate": -1}
    if blocked is None or not len(blocked[0]):
        out["reason"] = "no candidate reached the approach screen"
        return out
    s = _pose_screen(volume, points, blocked, max_angles)
    unobserved = s["stopped"] & ~s["occupied"] & ~s["wall"]
    fixed = (s["occupied"] | s["wall"] | s["floor"]).any(axis=-1)
    hit = np.argwhere(unobserved.any(axis=-1) & ~fixed)  # (H,2) poses, best candidate first
    if not len(hit):
        out["reason"] = "no blocked candidate is blocked by unobserved space alone"
        return out
    c, a = hit[:, 0], hit[:, 1]
    m = unobserved[c, a]  # (H,P)
    target = (s["pts"][c, a] * m[..., None]).sum(axis=1) / m.sum(axis=1, keepdims=True)
    back = -s["frames"][c, a, :3, 2]  # from the target back along the approach
    polar_max = np.radians(float(max(camera.polar_deg)))
    low = np.arccos(np.clip(back[:, 2], -1.0, 1.0)) > polar_max
    horizontal = np.linalg.norm(back[:, :2], axis=1, keepdims=True)
    az = np.where(horizontal > 1e-9, back[:, :2] / np.maximum(horizontal, 1e-12), [1.0, 0.0])
    tilted = np.concatenate([np.sin(polar_max) * az, np.full((len(az), 1), np.cos(polar_max))], axis=1)
    back = np.where(low[:, None], tilted, back)
    dist = 0.5 * (float(min(camera.radius_m)) + float(max(camera.radius_m)))
    eye = target + dist * back
    # the line of sight, every half voxel from the eye to SIGHT_MARGIN_VOXELS short of the target
    near = SIGHT_MARGIN_VOXELS * volume.voxel_size_m
    steps = np.arange(0.0, dist - near, 0.5 * volume.voxel_size_m)
    ray = eye[:, None] - steps[None, :, None] * back[:, None]  # (H,S,3)
    seen_occupied = volume.contains(ray) & (volume.observed(ray) > 0.5) & ~volume.free(ray)
    clear = np.flatnonzero(~seen_occupied.any(axis=1))
    if not len(clear):
        out["reason"] = "no view sees the unobserved space that blocks them (inside an object, or behind one)"
        return out
    h = int(clear[0])
    out.update(
        candidate=int(c[h]),
        angle=int(a[h]),
        target=target[h],
        T_world_camera=geo.look_at(eye[h], target[h]),
        unobserved_points=int(m[h].sum()),
    )
    return out


# --------------------------------------------------------------------------- push
def wall_gaps(world) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per object left: (index (L,), gap to the nearest wall's inner face (L,) m, that wall's
    inward normal (L,3)), from the true posed meshes; the tray's walls stand at +-half its size."""
    half = 0.5 * np.asarray(world.cfg.scenes.tray_size_m, dtype=np.float64)
    meshes, idx = world.true_meshes()
    normals = np.array([[-1.0, 0, 0], [1.0, 0, 0], [0, -1.0, 0], [0, 1.0, 0]])  # +x, -x, +y, -y walls
    gaps = np.array(
        [
            [
                half[0] - m.vertices[:, 0].max(),
                m.vertices[:, 0].min() + half[0],
                half[1] - m.vertices[:, 1].max(),
                m.vertices[:, 1].min() + half[1],
            ]
            for m in meshes
        ]
    ).reshape(-1, 4)
    w = np.argmin(gaps, axis=1) if len(gaps) else np.zeros(0, dtype=np.int64)
    return idx, gaps[np.arange(len(w)), w], normals[w]


def _wall_side(world, k: int, normal: np.ndarray) -> tuple:
    """What a push start of object ``k`` off the wall with inward normal ``normal`` is built from:
    (its true posed mesh, the normal n (3,), the wall's tangent (3,), the mesh's box centre (3,),
    its extent towards the wall from that centre, a third of its width along the wall, and the
    grasp frame's rotation (3,3): approach straight down, the closed fingers' pads along n)."""
    meshes, _ = world.true_meshes(np.arange(len(world.records)) == k)
    v = meshes[0].vertices
    n = np.asarray(normal, dtype=np.float64)
    tangent = np.array([-n[1], n[0], 0.0])
    centre = 0.5 * (v.min(axis=0) + v.max(axis=0))
    reach = float(np.max(-(v - centre) @ n))  # the object's extent towards the wall
    side = float(np.ptp(v @ tangent)) / 3.0
    zaxis = np.array([0.0, 0.0, -1.0])
    return meshes[0], n, tangent, centre, reach, side, np.stack([n, np.cross(zaxis, n), zaxis], axis=1)


def push_frames(world, k: int, normal: np.ndarray, heights: int = 6) -> np.ndarray:
    """(3H,4,4) push starts (grasp frames, fingertip centre) for object ``k`` and the inward
    normal of its wall: approach straight down, the closed fingers' side (the pads' width, along
    x) facing the object, :data:`PUSH_CLEARANCE_M` beyond its wall-side extent or, where the wall
    leaves less room, as far from the wall as the fingers' half width allows; at heights from the
    object's middle up to 5 mm below its top, middle first, in front of the object's centre and
    then a third of its width to either side along the wall (an irregular object touching the
    wall at one place leaves room beside it)."""
    mesh, n, tangent, centre, reach, side, R = _wall_side(world, k, normal)
    v = mesh.vertices
    hx = float(np.abs(GripperPoints(world.gripper, 0.003).finger[:, 0]).max())  # the closed fingers' half width along x
    half = 0.5 * np.asarray(world.cfg.scenes.tray_size_m, dtype=np.float64)
    wall = -half @ np.abs(n[:2])  # the wall's inner face, along n from the tray centre
    xy = centre[:2] - (reach + hx + PUSH_CLEARANCE_M) * n[:2]
    xy += float(max(0.0, float(wall) + hx + 0.002 - float(xy @ n[:2]))) * n[:2]
    xy = xy[None] + np.array([0.0, side, -side])[:, None] * tangent[None, :2]  # (3,2)
    z_lo = max(0.5 * (v[:, 2].min() + v[:, 2].max()), PUSH_MIN_TIP_Z_M)
    z = np.linspace(z_lo, max(z_lo, v[:, 2].max() - 0.005), heights)
    pos = np.concatenate([np.repeat(xy, heights, axis=0), np.tile(z, 3)[:, None]], axis=1)  # (3H,3)
    return geo.make_transform(np.broadcast_to(R, (len(pos), 3, 3)), pos)


def top_frames(world, k: int, normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Push starts on the top of object ``k`` for the inward normal of its wall: ``(pressed
    (S,4,4), above (S,4,4))`` grasp frames (fingertip centre, approach straight down, the closed
    fingers' pads facing along the normal as in :func:`push_frames`). The fingers' centre stands
    :data:`TOP_INSETS_M` inside the object's wall-side extent, in front of its centre and a third
    of its width to either side along the wall; ``pressed`` puts the fingers' lowest point
    :data:`TOP_PRESS_M` below the highest point of the true surface under their footprint (rays
    straight down), ``above`` :data:`TOP_CLEAR_M` above it (the pose whose descent is checked).
    Starts where no ray meets the object are left out."""
    g = world.gripper
    mesh, n, tangent, centre, reach, side, R = _wall_side(world, k, normal)
    v = mesh.vertices
    # the closed fingers in the grasp frame: half sizes of their footprint, their reach below the tip centre
    fp = GripperPoints(g, 0.003).finger @ g.T_grasp_hand[:3, :3].T + g.T_grasp_hand[:3, 3]
    hx, hy, below = float(np.abs(fp[:, 0]).max()), float(np.abs(fp[:, 1]).max()), float(fp[:, 2].max())
    gx, gy = np.meshgrid(np.linspace(-hx, hx, 7), np.linspace(-hy, hy, 11), indexing="ij")
    foot = gx.reshape(-1, 1) * n[None, :2] + gy.reshape(-1, 1) * tangent[None, :2]  # (F,2)
    inset = np.asarray(TOP_INSETS_M, dtype=np.float64)
    xy = centre[None, :2] - (reach - inset)[:, None] * n[None, :2]  # (I,2)
    xy = (xy[:, None] + np.array([0.0, side, -side])[None, :, None] * tangent[None, None, :2]).reshape(-1, 2)  # (S,2)
    P = (xy[:, None] + foot[None]).reshape(-1, 2)
    origins = np.concatenate([P, np.full((len(P), 1), v[:, 2].max() + 0.05)], axis=1)
    loc, ray, _ = mesh.ray.intersects_location(origins, np.tile([0.0, 0.0, -1.0], (len(P), 1)), multiple_hits=False)
    top = np.full(len(P), -np.inf)
    np.maximum.at(top, ray, loc[:, 2])
    top = top.reshape(len(xy), len(foot)).max(axis=1)
    keep = np.isfinite(top)
    xy, top = xy[keep], top[keep]
    R = np.broadcast_to(R, (len(xy), 3, 3))
    z = np.maximum(top + below - TOP_PRESS_M, PUSH_MIN_TIP_Z_M)
    pressed = geo.make_transform(R, np.concatenate([xy, z[:, None]], axis=1))
    above = geo.make_transform(R, np.concatenate([xy, (top + below + TOP_CLEAR_M)[:, None]], axis=1))
    return pressed, above


def free_descent(world, checker, T: np.ndarray, steps: int = 6) -> np.ndarray:
    """(H,) bool: the closed hand free in the true scene (walls, objects, floor) at each start
    ``T`` (H,4,4) and on its way down from ``approach_m`` above it (``steps`` poses)."""
    from datagen.pairs import below_floor

    H = len(T)
    lift = np.linspace(0.0, world.motion.approach_m, steps)
    P = np.repeat(T[:, None], steps, axis=1).copy()
    P[..., 2, 3] += lift[None, :]
    flat = P.reshape(H * steps, 4, 4)
    zero = np.zeros(len(flat))
    checker.set_environment(*world.environment())
    hit = checker.in_collision(world.gripper.hand_poses(flat), zero)
    hit |= below_floor(world.gripper, flat, np.zeros(1), zero)[:, 0]
    return ~hit.reshape(H, steps).any(axis=1)


def push_start(world, first: list[int] | tuple = (), top: bool = False, skip=()) -> dict:
    """The push to make: ``{"object": index or -1, "gap_m", "normal", "T_world_grasp" (4,4) or
    None, "start": "side" | "top" | None, "at_wall": objects considered, "skipped": objects at a
    wall left out}``. The objects ``first`` (those whose best candidates the wall blocked,
    :func:`wall_blocked_objects`) are tried first, then those within :data:`NEAR_WALL_M` of a
    wall, nearest first; the first with a free start is pushed along its nearest wall's inward
    normal. With ``top``, an object without a free start beside it is offered its top starts
    (:func:`top_frames`) before the next one. Objects in ``skip`` (world indices: those an
    earlier push left in place, ``eval.push_skip_unmoved``) are not considered."""
    from datagen.collision import HandCollisionChecker

    checker = HandCollisionChecker(world.gripper)  # its own: the world's checker caches its scene
    idx, gap, normal = wall_gaps(world)
    row = {int(k): i for i, k in enumerate(idx)}
    order = np.argsort(gap, kind="stable")
    near = [int(idx[i]) for i in order if gap[i] <= NEAR_WALL_M]
    skip = {int(k) for k in skip}
    candidates = list(dict.fromkeys([int(k) for k in first if int(k) in row] + near))
    at = [row[k] for k in candidates if k not in skip]
    out: dict = {
        "object": -1,
        "gap_m": None,
        "normal": None,
        "T_world_grasp": None,
        "start": None,
        "at_wall": len(at),
        "skipped": len(candidates) - len(at),
    }
    for i in at:  # the objects at a wall (few), in that order
        T = push_frames(world, int(idx[i]), normal[i])
        ok = free_descent(world, checker, T)
        start = "side"
        if not ok.any() and top:
            T, above = top_frames(world, int(idx[i]), normal[i])
            ok = free_descent(world, checker, above) if len(T) else np.zeros(0, bool)
            start = "top"
        if ok.any():
            out.update(
                object=int(idx[i]), gap_m=float(gap[i]), normal=normal[i], T_world_grasp=T[int(np.argmax(ok))], start=start
            )
            return out
    return out
