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
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from datagen import geometry as geo
from datagen.gripper import collision_meshes

EPS_M = 1e-7  # margin for float rounding in both certificates (m)
PARTS = ("palm", "left", "right")
_TWO_PI = 2.0 * np.pi


# --------------------------------------------------------------------------- small helpers
def mesh_bvh(vertices, faces):
    """An FCL ``BVHModel`` of a triangle mesh: vertices (V,3) float64, faces (F,3) int."""
    import fcl

    m = fcl.BVHModel()
    m.beginModel(len(vertices), len(faces))
    m.addSubModel(np.ascontiguousarray(vertices, dtype=np.float64), np.ascontiguousarray(faces, dtype=np.int32))
    m.endModel()
    return m


def _fcl_transform(T):
    import fcl

    return fcl.Transform(np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]))


def _collide(o1, o2) -> bool:
    import fcl

    return fcl.collide(o1, o2, fcl.CollisionRequest(), fcl.CollisionResult()) > 0


def rot_y(angles) -> np.ndarray:
    """(A,) radians -> (A,4,4) rotations about y: the approach angle about the grasp axis."""
    a = np.asarray(angles, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 2], R[..., 1, 1], R[..., 2, 0], R[..., 2, 2] = c, s, 1.0, -s, c
    return geo.make_transform(R, np.zeros(a.shape + (3,)))


def covering_radius(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Largest distance from a point of any triangle to the nearest of its three vertices (m).

    Exact: the maximum of the lower envelope of the three distance functions over a triangle
    lies at the circumcentre (when inside) or where a perpendicular bisector crosses an edge."""
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]  # (F,3,3)
    if len(tri) == 0:
        return 0.0
    cands = []
    for i, j in ((0, 1), (0, 2), (1, 2)):  # bisector of vertices i, j ...
        for e0, e1 in ((0, 1), (1, 2), (2, 0)):  # ... crossing edge e0 -> e1
            P0, D = tri[:, e0], tri[:, e1] - tri[:, e0]
            Vi, Vj = tri[:, i], tri[:, j]
            # |P0 + sD - Vi|^2 = |P0 + sD - Vj|^2 is linear in s
            num = np.sum(Vj * Vj - Vi * Vi, -1) - 2 * np.sum(P0 * (Vj - Vi), -1)
            den = 2 * np.sum(D * (Vj - Vi), -1)
            with np.errstate(divide="ignore", invalid="ignore"):
                s = np.clip(np.where(np.abs(den) > 1e-300, num / den, 0.5), 0.0, 1.0)
            cands.append(P0 + s[:, None] * D)
    # circumcentre, kept only when inside the triangle (barycentric >= 0)
    a, b = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    axb = np.cross(a, b)
    den = 2 * np.sum(axb * axb, -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        cc = (
            tri[:, 0]
            + (np.cross(axb, a) * np.sum(b * b, -1)[:, None] + np.cross(b, axb) * np.sum(a * a, -1)[:, None]) / den[:, None]
        )
    cc = np.where(np.isfinite(cc), cc, tri[:, 0])
    n_inside = np.stack([np.sum(np.cross(tri[:, (k + 1) % 3] - tri[:, k], cc - tri[:, k]) * axb, -1) for k in range(3)], -1)
    cands.append(np.where((n_inside >= 0).all(-1)[:, None], cc, tri[:, 0]))
    C = np.stack(cands, 1)  # (F,K,3)
    d = np.linalg.norm(C[:, :, None, :] - tri[:, None, :, :], axis=-1).min(-1)  # (F,K)
    return float(d.max())


def _components(vertices, faces) -> tuple[np.ndarray, int]:
    """Connected surface components per face (triangles sharing a vertex position are joined)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    faces = np.asarray(faces)
    _, inv = np.unique(np.asarray(vertices, dtype=np.float64), axis=0, return_inverse=True)
    f = inv.reshape(-1)[faces]
    nv = int(inv.max()) + 1 if len(inv) else 0
    rows = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    cols = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    g = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(nv, nv))
    ncomp, labels = connected_components(g, directed=False)
    return labels[f[:, 0]], int(ncomp)


def _cover(vertices, faces, spacing_m):
    """Cover points (P,3), their component per point (P,), component count, covering radius."""
    import trimesh

    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    face_comp, ncomp = _components(vertices, faces)
    v, f, idx = trimesh.remesh.subdivide_to_size(vertices, faces, max_edge=spacing_m, max_iter=16, return_index=True)
    r = covering_radius(v, f)
    # one point per distinct vertex position that a triangle uses (midpoints come out repeated)
    pts, first, inv = np.unique(v, axis=0, return_index=True, return_inverse=True)
    comp = np.full(len(pts), -1, np.int64)
    comp[inv.reshape(-1)[f.ravel()]] = np.repeat(face_comp[idx], 3)
    used = comp >= 0
    return np.ascontiguousarray(pts[used]), comp[used], ncomp, r


# --------------------------------------------------------------------------- the gripper's parts
def _inner_box(mesh, bvh, extra=None):
    """An axis-aligned box (lo, hi) inside the part's solid, touching none of its triangles.

    The largest-volume box symmetric in x (the grasp-frame arcs assume |x| <= X) inside the
    convex hull of the part, then shrunk about its centre until FCL (box vs the part's BVH)
    finds no triangle touching it and its centre is inside the mesh. ``extra(p) >= 0``: more
    constraints on p = (X, y0, y1, z0, z1), e.g. to hug the face that meets objects first.
    None if that fails. Computed once per gripper."""
    import fcl
    from scipy.optimize import minimize
    from scipy.spatial import ConvexHull

    v = np.asarray(mesh.vertices, dtype=np.float64)
    E = ConvexHull(v).equations  # n.x + e <= 0 inside
    N, d = E[:, :3], -E[:, 3]

    def corner_max(p):  # max of n.x over the box, per plane
        X, y0, y1, z0, z1 = p
        return np.abs(N[:, 0]) * X + np.maximum(N[:, 1] * y0, N[:, 1] * y1) + np.maximum(N[:, 2] * z0, N[:, 2] * z1)

    def neg_log_volume(p):
        return -np.sum(np.log(np.maximum([p[0], p[2] - p[1], p[4] - p[3]], 1e-12)))

    c = v.mean(0)
    x0 = np.array([1e-4, c[1] - 1e-4, c[1] + 1e-4, c[2] - 1e-4, c[2] + 1e-4])
    cons = [
        {"type": "ineq", "fun": lambda p: d - corner_max(p)},
        {"type": "ineq", "fun": lambda p: np.array([p[0], p[2] - p[1], p[4] - p[3]]) - 1e-6},
    ]
    if extra is not None:
        cons.append({"type": "ineq", "fun": extra})
        c = np.array([0.0, *[0.5 * (a + b) for a, b in zip(v.min(0)[1:], v.max(0)[1:], strict=False)]])
        x0 = np.array([1e-4, c[1] - 1e-4, c[1] + 1e-4, c[2] - 1e-4, c[2] + 1e-4])
    res = minimize(neg_log_volume, x0, constraints=cons, method="SLSQP", options=dict(maxiter=500, ftol=1e-14))
    X, y0, y1, z0, z1 = res.x
    lo0, hi0 = np.array([-X, y0, z0]), np.array([X, y1, z1])
    part = fcl.CollisionObject(bvh)

    def clear(scale):
        centre, half = 0.5 * (lo0 + hi0), 0.5 * (hi0 - lo0) * scale
        box = fcl.CollisionObject(fcl.Box(*np.maximum(2 * half, 1e-12)), fcl.Transform(np.eye(3), centre))
        return not _collide(box, part)

    centre = 0.5 * (lo0 + hi0)
    if not (np.all(np.isfinite(res.x)) and bool(mesh.contains(centre[None])[0]) and clear(1e-3)):
        return None
    if clear(1.0):
        good = 1.0
    else:  # the mesh dents into its hull: shrink
        good, bad = 1e-3, 1.0
        for _ in range(40):
            mid = 0.5 * (good + bad)
            good, bad = (mid, bad) if clear(mid) else (good, mid)
    good *= 1.0 - 1e-6  # strictly inside, away from every triangle
    half = 0.5 * (hi0 - lo0) * good
    return centre - half, centre + half


def _slab_boxes(vertices, faces, cuts):
    """AABBs (lo, hi) of the surface between consecutive z ``cuts`` (the pieces cover it all).

    A triangle's piece inside a slab is a polygon whose corners are its vertices in the slab
    and its edges' crossings of the slab planes, so those points bound it exactly."""
    v = np.asarray(vertices, dtype=np.float64)
    e = np.asarray(faces)[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    a, b = v[e[:, 0]], v[e[:, 1]]
    out = []
    for z0, z1 in zip(cuts[:-1], cuts[1:], strict=False):
        pts = [v[(v[:, 2] >= z0) & (v[:, 2] <= z1)]]
        for zc in (z0, z1):
            cross = (a[:, 2] - zc) * (b[:, 2] - zc) < 0
            t = (zc - a[cross, 2]) / (b[cross, 2] - a[cross, 2])
            p = a[cross] + t[:, None] * (b[cross] - a[cross])
            p[:, 2] = zc
            pts.append(p)
        pts = np.vstack(pts)
        if len(pts):
            out.append((pts.min(0), pts.max(0)))
    return out


@dataclass(frozen=True)
class _PartGeometry:
    vertices: np.ndarray
    faces: np.ndarray
    aabb: tuple  # (lo, hi) of the part's vertices, own frame
    outer: list  # [(lo, hi)] boxes whose union holds every triangle, own frame
    inner: list  # [(lo, hi)] boxes inside the solid, touching no triangle, own frame


@lru_cache(maxsize=8)
def _gripper_parts(gripper) -> dict:

    hand, finger = collision_meshes(gripper)
    out = {}
    for name, m in (("palm", hand), ("finger", finger)):
        v = np.asarray(m.vertices, dtype=np.float64)
        f = np.asarray(m.faces, dtype=np.int64)
        lo, hi = v.min(0), v.max(0)
        bvh = mesh_bvh(v, f)
        if name == "palm":
            # the palm narrows towards its front face (+z, where objects meet it): slabs along z
            # follow that taper; a second inner box hugs the front face
            outer = _slab_boxes(v, f, np.linspace(lo[2], hi[2], 9)[[0, 4, 5, 6, 7, 8]])
            extra = lambda p, z=hi[2]: np.array([p[4] - (z - 0.0005)])  # noqa: E731
        else:
            # the finger's pad is its -y face (the left finger's, mirrored for the right one)
            outer = [(lo, hi)]
            extra = lambda p, y=lo[1]: np.array([(y + 0.0005) - p[1]])  # noqa: E731
        inner = [_inner_box(m, bvh), _inner_box(m, bvh, extra)]
        inner = [b for b in inner if b is not None]
        out[name] = _PartGeometry(v, f, (lo, hi), outer, inner)
    return out


@dataclass
class _Level:
    """Spheres covering parts of an item's surface; level 0 is coarse, the last the points."""

    centre: np.ndarray  # (K,3) reference frame
    bound: float | np.ndarray  # (K,) radius holding every surface point the sphere stands for
    geom: np.ndarray  # (K,) radius holding the cover points themselves
    comp: np.ndarray  # (K,) surface component when all members share one, else -1
    child_start: np.ndarray | None = None  # (K,) children in the next level (contiguous)
    child_count: np.ndarray | None = None


@dataclass
class _Item:
    """One environment entry as FCL sees it, with its cover points in a sphere hierarchy."""

    fcl_obj: object
    levels: list  # [_Level], coarse to points
    comp_pure: np.ndarray  # (C,) level-0 spheres of a single component, per component
    radius: float  # covering radius of the points (m)
    centre: np.ndarray  # (3,) bounding sphere of the item's surface
    bound: float  #      and its radius
    wit_points: np.ndarray = None  # (W,3) extreme cover points of each component
    wit_comp: np.ndarray = None  # (W,)
    hull_points: np.ndarray = None  # (H,3) vertices of the convex hull of the cover points
    hull_comp: np.ndarray = None  # (H,)
    hull_planes: np.ndarray = None  # (F,4) n, d: n.x <= d on the hull (every face plane)
    sep_planes: np.ndarray = None  # (F',4) at most MAX_SEP_PLANES of them, spread in direction
    hull_edges: np.ndarray = None  # (E,3) unit directions of the hull's edges
    axis_points: np.ndarray = None  # (V,3) points whose hull holds the item's (box-axis test)
    hull_plane_min: np.ndarray = None  # (F,) min over the hull of n.x per plane
    probe_points: np.ndarray = None  # (Q,3) surface points tried inside the parts' inner boxes
    probe_comp: np.ndarray = None  # (Q,)
    solid_convex: bool = False  # the item's solid is its hull (convex hull items, convex meshes)
    planes: np.ndarray | None = None  # convex solids: (F,4) outward n, d with n.x <= d inside
    convex: bool = False

    @property
    def num_points(self) -> int:
        return len(self.levels[-1].centre)


@dataclass
class CheckStats:
    poses: int = 0
    free_prefilter: int = 0
    collision_prefilter: int = 0
    fcl_poses: int = 0
    fcl_calls: int = 0

    def add(self, other: CheckStats) -> None:
        for k in self.__dataclass_fields__:
            setattr(self, k, getattr(self, k) + getattr(other, k))

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


# --------------------------------------------------------------------------- the checker
class HandCollisionChecker:
    """The hand (palm + both fingers at a given opening) against a fixed environment.

    ``in_collision(T_ref_hand, width_m)`` for arbitrary poses, ``grasp_collisions`` for the
    pair x approach-angle sets of the grasp analysis; both return exactly what per-pose FCL
    returns (``in_collision_fcl``), much faster. The hand and finger BVHs are built once here,
    the environment's once per :meth:`set_environment`."""

    def __init__(self, gripper, cover_spacing_m: float = 0.004, batch_poses: int = 4096):
        import fcl

        if cover_spacing_m <= 0:
            raise ValueError(f"cover_spacing_m must be > 0, got {cover_spacing_m}")
        self.gripper = gripper
        self.cover_spacing_m = float(cover_spacing_m)
        self.batch_poses = int(max(1, batch_poses))
        # fine cells of the sphere hierarchy (coarse cells are 4x): a speed knob only
        self.cluster_m = 1.5 * self.cover_spacing_m
        self.cluster_ratio = 4
        # spheres painted per open angle worth refining before FCL takes over (~ an FCL call)
        self.refine_budget = 8.0
        self._geom = _gripper_parts(gripper)
        self._palm = fcl.CollisionObject(mesh_bvh(self._geom["palm"].vertices, self._geom["palm"].faces))
        self._finger = fcl.CollisionObject(mesh_bvh(self._geom["finger"].vertices, self._geom["finger"].faces))
        self._items: list[_Item] = []
        self._r = 0.0
        self.stats = CheckStats()

    # ----------------------------------------------------------------- environment
    def set_environment(self, meshes: list, transforms=None) -> None:
        """meshes: trimesh meshes (surfaces, FCL BVH) or lists of convex trimesh hulls (solids,
        FCL Convex), each placed by a 4x4 ``T_ref_mesh`` (default identity)."""
        import fcl
        import trimesh
        from scipy.spatial import ConvexHull

        if transforms is None:
            transforms = [np.eye(4)] * len(meshes)
        if len(transforms) != len(meshes):
            raise ValueError(f"set_environment: {len(meshes)} meshes but {len(transforms)} transforms")
        items = []
        for k, (entry, T) in enumerate(zip(meshes, transforms, strict=False)):
            T = np.asarray(T, dtype=np.float64)
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                raise ValueError(f"set_environment: transform {k} must be a finite 4x4 matrix")
            if isinstance(entry, trimesh.Trimesh):
                v = np.asarray(entry.vertices, dtype=np.float64)
                f = np.asarray(entry.faces, dtype=np.int64)
                if len(f) == 0:
                    raise ValueError(f"set_environment: mesh {k} has no faces")
                pts, comp, ncomp, r = _cover(v, f, self.cover_spacing_m)
                obj = fcl.CollisionObject(mesh_bvh(v, f), _fcl_transform(T))
                item = self._make_item(obj, geo.transform_points(T, pts), comp, ncomp, r)
                item.solid_convex = ncomp == 1 and _mesh_is_hull(geo.transform_points(T, v), f, item.hull_planes)
                items.append(item)
            else:
                for h, hull in enumerate(entry):
                    v = np.asarray(getattr(hull, "vertices", hull), dtype=np.float64)
                    if len(v) < 4:
                        raise ValueError(f"set_environment: hull {h} of entry {k} has fewer than 4 vertices")
                    ch = ConvexHull(v)
                    hv, hf = v, ch.simplices.astype(np.int64)
                    # orient every triangle outward so the FCL polytope is well formed
                    nrm = np.cross(hv[hf[:, 1]] - hv[hf[:, 0]], hv[hf[:, 2]] - hv[hf[:, 0]])
                    flip = np.sum(nrm * ch.equations[:, :3], -1) < 0
                    hf[flip] = hf[flip][:, ::-1]
                    pts, _, _, r = _cover(hv, hf, self.cover_spacing_m)
                    faces_flat = np.hstack([np.full((len(hf), 1), 3), hf]).ravel().astype(np.int32)
                    obj = fcl.CollisionObject(fcl.Convex(hv, len(hf), faces_flat), _fcl_transform(T))
                    # planes in the reference frame: n.x <= d inside
                    n_ref = ch.equations[:, :3] @ T[:3, :3].T
                    d_ref = -ch.equations[:, 3] + n_ref @ T[:3, 3]
                    item = self._make_item(obj, geo.transform_points(T, pts), np.zeros(len(pts), np.int64), 1, r)
                    item.planes = np.column_stack([n_ref, d_ref])
                    item.convex = True
                    item.solid_convex = True
                    items.append(item)
        self._items = items
        self._r = max((it.radius for it in items), default=0.0)

    def _make_item(self, obj, pts, comp, ncomp, r) -> _Item:
        """Cover points sorted into nested grid cells: coarse cells, fine cells, points."""
        fine = self.cluster_m
        ratio = self.cluster_ratio
        kf = np.floor((pts - pts.min(0)) / fine).astype(np.int64)
        kc = kf // ratio
        order = np.lexsort((kf[:, 2], kf[:, 1], kf[:, 0], kc[:, 2], kc[:, 1], kc[:, 0]))
        pts, comp, kf, kc = pts[order], comp[order], kf[order], kc[order]
        new_f = np.concatenate([[True], np.any(kf[1:] != kf[:-1], axis=1)])
        new_c = np.concatenate([[True], np.any(kc[1:] != kc[:-1], axis=1)])
        f_start = np.flatnonzero(new_f)  # fine cells: runs of points
        c_start_pts = np.flatnonzero(new_c)
        c_start = np.searchsorted(f_start, c_start_pts)  # coarse cells: runs of fine cells

        def spheres(start):
            lo = np.minimum.reduceat(pts, start, axis=0)
            hi = np.maximum.reduceat(pts, start, axis=0)
            cc = 0.5 * (lo + hi)
            owner = np.repeat(np.arange(len(start)), np.diff(np.append(start, len(pts))))
            geom = np.sqrt(np.maximum.reduceat(np.sum((pts - cc[owner]) ** 2, -1), start))
            cmin, cmax = np.minimum.reduceat(comp, start), np.maximum.reduceat(comp, start)
            return cc, geom, np.where(cmin == cmax, cmin, -1)

        cc0, g0, comp0 = spheres(c_start_pts)
        cc1, g1, comp1 = spheres(f_start)
        nf = np.diff(np.append(c_start, len(f_start)))
        npf = np.diff(np.append(f_start, len(pts)))
        levels = [
            _Level(cc0, g0 + r, g0, comp0, c_start, nf),
            _Level(cc1, g1 + r, g1, comp1, f_start, npf),
            _Level(np.ascontiguousarray(pts), np.full(len(pts), r), np.zeros(len(pts)), comp),
        ]
        centre = 0.5 * (pts.min(0) + pts.max(0))
        bound = float(np.linalg.norm(pts - centre, axis=1).max()) + r
        # per component, its extreme points along 26 directions: witnesses that a component
        # reaches outside a part
        dirs = np.array(
            [(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) != (0, 0, 0)], dtype=np.float64
        )
        proj = pts @ dirs.T  # (P,26)
        wit = []
        for c in range(ncomp):  # loop over surface components, not points
            idx = np.flatnonzero(comp == c)
            if len(idx):
                wit.append(np.unique(idx[np.argmax(proj[idx], axis=0)]))
        wit = np.concatenate(wit) if wit else np.zeros(0, np.int64)
        item = _Item(
            obj,
            levels,
            np.bincount(comp0[comp0 >= 0], minlength=ncomp),
            float(r),
            centre,
            bound,
            pts[wit],
            comp[wit],
            *_hull(pts, comp),
            None,
            *_probes(pts, comp),
        )
        item.hull_plane_min = (item.hull_points @ item.hull_planes[:, :3].T).min(0) if len(item.hull_planes) else np.zeros(0)
        return item

    # ----------------------------------------------------------------- public queries
    def in_collision(self, T_ref_hand, width_m) -> np.ndarray:
        """T_ref_hand (M,4,4) hand poses, width_m (M,) finger opening (m) -> (M,) bool."""
        T = np.asarray(T_ref_hand, dtype=np.float64).reshape(-1, 4, 4)
        w = np.broadcast_to(np.asarray(width_m, dtype=np.float64), (len(T),))
        T0 = T @ geo.invert(self.gripper.T_grasp_hand)
        return self.grasp_collisions(T0, np.zeros(1), w)[:, 0]

    def grasp_collisions(self, T_ref_grasp, angles, width_m) -> np.ndarray:
        """Collision of the hand at grasp frames rotated about their grasp axis.

        T_ref_grasp (N,4,4): grasp frames at angle 0 (``geometry.grasp_frames(p1, p2, [0])``);
        angles (A,) radians; width_m (N,) finger opening (m). Pose (n, a) is
        ``T_ref_grasp[n] @ rot_y(angles[a])`` (what ``geometry.grasp_frames`` gives for the same
        angles) with the hand ``gripper.T_grasp_hand`` behind it. Returns (N,A) bool."""
        T0 = np.asarray(T_ref_grasp, dtype=np.float64).reshape(-1, 4, 4)
        angles = np.asarray(angles, dtype=np.float64).reshape(-1)
        w = np.broadcast_to(np.asarray(width_m, dtype=np.float64), (len(T0),)).astype(np.float64)
        out = np.zeros((len(T0), len(angles)), bool)
        if len(T0) == 0 or len(angles) == 0 or not self._items:
            self.stats.poses += out.size
            self.stats.free_prefilter += out.size
            return out
        # chunk the pairs so that pair x point arrays stay a few MB
        npts = max(1, max(len(it.levels[0].centre) for it in self._items))
        chunk = int(np.clip(min(2_000_000 // npts, self.batch_poses // max(1, len(angles))), 1, 4096))
        for s in range(0, len(T0), chunk):
            out[s : s + chunk] = self._decide(T0[s : s + chunk], angles, w[s : s + chunk])
        return out

    def in_collision_fcl(self, T_ref_hand, width_m) -> np.ndarray:
        """Reference: plain per-pose FCL, every part against every item. (M,) bool."""
        T = np.asarray(T_ref_hand, dtype=np.float64).reshape(-1, 4, 4)
        w = np.broadcast_to(np.asarray(width_m, dtype=np.float64), (len(T),))
        out, calls = self._fcl_poses(T, w, np.ones((len(T), 3), bool), None)
        self.stats.fcl_calls += calls
        return out

    # ----------------------------------------------------------------- internals
    def _part_transforms(self, w):
        """T_grasp_part (n,4,4) for palm, left, right at openings w (n,)."""
        Tgh = self.gripper.T_grasp_hand
        left, right = self.gripper.finger_transforms(w)
        palm = np.broadcast_to(Tgh, (len(w), 4, 4))
        return palm, Tgh @ left, Tgh @ right

    def _boxes(self, w):
        """Each part's boxes in the grasp frame at openings w (n,): a dict with ``aabb`` (lo, hi)
        and lists ``outer`` and ``inner`` of (lo, hi), each (n,3); outer boxes grown and inner
        ones shrunk by EPS_M."""
        out = []
        for name, T in zip(PARTS, self._part_transforms(w), strict=False):
            g = self._geom["palm" if name == "palm" else "finger"]
            R = T[0, :3, :3]
            s = np.diag(R)
            if not np.allclose(np.abs(R), np.eye(3), atol=1e-12) or not np.allclose(T[:, :3, :3], R, atol=1e-12):
                raise NotImplementedError("gripper parts must be axis-aligned in the grasp frame")
            t = T[:, :3, 3]

            def place(lohi, grow, s=s, t=t):  # used within this iteration only
                lo, hi = np.asarray(lohi[0]), np.asarray(lohi[1])
                return np.where(s > 0, lo, -hi) + t - grow, np.where(s > 0, hi, -lo) + t + grow

            out.append(
                {
                    "aabb": place(g.aabb, EPS_M),
                    "outer": [place(b, EPS_M) for b in g.outer],
                    "inner": [place(b, -EPS_M) for b in g.inner],
                }
            )
        return out

    def _decide(self, T0, angles, w):
        """(n,A) collisions for one chunk of pairs: certificates level by level, then FCL."""
        n, A = len(T0), len(angles)
        stats = CheckStats(poses=n * A)
        R0, o0 = T0[:, :3, :3], T0[:, :3, 3]  # grasp axes, origins
        boxes = self._boxes(w)
        painter = _Painter(angles)
        items = self._items
        item_near = np.zeros((n, 3, len(items)), bool)
        outside_ok = {}
        for i, item in enumerate(items):
            c = np.einsum("nk,nkj->nj", item.centre[None] - o0, R0)
            wit = np.matmul(item.wit_points[None] - o0[:, None], R0)  # (n,W,3)
            for j in range(3):
                lo, hi = boxes[j]["aabb"]
                item_near[:, j, i] = _swept_near(c, item.bound, lo, hi)
                # a component with a witness outside the part's swept box has surface outside
                # the part at every angle: only such components can certify a crossing
                out = ~_swept_near(wit, 0.0, lo[:, None], hi[:, None])  # (n,W)
                ncomp = len(item.comp_pure)
                r_, w_ = np.nonzero(out)
                okc = np.zeros(n * ncomp, bool)
                okc[r_ * ncomp + item.wit_comp[w_]] = True
                # ... or a coarse sphere of a single component outside it
                lev = item.levels[0]
                pure = np.flatnonzero(lev.comp >= 0)
                loc0 = np.matmul(lev.centre[pure][None] - o0[:, None], R0)  # (n,K,3)
                r_, k_ = np.nonzero(~_swept_near(loc0, lev.bound[pure][None], lo[:, None], hi[:, None]))
                okc[r_ * ncomp + lev.comp[pure][k_]] = True
                outside_ok[i, j] = okc.reshape(n, ncomp)
        # per (pair, part, angle): still open / certified colliding; free = neither
        open_ = np.broadcast_to(item_near.any(-1)[:, :, None], (n, 3, A)).copy()
        coll = np.zeros((n, 3, A), bool)
        self._hull_pass(R0, o0, angles, boxes, item_near, outside_ok, open_, coll)
        frozen = np.zeros((n, 3), bool)  # (pair, part) left to FCL instead of refined
        # candidates per (item, part): pair rows and sphere indices at the current level
        cands = {}
        for i, item in enumerate(items):
            for j in range(3):
                rows = np.flatnonzero(item_near[:, j, i] & open_[:, j].any(1))
                if len(rows):
                    K = len(item.levels[0].centre)
                    cands[i, j] = (np.repeat(rows, K), np.tile(np.arange(K), len(rows)))
        nlev = len(items[0].levels) if items else 0
        for L in range(nlev):
            near_L = np.zeros((n, 3, A), bool)
            in_L = np.zeros((n, 3, A), bool)
            kept = {}
            for (i, j), (rows, el) in cands.items():
                lev = items[i].levels[L]
                loc = np.einsum("kj,kji->ki", lev.centre[el] - o0[rows], R0[rows])
                bound = lev.bound[el]
                ok = _swept_near(loc, bound, boxes[j]["aabb"][0][rows], boxes[j]["aabb"][1][rows])
                q = np.flatnonzero(ok)
                if len(q) == 0:
                    continue
                rows, el, loc, bound = rows[q], el[q], loc[q], bound[q]
                rho, phi = np.hypot(loc[:, 0], loc[:, 2]), np.arctan2(loc[:, 0], loc[:, 2])
                ivs = []
                for lo, hi in boxes[j]["outer"]:
                    lo, hi = lo[rows], hi[rows]
                    s = np.flatnonzero((loc[:, 1] >= lo[:, 1] - bound) & (loc[:, 1] <= hi[:, 1] + bound))
                    if len(s) == 0:
                        continue
                    X, Z0, Z1 = _rect(lo[s], hi[s], bound[s], outer=True)
                    idx, k0, k1 = painter.intervals(rho[s], phi[s], X, Z0, Z1)
                    ivs.append((s[idx], k0, k1))
                if not ivs:
                    continue
                iv = tuple(np.concatenate(x) for x in zip(*ivs, strict=False))
                near_L[:, j] |= painter.aggregate(rows, iv, n)
                kept[i, j] = (rows, el, iv)
                g, cp = lev.geom[el], lev.comp[el]
                good = (cp >= 0) & outside_ok[i, j][rows, np.maximum(cp, 0)]
                for lo, hi in boxes[j]["inner"]:
                    lo, hi = lo[rows], hi[rows]
                    s = np.flatnonzero(good & (loc[:, 1] >= lo[:, 1] + g) & (loc[:, 1] <= hi[:, 1] - g))
                    if len(s) == 0:
                        continue
                    Xi, Z0i, Z1i = _rect(lo[s], hi[s], -g[s], outer=False)
                    in_L[:, j] |= painter.aggregate(rows[s], painter.intervals(rho[s], phi[s], Xi, Z0i, Z1i), n)
            # at an open angle every sphere near the part was refined to this level, so near_L
            # and in_L are this level's exact certificates there
            coll |= open_ & in_L
            pose_coll = coll.any(1)
            active = ~frozen[:, :, None]
            open_ &= (near_L | ~active) & ~in_L & ~pose_coll[:, None, :]
            if L == nlev - 1 or not open_.any():
                break
            # refine the spheres near a part at an angle still open, where that is cheaper than
            # FCL: a (pair, part) whose refinement would paint more than ``refine_budget``
            # spheres per open angle stays open (frozen) and goes to FCL
            needs, cost = {}, np.zeros((n, 3))
            for (i, j), (rows, el, iv) in kept.items():
                need = painter.touches(rows, iv, open_[:, j]) & ~frozen[rows, j]
                if need.any():
                    needs[i, j] = need
                    cost[:, j] += np.bincount(rows[need], weights=items[i].levels[L].child_count[el[need]], minlength=n)
            frozen |= cost > min(float(self.refine_budget), 1e300) * open_.sum(2)
            cands = {}
            for (i, j), need in needs.items():
                rows, el, _ = kept[i, j]
                need = need & ~frozen[rows, j]
                if not need.any():
                    continue
                lev = items[i].levels[L]
                rows, el = rows[need], el[need]
                cnt = lev.child_count[el]
                rep = np.repeat(np.arange(len(el)), cnt)
                child = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt) + lev.child_start[el][rep]
                cands[i, j] = (rows[rep], child)
        free_part = ~open_ & ~coll  # (n,3,A)
        # convex solids: a part whose box no hull point comes near is wholly inside or outside
        # that hull; its box centre tells which
        if any(it.convex for it in items):
            Rk = rot_y(angles)
            for j in range(3):
                lo, hi = boxes[j]["aabb"]
                centre_g = 0.5 * (lo + hi)
                centre_g[:, 0] = 0.0  # the x-symmetric box used above holds x = 0
                for i, item in enumerate(items):
                    if not item.convex:
                        continue
                    pn, pa = np.nonzero(item_near[:, j, i][:, None] & free_part[:, j, :])
                    if len(pn) == 0:
                        continue
                    Tpose = T0[pn] @ Rk[pa]
                    x = np.einsum("mij,mj->mi", Tpose[:, :3, :3], centre_g[pn]) + Tpose[:, :3, 3]
                    ins = (x @ item.planes[:, :3].T <= item.planes[:, 3][None]).all(1)
                    coll[pn[ins], j, pa[ins]] = True
                    free_part[pn[ins], j, pa[ins]] = False
        collide = coll.any(1)  # (n,A)
        free = free_part.all(1) & ~collide
        undecided = ~collide & ~free
        stats.collision_prefilter += int(collide.sum())
        stats.free_prefilter += int(free.sum())
        result = collide.copy()
        pn, pa = np.nonzero(undecided)
        if len(pn):
            T_hand = T0[pn] @ rot_y(angles)[pa] @ self.gripper.T_grasp_hand
            hit, calls = self._fcl_poses(T_hand, w[pn], ~free_part[pn, :, pa], item_near[pn])
            result[pn, pa] = hit
            stats.fcl_poses += len(pn)
            stats.fcl_calls += calls
        self.stats.add(stats)
        return result

    def _hull_pass(self, R0, o0, angles, boxes, item_near, outside_ok, open_, coll) -> None:
        """Each part's boxes against each item's convex hull, every angle at once (in place).

        Free: a separating axis between the part's box (or each of its tighter outer boxes) and
        the hull: the box's own axes (with the hull vertices) or a hull face plane; the hull
        holds the surface, so nothing touches. Collision: a probe surface point strictly inside
        an inner box, on a component reaching outside the part; or, for small hulls of items
        whose solid is convex, an inner box overlapping the hull by EPS_M on every axis of the
        separating-axis theorem (box axes, all hull planes, edge x edge) and reaching beyond a
        hull plane, with a surface point of the item outside the part: two connected solids
        that overlap, each reaching outside the other, have crossing surfaces. These settle
        most angles of objects met face on with a few hundred numbers per pose."""
        n, A = open_.shape[0], open_.shape[2]
        cs = np.stack([np.cos(angles), np.sin(angles)], -1)  # z = (a, b) . cs
        for j in range(3):
            lo, hi = boxes[j]["aabb"]
            free = np.ones((n, A), bool)
            hit = np.zeros((n, A), bool)
            for i, item in enumerate(self._items):
                rows = np.flatnonzero(item_near[:, j, i] & open_[:, j].any(1))
                if len(rows) == 0:
                    continue
                R, o = R0[rows], o0[rows]
                l, h = lo[rows], hi[rows]
                X = np.maximum(np.abs(l[:, 0]), np.abs(h[:, 0]))
                # (a) the box's own axes, with all hull vertices (b, yy, a in the base frame)
                sep = np.zeros((len(rows), A), bool)
                have_v = len(item.hull_points) <= MAX_AXIS_VERTS
                if have_v:
                    loc = np.matmul(item.hull_points[None] - o[:, None], R)  # (m,H,3)

                    def verts_at(pm, pa, loc=loc):
                        """Hull vertices in the grasp frames of the gathered poses: x, y, z (k,H)."""
                        ck, sk = cs[pa, 0, None], cs[pa, 1, None]
                        a_, b_ = loc[pm, :, 2], loc[pm, :, 0]
                        return ck * b_ - sk * a_, loc[pm, :, 1], ck * a_ + sk * b_

                # the palm faces objects along its axes: all angles at once, with points whose
                # hull holds the item's, vertex-major (V,m,A) so the reductions run across slices
                V = len(item.axis_points)
                if V <= 2 * MAX_AXIS_VERTS and (j == 0 or V <= 32):
                    la = np.matmul(item.axis_points[None] - o[:, None], R)  # (m,V,3)
                    av, bv = la[..., 2].T[:, :, None], la[..., 0].T[:, :, None]
                    zt = av * cs[:, 0] + bv * cs[:, 1]
                    xt = bv * cs[:, 0] - av * cs[:, 1]
                    sep = (
                        (zt.min(0) > h[:, 2, None])
                        | (zt.max(0) < l[:, 2, None])
                        | (xt.min(0) > X[:, None])
                        | (xt.max(0) < -X[:, None])
                        | ((la[..., 1].min(1) > h[:, 1]) | (la[..., 1].max(1) < l[:, 1]))[:, None]
                    )
                    del zt, xt
                # (b) hull face planes where still open: min over the box of n.x - d > 0. For a
                # finger the candidates are the planes facing it along the grasp axis (the contact
                # faces), for the palm a spread of directions
                pm, pa = np.nonzero(open_[rows, j] & ~sep)
                Pall = item.hull_planes if len(item.hull_planes) else item.sep_planes
                if len(pm) and len(Pall):
                    if j > 0 and len(Pall) > FINGER_PLANES:
                        facing = (1.0 if j == 1 else -1.0) * (R[:, :, 1] @ Pall[:, :3].T)  # (m,F)
                        Pm = Pall[np.argpartition(-facing, FINGER_PLANES - 1, axis=1)[:, :FINGER_PLANES]]
                    else:
                        Ps = item.sep_planes if j == 0 else Pall
                        Pm = np.broadcast_to(Ps[None], (len(rows),) + Ps.shape)  # (m,K,4)
                    Pk = Pm[pm]  # (k,K,4)
                    Rg = R[pm] @ rot_y(angles[pa])[:, :3, :3]  # ref <- grasp
                    ng = np.matmul(Pk[..., :3], Rg)  # (k,K,3) grasp frame
                    lb, hb = l[pm], h[pm]
                    Xb = np.maximum(np.abs(lb[:, 0]), np.abs(hb[:, 0]))
                    ctr = np.stack([0 * Xb, 0.5 * (lb[:, 1] + hb[:, 1]), 0.5 * (lb[:, 2] + hb[:, 2])], -1)
                    half = np.stack([Xb, 0.5 * (hb[:, 1] - lb[:, 1]), 0.5 * (hb[:, 2] - lb[:, 2])], -1)
                    low = (
                        np.einsum("kfi,ki->kf", Pk[..., :3], o[pm])
                        - Pk[..., 3]
                        + np.einsum("kfi,ki->kf", ng, ctr)
                        - np.einsum("kfi,ki->kf", np.abs(ng), half)
                    )
                    s_ = (low > EPS_M).any(1)
                    sep[pm[s_], pa[s_]] = True
                free[rows] &= sep
                # (c) probe surface points inside an inner box, where still open (convex solids
                # with small hulls get the exact overlap test (d) instead)
                pm, pa = np.nonzero(open_[rows, j] & ~sep)
                if len(pm) == 0:
                    continue
                okc = outside_ok[i, j][rows]  # (m,C)
                E, H = len(item.hull_edges), len(item.hull_points)
                exact = item.solid_convex and len(item.hull_planes) <= MAX_INSIDE_PLANES and have_v and 3 * E * H <= MAX_EDGE_WORK
                if not exact:
                    got = np.zeros(len(pm), bool)
                    ok = okc[pm][:, item.probe_comp]  # (k,Q)
                    locp = np.matmul(item.probe_points[None] - o[:, None], R)[pm]  # (k,Q,3)
                    ck, sk = cs[pa, 0, None], cs[pa, 1, None]
                    zk = ck * locp[..., 2] + sk * locp[..., 0]
                    xk = ck * locp[..., 0] - sk * locp[..., 2]
                    yk = locp[..., 1]
                    for ilo, ihi in boxes[j]["inner"]:
                        il, ih = ilo[rows][pm], ihi[rows][pm]
                        Xi = np.minimum(-il[:, 0], ih[:, 0])[:, None]
                        got |= (
                            ok
                            & (yk >= il[:, 1, None])
                            & (yk <= ih[:, 1, None])
                            & (np.abs(xk) <= Xi)
                            & (zk >= il[:, 2, None])
                            & (zk <= ih[:, 2, None])
                        ).any(1)
                    hit[rows[pm[got]], pa[got]] = True
                if not exact:
                    continue
                # (d) convex solid: an inner box overlapping the hull (no separating axis among
                # all of box axes, hull planes and edge x edge axes, each overlapping by EPS) and
                # reaching outside it (its support beyond a hull plane)
                keep = okc[pm].any(1)
                pm, pa = pm[keep], pa[keep]
                if len(pm) == 0:
                    continue
                P = item.hull_planes
                Rk = R[pm] @ rot_y(angles[pa])[:, :3, :3]  # ref <- grasp
                ng = np.matmul(P[None, :, :3], Rk)  # (k,F,3) normals, grasp frame
                no = o[pm] @ P[:, :3].T  # (k,F)
                vg = np.stack(verts_at(pm, pa), -1)  # (k,H,3) grasp frame
                vmin, vmax = vg.min(1), vg.max(1)  # (k,3)
                e = np.einsum("kji,ej->kei", Rk, item.hull_edges)  # (k,E,3) grasp frame
                ex, ey, ez = e[..., 0], e[..., 1], e[..., 2]
                zero = np.zeros_like(ex)
                ax = np.concatenate(
                    [np.stack([zero, -ez, ey], -1), np.stack([ez, zero, -ex], -1), np.stack([-ey, ex, zero], -1)], 1
                )  # (k,3E,3)
                norm = np.linalg.norm(ax, axis=-1)
                usable = norm > 1e-6  # parallel edges: the face normals cover them
                ax = ax / np.maximum(norm, 1e-300)[..., None]
                proj = np.matmul(ax, np.swapaxes(vg, 1, 2))  # (k,3E,H)
                pmin, pmax = proj.min(2), proj.max(2)
                for ilo, ihi in boxes[j]["inner"]:
                    il, ih = ilo[rows][pm], ihi[rows][pm]
                    Xi = np.minimum(-il[:, 0], ih[:, 0])
                    ctr = np.stack([0 * Xi, 0.5 * (il[:, 1] + ih[:, 1]), 0.5 * (il[:, 2] + ih[:, 2])], -1)
                    half = np.stack([Xi, 0.5 * (ih[:, 1] - il[:, 1]), 0.5 * (ih[:, 2] - il[:, 2])], -1)
                    gap = np.maximum(vmin - (ctr + half), (ctr - half) - vmax).max(1)  # box axes
                    c_ = no + np.einsum("kfi,ki->kf", ng, ctr)  # planes, ref frame
                    r_ = np.einsum("kfi,ki->kf", np.abs(ng), half)
                    gap = np.maximum(gap, np.maximum(item.hull_plane_min[None] - (c_ + r_), (c_ - r_) - P[None, :, 3]).max(1))
                    ce = np.einsum("kai,ki->ka", ax, ctr)
                    re = np.einsum("kai,ki->ka", np.abs(ax), half)
                    ge = np.where(usable, np.maximum(pmin - (ce + re), (ce - re) - pmax), -np.inf)
                    gap = np.maximum(gap, ge.max(1) if ge.shape[1] else -np.inf)
                    reaches_out = ((c_ + r_) - P[None, :, 3] > EPS_M).any(1)
                    good = (Xi > 0) & (gap < -EPS_M) & reaches_out
                    hit[rows[pm[good]], pa[good]] = True
            coll[:, j] |= open_[:, j] & hit
            open_[:, j] &= ~free & ~hit

    def _fcl_poses(self, T_hand, width, parts, item_near) -> tuple[np.ndarray, int]:
        """Plain FCL, one pose at a time: the given parts (M,3) of the hand at T_hand (M,4,4),
        fingers at ``width`` (M,), against the items marked in item_near (M,3,items) (all when
        None). Returns ((M,) bool, number of fcl.collide calls)."""
        import fcl

        left, right = self.gripper.finger_transforms(width)
        # every part's pose up front: the loop only hands them to FCL
        T_parts = (T_hand, T_hand @ left, T_hand @ right)
        objs = (self._palm, self._finger, self._finger)
        request = fcl.CollisionRequest()
        collide, Transform, Result = fcl.collide, fcl.Transform, fcl.CollisionResult
        fobjs = [it.fcl_obj for it in self._items]
        out = np.zeros(len(T_hand), bool)
        calls = 0
        for m in range(len(T_hand)):
            for j in range(3):
                if not parts[m, j]:
                    continue
                T = T_parts[j][m]
                obj = objs[j]
                obj.setTransform(Transform(T[:3, :3], T[:3, 3]))
                for i, fo in enumerate(fobjs):
                    if item_near is not None and not item_near[m, j, i]:
                        continue
                    calls += 1
                    if collide(obj, fo, request, Result()):
                        out[m] = True
                        break
                if out[m]:
                    break
        return out, calls


MAX_PROBES = 128  # surface probe points per item
FINGER_PLANES = 8  # hull planes facing a finger tried as its separating axes
MAX_EDGE_WORK = 12000  # edge axes x hull vertices per pose for the edge-edge axes
MAX_AXIS_VERTS = 256  # hull vertices beyond which the box-axis test is skipped
MAX_SEP_PLANES = 96  # hull planes tried as separating axes (all of them for containment)
MAX_INSIDE_PLANES = 256  # above this the convex containment test is skipped (FCL decides)


def _hull(pts, comp):
    """Hull vertices (surface points), their components, every face plane, a spread subset."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        h = ConvexHull(pts)
    except (QhullError, ValueError):  # flat or degenerate: no planes, every point
        return pts, comp, np.zeros((0, 4)), np.zeros((0, 4)), np.zeros((0, 3)), pts
    eq = np.column_stack([h.equations[:, :3], -h.equations[:, 3]])  # n.x <= d
    planes = np.unique(np.round(eq, 12), axis=0)
    sep = planes[_spread(planes[:, :3], MAX_SEP_PLANES)]  # normals spread over directions
    # directions of the hull's true edges (between facets of different planes), deduplicated
    key = np.round(eq, 9)
    tri, nb = h.simplices, h.neighbors
    ends = []
    for k in range(3):  # edge opposite vertex k of each triangle
        other = nb[:, k]
        real = np.any(key != key[other], axis=1)
        a, b = tri[:, (k + 1) % 3][real], tri[:, (k + 2) % 3][real]
        ends.append(np.stack([a, b], -1))
    e = np.concatenate(ends)
    d = pts[e[:, 1]] - pts[e[:, 0]]
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
    d *= np.where(
        (d[:, 0] < -1e-9)
        | ((np.abs(d[:, 0]) <= 1e-9) & (d[:, 1] < -1e-9))
        | ((np.abs(d[:, 0]) <= 1e-9) & (np.abs(d[:, 1]) <= 1e-9) & (d[:, 2] < 0)),
        -1.0,
        1.0,
    )[:, None]
    edges = np.unique(np.round(d, 9), axis=0) if len(d) else np.zeros((0, 3))
    return pts[h.vertices], comp[h.vertices], planes, sep, edges, _axis_points(pts[h.vertices], sep)


def _axis_points(hull_vertices, sep_planes):
    """Points whose convex hull holds the item's hull, at most ~MAX_AXIS_VERTS of them: the
    hull's own vertices, or for dense hulls the corners of the polytope of the spread support
    planes (it holds the hull: every plane supports it)."""
    from scipy.spatial import HalfspaceIntersection, QhullError

    if len(hull_vertices) <= MAX_AXIS_VERTS:
        return hull_vertices
    try:
        hs = np.column_stack([sep_planes[:, :3], -sep_planes[:, 3]])  # n.x - d <= 0
        corners = HalfspaceIntersection(hs, hull_vertices.mean(0)).intersections
    except (QhullError, ValueError):
        return hull_vertices
    corners = corners[np.all(np.isfinite(corners), axis=1)]
    # a corner set that is not bounded by the planes would not hold the hull: keep the vertices
    ok = len(corners) >= 4 and np.all(corners @ sep_planes[:, :3].T <= sep_planes[None, :, 3] + 1e-9)
    return corners if ok and len(corners) <= 2 * MAX_AXIS_VERTS else hull_vertices


def _probes(pts, comp):
    """Surface points spread over the item (hull vertices first): any one strictly inside an
    inner box certifies a collision, so a few hundred catch most deep contacts cheaply."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        hv = ConvexHull(pts).vertices
    except (QhullError, ValueError):
        hv = np.zeros(0, np.int64)
    hv = hv[_spread(pts[hv], MAX_PROBES // 2)]
    rest = np.setdiff1d(np.arange(len(pts)), hv)
    idx = np.concatenate([hv, rest[_spread(pts[rest], MAX_PROBES - len(hv))]]) if len(rest) else hv
    return pts[idx], comp[idx]


def _spread(points, k: int) -> np.ndarray:
    """Indices of at most k of the points, farthest-point spread (deterministic, sorted)."""
    if len(points) <= k:
        return np.arange(len(points))
    return np.sort(geo.farthest_point_indices(points, k, start=0))


def _mesh_is_hull(vertices, faces, planes, tol=1e-8) -> bool:
    """True when every face of the (watertight) mesh lies on a face plane of its hull: its
    solid is then the hull itself, within ``tol`` metres."""
    if len(planes) == 0 or len(planes) > MAX_INSIDE_PLANES * 8:
        return False
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]  # (F,3,3)
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    on = np.ones(len(tri), bool)
    for s in range(0, len(tri), 4096):  # bounded memory
        t = tri[s : s + 4096]
        res = np.abs(np.einsum("fkj,pj->fkp", t, planes[:, :3]) - planes[None, None, :, 3]).max(1)  # (f,P)
        aligned = (fn[s : s + 4096] @ planes[:, :3].T) > 0
        on[s : s + 4096] = ((res <= tol) & aligned).any(1)
    return bool(on.all())


def _swept_near(loc, bound, lo, hi) -> np.ndarray:
    """Spheres (centres ``loc`` (...,3) in a base grasp frame, radii ``bound``) that meet the box
    [lo, hi] at some angle about the grasp axis: the box sweeps y in [Y0, Y1], radius in
    [rmin, rmax]; the distance to a solid of revolution is the distance in its meridian plane."""
    X = np.maximum(np.abs(lo[..., 0]), np.abs(hi[..., 0]))
    Z0, Z1 = lo[..., 2], hi[..., 2]
    rmin = np.where((Z0 <= 0) & (Z1 >= 0), 0.0, np.minimum(np.abs(Z0), np.abs(Z1)))
    rmax = np.sqrt(X * X + np.maximum(Z0 * Z0, Z1 * Z1))
    rho = np.hypot(loc[..., 0], loc[..., 2])
    dy = np.maximum(np.maximum(lo[..., 1] - loc[..., 1], loc[..., 1] - hi[..., 1]), 0.0)
    dr = np.maximum(np.maximum(rmin - rho, rho - rmax), 0.0)
    return dy * dy + dr * dr <= (bound + EPS_M) ** 2


def _rect(lo, hi, grow, outer: bool):
    """The x-z rectangle |x| <= X, Z0 <= z <= Z1 of boxes (c,3) grown by ``grow`` (c,).

    Outer boxes take the symmetric superset in x, inner ones the symmetric subset (X < 0 when
    the box does not straddle x = 0, which paints nothing)."""
    if outer:
        X = np.maximum(np.abs(lo[:, 0]), np.abs(hi[:, 0])) + grow
    else:
        X = np.where((lo[:, 0] < 0) & (hi[:, 0] > 0), np.minimum(-lo[:, 0], hi[:, 0]), -np.inf) + grow
    return X, lo[:, 2] - grow, hi[:, 2] + grow


class _Painter:
    """Which approach angles put a point inside a grasp-frame box, for many points at once.

    A point at radius rho and angle phi about the grasp axis has, at approach angle theta,
    grasp-frame x = rho sin(phi - theta), z = rho cos(phi - theta). For the rectangle
    |x| <= X, Z0 <= z <= Z1 the admissible psi = phi - theta form at most four arcs. Evenly
    spaced angles turn them into runs of angle indices without per-angle work; other angle
    sets are tested one by one (runs of length one). Runs are (candidate, k0, k1) inclusive."""

    def __init__(self, angles):
        a = np.asarray(angles, dtype=np.float64)
        self.angles = a
        self.A = len(a)
        d = np.diff(a)
        self.uniform = bool(
            self.A >= 8 and d[0] > 0 and np.allclose(d, d[0], rtol=0, atol=1e-12) and self.A * d[0] <= _TWO_PI + 1e-9
        )
        self.delta = float(d[0]) if self.uniform else 0.0

    def intervals(self, rho, phi, X, Z0, Z1):
        """Per candidate (c,) values -> runs (idx, k0, k1) of angle indices inside the box."""
        A = self.A
        if not self.uniform:
            psi = phi[:, None] - self.angles[None, :]
            x, z = rho[:, None] * np.sin(psi), rho[:, None] * np.cos(psi)
            hit = (np.abs(x) <= X[:, None]) & (z >= Z0[:, None]) & (z <= Z1[:, None])
            idx, k = np.nonzero(hit)
            return idx, k, k
        with np.errstate(divide="ignore", invalid="ignore"):
            rs = np.maximum(rho, 1e-300)
            c1, c0, s = Z1 / rs, Z0 / rs, X / rs
        ok = (c1 >= -1.0) & (c0 <= 1.0) & (X >= 0)
        tA = np.arccos(np.clip(c1, -1.0, 1.0))  # z <= Z1  <=>  |psi| >= tA
        tB = np.arccos(np.clip(c0, -1.0, 1.0))  # z >= Z0  <=>  |psi| <= tB
        full = s >= 1.0
        beta = np.arcsin(np.clip(s, 0.0, 1.0))  # |x| <= X <=> |psi| <= beta or >= pi - beta
        # |psi| in [lo1, hi1] or [lo2, hi2]; psi and -psi both
        lo = np.concatenate([tA, np.maximum(tA, np.pi - beta)])
        hi = np.concatenate([np.where(full, tB, np.minimum(tB, beta)), tB])
        valid = np.concatenate([ok, ok & ~full]) & (lo <= hi)
        idx = np.flatnonzero(valid) % len(rho)
        lo, hi = lo[valid], hi[valid]
        ph = phi[idx] - self.angles[0]
        # theta = phi - psi: psi in [lo, hi] -> [phi - hi, phi - lo]; mirror -> [phi + lo, phi + hi]
        ta = np.concatenate([ph - hi, ph + lo])
        tb = np.concatenate([ph - lo, ph + hi])
        idx = np.concatenate([idx, idx])
        m = np.floor(ta / _TWO_PI)
        ta, tb = ta - _TWO_PI * m, tb - _TWO_PI * m  # ta in [0, 2 pi)
        k0 = np.ceil(ta / self.delta)
        k1 = np.minimum(np.floor(tb / self.delta), A - 1)
        k1w = np.minimum(np.floor((tb - _TWO_PI) / self.delta), A - 1)  # wrapped part, from 0
        g1, g2 = k0 <= k1, (tb >= _TWO_PI) & (k1w >= 0)
        return (
            np.concatenate([idx[g1], idx[g2]]),
            np.concatenate([k0[g1], np.zeros(int(g2.sum()))]).astype(np.int64),
            np.concatenate([k1[g1], k1w[g2]]).astype(np.int64),
        )

    def aggregate(self, rows, iv, n_rows) -> np.ndarray:
        """OR of the runs into (n_rows, A), candidate i belonging to row rows[i]."""
        idx, k0, k1 = iv
        A = self.A
        if len(idx) == 0:
            return np.zeros((n_rows, A), bool)
        base = rows[idx] * (A + 1)
        size = n_rows * (A + 1)
        diff = np.bincount(base + k0, minlength=size) - np.bincount(base + k1 + 1, minlength=size)
        return np.cumsum(diff.reshape(n_rows, A + 1), axis=1)[:, :A] > 0

    def touches(self, rows, iv, mask) -> np.ndarray:
        """(c,) bool: candidate i has a run meeting mask[rows[i]] ((n_rows, A) bool)."""
        idx, k0, k1 = iv
        cum = np.concatenate([np.zeros((len(mask), 1), np.int64), np.cumsum(mask, axis=1)], axis=1)
        r = rows[idx]
        hit = cum[r, k1 + 1] - cum[r, k0] > 0
        return np.bincount(idx[hit], minlength=len(rows)) > 0
