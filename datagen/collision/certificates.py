"""The vectorised certificates: exact free / collision answers for many poses at once.

Every function works in grasp frames, where each part of the hand is a set of axis-aligned
boxes (``boxes``: per part a dict of ``aabb``, ``outer`` and ``inner`` (lo, hi) arrays, one row
per pair), and on a whole set of approach angles about the grasp axis at once:

* :func:`near_items`: which items a part can meet at some angle, and which surface components
  reach outside a part at every angle (only those certify a crossing);
* :func:`hull_pass`: separating axes against each item's convex hull, probe points and convex
  overlap inside inner boxes;
* :func:`sphere_pass`: the sphere hierarchy of the cover points, each sphere deciding whole
  arcs of approach angles (:class:`_Painter`), refined level by level within a budget;
* :func:`convex_inside`: parts wholly inside a convex solid.

They mark, in place, per (pair, part, angle) what is still open and what certainly collides;
the checker hands what stays open to FCL."""

from __future__ import annotations

from functools import cache

import numpy as np

from datagen.collision.items import MAX_AXIS_VERTS, MAX_INSIDE_PLANES, rot_y

EPS_M = 1e-7  # margin for float rounding in both certificates (m)
FINGER_PLANES = 8  # hull planes facing a finger tried as its separating axes
MAX_EDGE_WORK = 12000  # edge axes x hull vertices per pose for the edge-edge axes
_TWO_PI = 2.0 * np.pi


def near_items(items, R0, o0, boxes) -> tuple[np.ndarray, dict]:
    """Items near each part at some angle, (n,3,items) bool, and per (item, part) the surface
    components with surface outside the part at every angle, (n,C) bool. R0 (n,3,3), o0 (n,3):
    the base grasp frames' axes and origins."""
    n = len(o0)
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
    return item_near, outside_ok


def hull_pass(items, R0, o0, angles, boxes, item_near, outside_ok, open_, coll, piece_free=None) -> None:
    """Each part's boxes against each item's convex hull, every angle at once (in place).

    Free: a separating axis between the part's box (or each of its tighter outer boxes) and
    the hull: the box's own axes (with the hull vertices) or a hull face plane; the hull
    holds the surface, so nothing touches. Collision: a probe surface point strictly inside
    an inner box, on a component reaching outside the part; or, for small hulls of items
    whose solid is convex, an inner box overlapping the hull by EPS_M on every axis of the
    separating-axis theorem (box axes, all hull planes, edge x edge) and reaching beyond a
    hull plane, with a surface point of the item outside the part: two connected solids
    that overlap, each reaching outside the other, have crossing surfaces. These settle
    most angles of objects met face on with a few hundred numbers per pose. A part made of
    pieces (a linkage finger) has each piece tested; ``piece_free`` (n,3,A,P) is cleared where
    a piece is not shown apart from an item (FCL then asks only the other pieces)."""
    n, A = open_.shape[0], open_.shape[2]
    cs = np.stack([np.cos(angles), np.sin(angles)], -1)  # z = (a, b) . cs
    for j in range(3):
        lo, hi = boxes[j]["aabb"]
        free = np.ones((n, A), bool)
        hit = np.zeros((n, A), bool)
        if j > 0:  # poses an earlier part collides at need no answer from this one
            open_[:, j] &= ~coll[:, :j].any(1)
        for i, item in enumerate(items):
            rows = np.flatnonzero(item_near[:, j, i] & open_[:, j].any(1))
            if len(rows) == 0:
                continue
            R, o = R0[rows], o0[rows]
            have_v = len(item.hull_points) <= MAX_AXIS_VERTS
            if have_v:
                loc = np.matmul(item.hull_points[None] - o[:, None], R)  # (m,H,3)

                def verts_at(pm, pa, loc=loc):
                    """Hull vertices in the grasp frames of the gathered poses: x, y, z (k,H)."""
                    ck, sk = cs[pa, 0, None], cs[pa, 1, None]
                    a_, b_ = loc[pm, :, 2], loc[pm, :, 0]
                    return ck * b_ - sk * a_, loc[pm, :, 1], ck * a_ + sk * b_

            pieces = boxes[j]["pieces"]
            if len(pieces) == 1:
                sep = _box_apart(item, R, o, lo[rows], hi[rows], angles, cs, j, open_[rows, j])
            else:  # free where every box is apart from the hull
                hulls = [(N, off[rows]) for N, off in boxes[j]["hulls"]]
                part_boxes = [(plo[rows], phi[rows]) for plo, phi in pieces]
                sep, oks = _boxes_apart(item, R, o, angles, cs, part_boxes, boxes[j]["piece_of"], hulls, open_[rows, j])
                if piece_free is not None:
                    for k, ok in enumerate(oks):
                        piece_free[rows, j, :, k] &= ok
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
                inner = boxes[j]["inner"]
                if len(inner) > 2:  # many inner boxes (a linkage finger): each where the probes' bounds meet it
                    pb = [(c.min(1), c.max(1)) for c in (np.abs(xk), yk, zk)]
                for ilo, ihi in inner:
                    il, ih = ilo[rows][pm], ihi[rows][pm]
                    Xi = np.minimum(-il[:, 0], ih[:, 0])[:, None]
                    if len(inner) <= 2:
                        got |= (
                            ok
                            & (yk >= il[:, 1, None])
                            & (yk <= ih[:, 1, None])
                            & (np.abs(xk) <= Xi)
                            & (zk >= il[:, 2, None])
                            & (zk <= ih[:, 2, None])
                        ).any(1)
                        continue
                    q = np.flatnonzero(
                        ~got
                        & (pb[0][0] <= Xi[:, 0])
                        & (pb[1][0] <= ih[:, 1])
                        & (pb[1][1] >= il[:, 1])
                        & (pb[2][0] <= ih[:, 2])
                        & (pb[2][1] >= il[:, 2])
                    )
                    if len(q):
                        got[q] |= (
                            ok[q]
                            & (yk[q] >= il[q, 1, None])
                            & (yk[q] <= ih[q, 1, None])
                            & (np.abs(xk[q]) <= Xi[q])
                            & (zk[q] >= il[q, 2, None])
                            & (zk[q] <= ih[q, 2, None])
                        ).any(1)
                hit[rows[pm[got]], pa[got]] = True
            if boxes[j].get("hull_points") and item.solid_convex and 0 < len(item.hull_planes) <= MAX_INSIDE_PLANES:
                bj = boxes[j]
                _piece_crossing(
                    item, R, o, rows, pm, pa, cs, angles, bj["hull_points"], bj["piece_planes"], outside_ok[i, j][rows], hit
                )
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
            left = np.ones(len(pm), bool)  # poses no inner box has shown colliding yet
            for ilo, ihi in boxes[j]["inner"]:
                il, ih = ilo[rows][pm], ihi[rows][pm]
                Xi = np.minimum(-il[:, 0], ih[:, 0])
                ctr, half = _centre_half(Xi, il, ih)
                gap = np.maximum(vmin - (ctr + half), (ctr - half) - vmax).max(1)  # box axes
                # the other axes only where the box axes leave an overlap
                q = np.flatnonzero(left & (Xi > 0) & (gap < -EPS_M))
                if len(q) == 0:
                    continue
                ctr, half, gap = ctr[q], half[q], gap[q]
                c_ = no[q] + np.einsum("kfi,ki->kf", ng[q], ctr)  # planes, ref frame
                r_ = np.einsum("kfi,ki->kf", np.abs(ng[q]), half)
                gap = np.maximum(gap, np.maximum(item.hull_plane_min[None] - (c_ + r_), (c_ - r_) - P[None, :, 3]).max(1))
                ce = np.einsum("kai,ki->ka", ax[q], ctr)
                re = np.einsum("kai,ki->ka", np.abs(ax[q]), half)
                ge = np.where(usable[q], np.maximum(pmin[q] - (ce + re), (ce - re) - pmax[q]), -np.inf)
                gap = np.maximum(gap, ge.max(1) if ge.shape[1] else -np.inf)
                reaches_out = ((c_ + r_) - P[None, :, 3] > EPS_M).any(1)
                good = q[(gap < -EPS_M) & reaches_out]
                hit[rows[pm[good]], pa[good]] = True
                left[good] = False
        coll[:, j] |= open_[:, j] & hit
        open_[:, j] &= ~free & ~hit


def _centre_half(X: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre and half extents (k,3) of boxes [lo, hi] (k,3) taken symmetric in x with half width X (k,)."""
    ctr = np.stack([0 * X, 0.5 * (lo[:, 1] + hi[:, 1]), 0.5 * (lo[:, 2] + hi[:, 2])], -1)
    half = np.stack([X, 0.5 * (hi[:, 1] - lo[:, 1]), 0.5 * (hi[:, 2] - lo[:, 2])], -1)
    return ctr, half


def _piece_crossing(item, R, o, rows, pm, pa, cs, angles, hull_points, piece_planes, okc, hit) -> None:
    """Convex solids (items whose solid is their hull) against a part's pieces (a linkage
    finger's pad and link wedges, each a connected surface), two ways to a certain collision:

    * a vertex of the piece strictly inside the item's solid and one strictly outside it: the
      piece's surface crosses the item's, so one of its triangles touches one of the item's;
    * a vertex of the item's hull (a point of its surface) strictly inside a convex piece
      (``piece_planes``: all of its planes, (F,3) normals and (n,F) offsets in the grasp frame;
      None when it is not convex or has too many), the item having surface outside the part:
      the item's surface crosses the piece's.

    The vertices tried: the piece's nearest the item's centre (inside) and farthest from it
    (outside), the item's nearest the piece's centre. Only poses whose item has surface outside
    the part are tried. Marks ``hit`` (n,A) at rows[pm], pa (in place); poses already hit are
    skipped."""
    keep = okc[pm].any(1) & ~hit[rows[pm], pa]
    pm, pa = pm[keep], pa[keep]
    if len(pm) == 0:
        return
    P = item.hull_planes
    Rg = np.matmul(R[pm], rot_y(angles[pa])[:, :3, :3])  # (k,3,3) ref <- grasp
    c = np.einsum("kji,kj->ki", Rg, item.centre[None] - o[pm])  # the item's centre, grasp frames
    H = item.hull_points
    H2 = np.sum(H * H, -1)
    got = np.zeros(len(pm), bool)
    for pts, planes in zip(hull_points, piece_planes, strict=True):
        q = np.flatnonzero(~got)
        if len(q) == 0:
            break
        x = pts[rows[pm[q]]]  # (q,V,3) grasp frame
        d2 = np.sum((x - c[q, None]) ** 2, -1)
        k = np.arange(len(q))
        two = np.stack([x[k, np.argmin(d2, 1)], x[k, np.argmax(d2, 1)]], 1)  # nearest, farthest (q,2,3)
        ref = np.einsum("kij,kvj->kvi", Rg[q], two) + o[pm[q]][:, None]  # reference frame
        val = (ref @ P[:, :3].T - P[:, 3]).max(-1)  # (q,2): > 0 outside the item's solid
        hit_q = (val[:, 0] < -EPS_M) & (val[:, 1] > EPS_M)
        if planes is not None and not hit_q.all():
            # the item's hull vertex nearest the piece's centre, inside the piece
            r = np.flatnonzero(~hit_q)
            pc = np.einsum("kij,kj->ki", Rg[q[r]], x[r].mean(1)) + o[pm[q[r]]]  # reference frame
            y = H[np.argmin(H2[None] - 2.0 * pc @ H.T, axis=1)] - o[pm[q[r]]]
            y = np.einsum("kji,kj->ki", Rg[q[r]], y)  # grasp frame
            N, off = planes
            hit_q[r] = np.max(y @ N.T - off[rows[pm[q[r]]]], axis=1) < -EPS_M
        got[q[hit_q]] = True
    hit[rows[pm[got]], pa[got]] = True


def _box_apart(item, R, o, l, h, angles, cs, j, todo) -> np.ndarray:
    """(m,A) poses at which the part's box [l, h] (m,3 rows, grasp frame; symmetric in x) is
    apart from the item's hull; only the poses in ``todo`` (m,A) need an answer (others may
    come back True). (a) the box's own axes, with points whose hull holds the item's; (b) hull
    face planes: min over the box of n.x - d > 0. The candidate planes: for the palm a spread
    of directions, for a finger the planes facing it along the grasp axis (the contact faces)."""
    A = len(angles)
    X = np.maximum(np.abs(l[:, 0]), np.abs(h[:, 0]))
    sep = np.zeros((len(R), A), bool)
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
    pm, pa = np.nonzero(todo & ~sep)
    Pall = item.hull_planes if len(item.hull_planes) else item.sep_planes
    if len(pm) == 0 or len(Pall) == 0:
        return sep
    Rg = R[pm] @ rot_y(angles[pa])[:, :3, :3]  # ref <- grasp
    lb, hb = l[pm], h[pm]
    Xb = np.maximum(np.abs(lb[:, 0]), np.abs(hb[:, 0]))
    ctr, half = _centre_half(Xb, lb, hb)
    if j > 0 and len(Pall) > FINGER_PLANES:
        facing = (1.0 if j == 1 else -1.0) * (R[:, :, 1] @ Pall[:, :3].T)  # (m,F)
        Pk = Pall[np.argpartition(-facing, FINGER_PLANES - 1, axis=1)[:, :FINGER_PLANES]][pm]
    else:
        Ps = item.sep_planes if j == 0 else Pall
        Pk = np.broadcast_to(Ps[None], (len(pm),) + Ps.shape)  # (k,K,4)
    ng = np.matmul(Pk[..., :3], Rg)  # (k,K,3) grasp frame
    low = (
        np.einsum("kfi,ki->kf", Pk[..., :3], o[pm])
        - Pk[..., 3]
        + np.einsum("kfi,ki->kf", ng, ctr)
        - np.einsum("kfi,ki->kf", np.abs(ng), half)
    )
    s_ = (low > EPS_M).any(1)
    sep[pm[s_], pa[s_]] = True
    return sep


PLANE_LUT_CELLS = 16  # a side of each face of the cube map of directions to hull planes


def plane_lut(normals: np.ndarray) -> np.ndarray:
    """A cube map (6 C C,) of directions to the plane whose normal (F,3) is nearest each cell's
    centre direction (C = PLANE_LUT_CELLS): a plane facing a direction in O(1)."""
    if len(normals) == 0:
        return np.zeros(0, np.int64)
    return np.argmax(_cube_dirs(PLANE_LUT_CELLS) @ np.asarray(normals).T, axis=1)


def _plane_lut(item) -> tuple[np.ndarray, np.ndarray]:
    """The item's hull planes (F,4) and their cube map (:func:`plane_lut`), built once per item."""
    lut = getattr(item, "plane_lut", None)
    if lut is None:
        P = item.hull_planes if len(item.hull_planes) else item.sep_planes
        lut = item.plane_lut = (P, plane_lut(P[:, :3]))
    return lut


def _lookup(lut: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Cube-map cells of directions d (k,3) -> the planes the map gives (k,)."""
    return lut[_cell(d, PLANE_LUT_CELLS)]


SUPPORT_LUT_CELLS = 96  # a side of each face of the cube map of an item's support values


@cache
def _cube_dirs(C: int) -> np.ndarray:
    """The unit directions (6 C C, 3) of the centres of a cube map's cells."""
    u = (np.arange(C) + 0.5) / C * 2.0 - 1.0
    a, b = (x.ravel() for x in np.meshgrid(u, u, indexing="ij"))
    dirs = []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            d = np.zeros((C * C, 3))
            d[:, axis], d[:, (axis + 1) % 3], d[:, (axis + 2) % 3] = sign, a, b
            dirs.append(d / np.linalg.norm(d, axis=1, keepdims=True))
    return np.concatenate(dirs)


def _cell(d: np.ndarray, C: int) -> np.ndarray:
    """The cube-map cells (...) of directions d (...,3) (any length)."""
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    ax, ay, az = np.abs(x), np.abs(y), np.abs(z)
    on_x = (ax >= ay) & (ax >= az)
    on_y = ~on_x & (ay >= az)
    m = np.maximum(np.where(on_x, ax, np.where(on_y, ay, az)), 1e-300)
    u = np.where(on_x, y, np.where(on_y, z, x)) / m  # the (axis + 1) % 3 coordinate on the face
    v = np.where(on_x, z, np.where(on_y, x, y)) / m  # the (axis + 2) % 3 one
    axis = np.where(on_x, 0, np.where(on_y, 1, 2))
    positive = np.where(on_x, x, np.where(on_y, y, z)) > 0
    ia = np.clip(((u + 1.0) * 0.5 * C).astype(np.int64), 0, C - 1)
    ib = np.clip(((v + 1.0) * 0.5 * C).astype(np.int64), 0, C - 1)
    return ((2 * axis + positive) * C + ia) * C + ib


@cache
def _cell_radius(C: int) -> np.ndarray:
    """Per cube-map cell (6 C C,), the largest |n - u| over its unit directions n, u its centre
    direction (at a corner of the cell: its edges are great-circle arcs), with a margin."""
    centre = _cube_dirs(C)
    h = 1.0 / C
    u = (np.arange(C) + 0.5) / C * 2.0 - 1.0
    a, b = (x.ravel() for x in np.meshgrid(u, u, indexing="ij"))
    out = np.zeros(len(centre))
    for axis in range(3):
        for k, sign in enumerate((-1.0, 1.0)):
            sl = slice((2 * axis + k) * C * C, (2 * axis + k + 1) * C * C)
            for da in (-h, h):
                for db in (-h, h):
                    d = np.zeros((C * C, 3))
                    d[:, axis], d[:, (axis + 1) % 3], d[:, (axis + 2) % 3] = sign, a + da, b + db
                    d /= np.linalg.norm(d, axis=1, keepdims=True)
                    out[sl] = np.maximum(out[sl], np.linalg.norm(d - centre[sl], axis=1))
    return out * (1.0 + 1e-6) + 1e-12


def _support_low(item, n: np.ndarray) -> np.ndarray:
    """A lower bound of min over the item of n.(x - c), c the item's centre, for unit directions
    n (...,3) in the reference frame: with S(u) = min over points whose hull holds the item of
    u.(x - c) at the centre direction u of n's cube-map cell, min n.(x - c) >= S(u) - |n - u| r
    >= S(u) - rho r (r: the points' largest distance from c, rho: the cell's radius). The bound
    per cell is built once per item."""
    low = getattr(item, "support_lut", None)
    if low is None:
        pts = item.axis_points - item.centre
        S = np.min(_cube_dirs(SUPPORT_LUT_CELLS) @ pts.T, axis=1)  # (cells,)
        low = item.support_lut = S - _cell_radius(SUPPORT_LUT_CELLS) * float(np.linalg.norm(pts, axis=1).max())
    return low[_cell(n, SUPPORT_LUT_CELLS)]


def _boxes_apart(item, R, o, angles, cs, part_boxes, piece_of, hulls, todo) -> tuple[np.ndarray, list]:
    """(m,A) poses at which every one of a part's boxes (``part_boxes``: [(lo, hi)], (m,3) each,
    grasp frame, symmetric in x) is apart from the item's hull, or the convex piece the box
    bounds (``piece_of``; ``hulls``: per piece its planes' normals (F,3) and offsets (m,F)) is, among the poses in ``todo`` (m,A) (False elsewhere). Per box, (a) the item's
    extents along the grasp frame's axes (from points whose hull holds its hull, computed once
    for all boxes); (b) where that fails, the one hull plane facing from the item's centre
    towards the box's point nearest to it (a cube map of directions to planes): min over the
    box of n.x - d > 0. Where a piece's boxes fail, (c) the piece's plane facing the item's
    centre from the piece's: those points all beyond it. A pose leaves ``todo`` at its first
    piece not shown apart."""
    todo = todo.copy()
    ext = la = None
    if len(item.axis_points) <= 2 * MAX_AXIS_VERTS:
        la = np.matmul(item.axis_points[None] - o[:, None], R)  # (m,V,3)
        # x and z at every angle in one product: x = b c - a s, z = a c + b s, (a, b) = (z, x) at 0
        A = len(angles)
        D = np.zeros((3, 2 * A))
        D[0, :A], D[2, :A], D[0, A:], D[2, A:] = cs[:, 0], -cs[:, 1], cs[:, 1], cs[:, 0]
        xz = np.matmul(D.T, np.swapaxes(la, 1, 2))  # (m,2A,V): the reductions run along rows
        lo, hi = xz.min(2), xz.max(2)
        ext = lo[:, :A], hi[:, :A], lo[:, A:], hi[:, A:], la[..., 1].min(1)[:, None], la[..., 1].max(1)[:, None]
        del xz
    P, lut = _plane_lut(item)
    Rg_all = np.matmul(R[:, None], rot_y(angles)[None, :, :3, :3])  # (m,A,3,3) ref <- grasp
    c_all = np.einsum("maji,mj->mai", Rg_all, item.centre[None] - o)  # the item's centre, grasp frames
    piece_of = np.asarray(piece_of)
    oks: list[np.ndarray] = []  # per piece: shown apart (False where not tried)
    for k in range(int(piece_of.max()) + 1 if len(piece_of) else 0):
        ok = todo.copy()  # poses whose boxes of this piece are all apart so far
        for b in np.flatnonzero(piece_of == k):
            l, h = part_boxes[b]
            X = np.maximum(np.abs(l[:, 0]), np.abs(h[:, 0]))
            if ext is not None:
                xmin, xmax, zmin, zmax, ymin, ymax = ext
                apart = (
                    (zmin > h[:, 2, None])
                    | (zmax < l[:, 2, None])
                    | (xmin > X[:, None])
                    | (xmax < -X[:, None])
                    | (ymin > h[:, 1, None])
                    | (ymax < l[:, 1, None])
                )
                pm, pa = np.nonzero(ok & ~apart)
            else:
                pm, pa = np.nonzero(ok)
            if len(pm) == 0 or len(P) == 0:
                ok[pm, pa] = False
                continue
            Rg, c = Rg_all[pm, pa], c_all[pm, pa]
            lb, hb = l[pm], h[pm]
            Xb = X[pm]
            ctr, half = _centre_half(Xb, lb, hb)
            d = np.einsum("kij,kj->ki", Rg, np.clip(c, ctr - half, ctr + half) - c)  # (k,3) ref frame
            pl = P[_lookup(lut, d)]  # (k,4)
            ng = np.einsum("ki,kij->kj", pl[:, :3], Rg)  # (k,3) grasp frame
            low = np.sum(pl[:, :3] * o[pm], -1) - pl[:, 3] + np.sum(ng * ctr, -1) - np.sum(np.abs(ng) * half, -1)
            fail = ~(low > EPS_M)
            ok[pm[fail], pa[fail]] = False
        pm, pa = np.nonzero(todo & ~ok)
        if len(pm) and k < len(hulls) and la is not None:  # (the support map needs few points too)
            # (c) every plane of the piece: the item's lowest value on it (a lower bound from
            # its support map) beyond the plane's offset
            N, off = hulls[k][0], hulls[k][1]
            Rg = Rg_all[pm, pa]
            n_ref = np.swapaxes(np.matmul(Rg, N.T), 1, 2)  # (k,F,3) the normals, ref frame
            # n_ref.(c - o) = N.(Rg^T (c - o)): the item's centre in the grasp frames
            low = _support_low(item, n_ref) + c_all[pm, pa] @ N.T
            beyond = (low > off[pm] + EPS_M).any(1)
            ok[pm[beyond], pa[beyond]] = True
        oks.append(ok)
        todo &= ok
    return todo, oks


def sphere_pass(items, R0, o0, angles, boxes, item_near, outside_ok, open_, coll, refine_budget: float) -> None:
    """The sphere hierarchy of every item against each part, level by level (in place).

    A part whose outer boxes, grown by a sphere's radius, meet no sphere is free at that angle; a
    sphere inside an inner box, on a component reaching outside the part, collides. Spheres near
    an angle still open are refined a level while that paints fewer than ``refine_budget``
    spheres per open angle; the (pair, part) rows beyond it stay open for FCL."""
    n, A = open_.shape[0], open_.shape[2]
    painter = _Painter(angles)
    frozen = np.zeros((n, 3), bool)  # (pair, part) left to FCL instead of refined
    # a part made of convex pieces (a linkage finger) against convex solids only: the hull
    # pass's piece tests decide what the spheres would (measured: <1 % of the poses more, at
    # the cost of 8 slabs a piece), so what they leave open goes to FCL
    skip = [j for j in range(3) if boxes[j].get("hulls") and all(it.solid_convex for it in items)]
    frozen[:, skip] = True
    # candidates per (item, part): pair rows and sphere indices at the current level
    cands = {}
    for i, item in enumerate(items):
        for j in range(3):
            if j in skip:
                continue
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
        frozen |= cost > min(float(refine_budget), 1e300) * open_.sum(2)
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


def convex_inside(items, T0, angles, boxes, item_near, free_part, coll) -> None:
    """Convex solids: a part whose box no hull point comes near is wholly inside or outside that
    hull; its box centre tells which. Marks the parts inside as colliding, not free (in place).
    T0 (n,4,4): the base grasp frames."""
    if not any(it.convex for it in items):
        return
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
