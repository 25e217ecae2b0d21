"""The hand against axis-aligned boxes (the tray walls): exact triangle-box tests, FCL for the rest.

An environment of boxes aligned with the reference frame (a tray's walls) is a special case the
general certificates (:mod:`datagen.collision.certificates`) handle with many cover points on
large flat faces. Here the hand's own triangles meet the boxes directly, every approach angle
of every pair at once, with FCL's semantics for a surface part against a convex solid (a
collision is a triangle of the part touching the solid):

1. a part whose vertices stay farther from a box than their farthest distance from the grasp
   origin (they turn about the grasp axis through it) is free of that box at every angle;
2. per pose: the vertices' axis-aligned bounds apart from the box by more than ``EPS_M`` (the
   part lies in its vertices' hull): free; a vertex inside the box by more than ``EPS_M`` on
   every axis (its triangles enter the solid): collision;
3. what is left, triangle by triangle with the 13 axes of the separating-axis theorem (the box's
   axes, the triangle's normal, edge x box axis): every triangle apart by more than ``EPS_M``:
   free; one overlapping by more than ``EPS_M`` on every axis (the penetration depth of two
   convex polytopes is their least overlap over those axes): collision;
4. poses within ``EPS_M`` of touching go to plain FCL (``HandCollisionChecker``'s per-pose path
   on the same boxes).

A box larger than the part in every direction cannot lie wholly inside the part's surface
(where FCL would see no triangle touching it); :class:`BoxChecker` refuses smaller boxes.
"""

from __future__ import annotations

import numpy as np

from datagen.collision.certificates import EPS_M
from datagen.collision.checker import CheckStats, HandCollisionChecker
from datagen.collision.items import gripper_parts, rot_y

PAIRS_PER_BLOCK = 64  # pairs whose (vertices x angles) coordinates are held at once


class BoxChecker:
    """The hand against boxes ``[lo[b], hi[b]]`` (B,3) aligned with the reference frame.

    :meth:`grasp_collisions` takes and returns what :meth:`HandCollisionChecker.grasp_collisions`
    does and gives exactly its answers (plain FCL's) on the same boxes as convex solids. The
    fallback checker's cover points (``fallback_cover_spacing_m``) are built once and never
    used: only its FCL objects are."""

    def __init__(self, gripper, boxes: list, transforms: list, fallback_cover_spacing_m: float = 0.01):
        """boxes: one ``[trimesh box]`` per box (the convex-solid entries of
        :meth:`HandCollisionChecker.set_environment`, e.g. :func:`datagen.mjcf.tray_walls`), each
        axis-aligned, placed by a translation in ``transforms``."""
        if len(boxes) != len(transforms) or not boxes:
            raise ValueError(f"BoxChecker: {len(boxes)} boxes but {len(transforms)} transforms")
        lo, hi = [], []
        for k, (entry, T) in enumerate(zip(boxes, transforms, strict=True)):
            T = np.asarray(T, dtype=np.float64)
            v = np.asarray(entry[0].vertices, dtype=np.float64) if len(entry) == 1 else np.zeros((0, 3))
            b0, b1 = (v.min(0), v.max(0)) if len(v) else (np.zeros(3), np.zeros(3))
            corners = np.all(np.isclose(v, b0, rtol=0, atol=1e-12) | np.isclose(v, b1, rtol=0, atol=1e-12))
            if T.shape != (4, 4) or not np.array_equal(T[:3, :3], np.eye(3)) or len(v) != 8 or not corners or np.any(b1 <= b0):
                raise ValueError(f"BoxChecker: entry {k} is not one axis-aligned box placed by a translation")
            lo.append(T[:3, 3] + b0)
            hi.append(T[:3, 3] + b1)
        self.lo, self.hi = np.array(lo), np.array(hi)
        self.gripper = gripper
        parts = gripper_parts(gripper)
        self._verts = {k: parts[k].vertices for k in ("palm", "finger")}
        self._faces = {k: parts[k].faces for k in ("palm", "finger")}
        self._edges = {
            k: np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1), axis=0)
            for k, f in self._faces.items()
        }
        # a box smaller than the hand could sit inside a part without touching a triangle
        reach = max(float(np.linalg.norm(v.max(0) - v.min(0))) for v in self._verts.values())
        if np.any((self.hi - self.lo).max(1) <= reach):
            raise ValueError(f"BoxChecker: every box must be longer than the hand's largest part ({reach:.3f} m) along one axis")
        # the FCL fallback on the same solids, in the same order
        self.fcl = HandCollisionChecker(gripper, cover_spacing_m=fallback_cover_spacing_m)
        self.fcl.set_environment(boxes, transforms)
        self.stats = CheckStats()

    def grasp_collisions(self, T_ref_grasp, angles, width_m, poses=None) -> np.ndarray:
        """(N,4,4) grasp frames at angle 0, (A,) angles, (N,) openings -> (N,A) bool (pose (n, a) is
        ``T_ref_grasp[n] @ rot_y(angles[a])`` with the hand ``gripper.T_grasp_hand`` behind it);
        ``poses`` (N,A) bool: only these are asked, the others come back False."""
        T0 = np.asarray(T_ref_grasp, dtype=np.float64).reshape(-1, 4, 4)
        angles = np.asarray(angles, dtype=np.float64).reshape(-1)
        w = np.broadcast_to(np.asarray(width_m, dtype=np.float64), (len(T0),)).astype(np.float64)
        N, A = len(T0), len(angles)
        ask = np.ones((N, A), bool) if poses is None else np.asarray(poses, dtype=bool)
        if ask.shape != (N, A):
            raise ValueError(f"grasp_collisions: poses must be ({N}, {A}) bool, got {ask.shape}")
        out = np.zeros((N, A), bool)
        stats = CheckStats(poses=int(ask.sum()))
        if N and A:
            undecided = np.zeros((N, A, 3, len(self.lo)), bool)
            for s in range(0, N, PAIRS_PER_BLOCK):
                sl = slice(s, s + PAIRS_PER_BLOCK)
                out[sl], undecided[sl] = self._decide(T0[sl], angles, w[sl], ask[sl])
            undecided &= ~out[:, :, None, None]
            pn, pa = np.nonzero(undecided.any((2, 3)))
            stats.collision_prefilter = int(out.sum())
            stats.free_prefilter = stats.poses - stats.collision_prefilter - len(pn)
            if len(pn):
                T_hand = T0[pn] @ rot_y(angles)[pa] @ self.gripper.T_grasp_hand
                hit, calls = self.fcl._fcl_poses(T_hand, w[pn], undecided[pn, pa].any(2), undecided[pn, pa])
                out[pn, pa] = hit
                stats.fcl_poses, stats.fcl_calls = len(pn), calls
        self.stats.add(stats)
        return out

    # ----------------------------------------------------------------- internals
    def _part_points(self, T0, w):
        """Per part (palm, left, right): its mesh name, its vertices in the reference frame at
        angle a as ``base + cos(a) U + sin(a) W``, each (n,V,3), and its vertices' largest
        distance from the grasp origin (n,)."""
        Tgh = self.gripper.T_grasp_hand
        left, right = self.gripper.finger_transforms(w)
        R0, o0 = T0[:, :3, :3], T0[:, :3, 3]
        out = []
        for name, T in (("palm", np.broadcast_to(Tgh, (len(w), 4, 4))), ("finger", Tgh @ left), ("finger", Tgh @ right)):
            v = self._verts[name]
            q = np.einsum("nij,vj->nvi", T[:, :3, :3], v) + T[:, None, :3, 3]  # grasp frame at angle 0
            qx, qy, qz = q[..., 0, None], q[..., 1, None], q[..., 2, None]
            r0, r1, r2 = R0[:, None, :, 0], R0[:, None, :, 1], R0[:, None, :, 2]
            # R0 rot_y(a) q = r0 (c qx + s qz) + r1 qy + r2 (c qz - s qx)
            base = o0[:, None] + qy * r1
            U = qx * r0 + qz * r2
            W = qz * r0 - qx * r2
            out.append((name, base, U, W, np.linalg.norm(q, axis=-1).max(1)))
        return out

    def _decide(self, T0, angles, w, ask):
        """(n,A) certain collisions and (n,A,3,B) part-box combinations left to FCL, one block;
        only the poses in ``ask`` (n,A) are looked at."""
        n, A, B = len(T0), len(angles), len(self.lo)
        c, s = np.cos(angles), np.sin(angles)
        coll = np.zeros((n, A), bool)
        open_ = np.zeros((n, A, 3, B), bool)
        R0, o0 = T0[:, :3, :3], T0[:, :3, 3]
        # the rotated grasp frames' axes in the reference frame, (n,A,3 rows,3 columns):
        # R0 rot_y(a) = [c r0 - s r2, r1, s r0 + c r2]
        r0, r1, r2 = R0[:, None, :, 0], R0[:, None, :, 1], R0[:, None, :, 2]
        ca, sa = c[None, :, None], s[None, :, None]
        Ra = np.stack([ca * r0 - sa * r2, np.broadcast_to(r1, (n, A, 3)), sa * r0 + ca * r2], -1)
        bits = np.array([1, 2, 4], np.uint8)
        part_boxes = self.fcl._boxes(w)  # per part: outer boxes in the rotated grasp frame, grown by EPS_M
        for j, (name, base, U, W, rmax) in enumerate(self._part_points(T0, w)):
            for b in range(B):
                lo, hi = self.lo[b], self.hi[b]
                gap = np.linalg.norm(np.maximum(np.maximum(lo - o0, o0 - hi), 0.0), axis=1)  # origin to box
                rows = np.flatnonzero(gap <= rmax + EPS_M)
                if len(rows) == 0:
                    continue
                rows = rows[ask[rows].any(1)]
                if len(rows) == 0:
                    continue
                near = ask[rows] & ~self._outer_apart(Ra[rows], o0[rows], part_boxes[j]["outer"], rows, lo, hi)  # (m,A)
                pm, pa = np.nonzero(near)
                if len(pm) == 0:
                    continue
                P = base[rows[pm]] + c[pa, None, None] * U[rows[pm]] + s[pa, None, None] * W[rows[pm]]  # (k,V,3)
                # outcodes: the sides of the box shrunk (grown) by EPS_M each vertex is beyond
                shrunk = ((P <= lo + EPS_M) @ bits) | ((P >= hi - EPS_M) @ (bits << 3))  # (k,V)
                inside = (shrunk == 0).any(1)  # a vertex inside by more than EPS_M
                k = np.flatnonzero(~inside)
                inside[k[self._edges_inside(P[k], shrunk[k], name, lo, hi)]] = True
                coll[rows[pm[inside]], pa[inside]] = True
                rest = np.flatnonzero(~inside)
                if len(rest) == 0:
                    continue
                grown = ((P[rest] < lo - EPS_M) @ bits) | ((P[rest] > hi + EPS_M) @ (bits << 3))
                hit, free = self._triangles(P[rest], grown, self._faces[name], lo, hi)
                coll[rows[pm[rest[hit]]], pa[rest[hit]]] = True
                left = rest[~hit & ~free]
                open_[rows[pm[left]], pa[left], j, b] = True
        return coll, open_

    @staticmethod
    def _outer_apart(Ra, o0, outer, rows, lo, hi):
        """(m,A) poses whose every outer box of a part is apart from the box [lo, hi] by more
        than EPS_M on one of the two boxes' face axes (the outer boxes are grown by EPS_M)."""
        wc, wh = 0.5 * (lo + hi), 0.5 * (hi - lo)
        apart = np.ones(Ra.shape[:2], bool)
        absR = np.abs(Ra)
        for blo, bhi in outer:
            bc, bh = 0.5 * (blo[rows] + bhi[rows]), 0.5 * (bhi[rows] - blo[rows])  # (m,3) rotated grasp frame
            d = o0[:, None] + np.einsum("naij,nj->nai", Ra, bc) - wc  # box centres' offset, reference frame
            sep = (np.abs(d) > np.einsum("naij,nj->nai", absR, bh) + wh + EPS_M).any(-1)
            sep |= (np.abs(np.einsum("naij,nai->naj", Ra, d)) > bh[:, None] + np.einsum("naij,i->naj", absR, wh) + EPS_M).any(-1)
            apart &= sep
        return apart

    def _edges_inside(self, P, shrunk, name, lo, hi):
        """(k,) poses with a mesh edge passing more than EPS_M inside the box (its triangles
        enter the solid by that much); ``shrunk`` (k,V): the vertices' outcodes."""
        e = self._edges[name]
        kk, ee = np.nonzero((shrunk[:, e[:, 0]] & shrunk[:, e[:, 1]]) == 0)  # not both beyond one side
        out = np.zeros(len(P), bool)
        if len(kk) == 0:
            return out
        p0 = P[kk, e[ee, 0]]
        d = P[kk, e[ee, 1]] - p0  # (L,3)
        blo, bhi = lo + EPS_M, hi - EPS_M
        with np.errstate(divide="ignore", invalid="ignore"):
            t0, t1 = (blo - p0) / d, (bhi - p0) / d
        flat = d == 0.0
        within = (p0 > blo) & (p0 < bhi)
        enter = np.where(flat, np.where(within, -np.inf, np.inf), np.minimum(t0, t1)).max(-1)
        leave = np.where(flat, np.where(within, np.inf, -np.inf), np.maximum(t0, t1)).min(-1)
        out[kk[np.maximum(enter, 0.0) < np.minimum(leave, 1.0)]] = True
        return out

    @staticmethod
    def _triangles(V, grown, faces, lo, hi):
        """Triangles of K poses' parts (vertices V (K,V,3), their outcodes ``grown`` (K,V) against
        the box grown by EPS_M) against one box: (K,) one triangle overlapping it by more than
        EPS_M on every separating axis, (K,) every triangle apart by more than EPS_M."""
        K = len(V)
        # apart along a box axis: all three vertices beyond one side of the grown box
        kk, ff = np.nonzero((grown[:, faces[:, 0]] & grown[:, faces[:, 1]] & grown[:, faces[:, 2]]) == 0)
        hit = np.zeros(K, bool)
        free = np.ones(K, bool)
        if len(kk) == 0:
            return hit, free
        t = V[kk[:, None], faces[ff]]  # (L,3,3)
        centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
        e = np.stack([t[:, 1] - t[:, 0], t[:, 2] - t[:, 1], t[:, 0] - t[:, 2]], 1)  # (L,3,3)
        # edge x box axis (x, y, z): (0, ez, -ey), (-ez, 0, ex), (ey, -ex, 0)
        z = np.zeros_like(e[..., 0])
        ex, ey, ez = e[..., 0], e[..., 1], e[..., 2]
        axes = np.concatenate(
            [
                np.cross(e[:, 0], e[:, 1])[:, None],
                np.stack([z, ez, -ey], -1),
                np.stack([-ez, z, ex], -1),
                np.stack([ey, -ex, z], -1),
            ],
            1,
        )  # (L,10,3)
        norm = np.linalg.norm(axes, axis=-1)
        ok = norm > 1e-12
        axes = axes / np.where(ok, norm, 1.0)[..., None]
        proj = np.einsum("lak,lvk->lav", axes, t)  # (L,10,3)
        bc = axes @ centre  # (L,10)
        br = np.abs(axes) @ half
        sep = np.maximum(proj.min(-1) - (bc + br), (bc - br) - proj.max(-1))
        tmn, tmx = t.min(1), t.max(1)
        sep_box = np.maximum(tmn - hi, lo - tmx).max(-1)  # the box's own axes
        S = np.maximum(np.where(ok, sep, -np.inf).max(-1), sep_box)  # (L,) the least separation over all 13 axes
        np.logical_or.at(hit, kk, S < -EPS_M)
        np.logical_and.at(free, kk, S > EPS_M)
        return hit, free
