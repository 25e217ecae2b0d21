"""TSDF fusion of depth images in torch, vectorised over voxels (GPU when present).

Volume layout (the shard format's): ``tsdf`` and ``weight`` are (X,Y,Z) tensors indexed x, y,
z; voxel (i,j,k) has its centre at ``origin + (ijk + 0.5) * voxel_size_m`` (world, metres).
The TSDF is stored in truncation units in [-1, 1]: > 0 free space in front of the surface,
< 0 behind it (inside), 0 on it. ``weight`` counts the frames that observed the voxel (0 =
never observed; an unobserved voxel keeps tsdf = 1).

Fusion is the projective TSDF of Curless & Levoy / KinectFusion: every voxel centre is
projected into the frame; where the depth image has a return ``d`` and the voxel's camera
depth is ``z``, ``sdf = d - z``; voxels with ``sdf >= -truncation`` take the running average
of ``min(sdf / truncation, 1)`` with weight 1 per frame (voxels further behind the surface are
occluded and left alone).

Speed: the projection is affine in the voxel indices, so the pixel coordinates times depth
``(u z, v z, z)`` are sums of 1-D ramps (one broadcast add each instead of a (N,3)x(3,3)
matmul); the depth image gets a zero border so out-of-image voxels read "no return" without
bounds masks; masks are float32 (torch's CPU comparisons into float are several times faster
than into bool); slabs whose 8 corners project outside the image are skipped; and on the CPU the
volume is swept in x-slabs of ``slab_voxels`` so each slab's temporaries stay in cache. About 12
float passes over the volume per frame. On the CPU the same operations run compiled, one visit per
voxel (:mod:`datagen.kernels`; the volume bit for bit the torch code's, which stays the
reference, the GPU's path, and the CPU's with ``DATAGEN_KERNELS=0``).

Lookups (every reader of a volume goes through :class:`TSDFVolume`: the detector, the eval
loop, the scene stage's observed flags): a volume built from stored arrays
(:meth:`TSDFVolume.from_arrays`) or copied from one being fused (:meth:`TSDFVolume.copy`) is
read two ways. The detector's reads (:meth:`~TSDFVolume.sample`, :meth:`~TSDFVolume.free`,
:meth:`~TSDFVolume.poses_free`, ...) are float32 trilinear lookups by torch's ``grid_sample``
with unobserved voxels read as -1; the dataset's reads (:meth:`~TSDFVolume.sample_with_weight`,
:meth:`~TSDFVolume.pairs_observed`) are float64 trilinear in numpy with the smallest corner
weight.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from datagen import kernels
from datagen.runtime import resolve_device


def volume_origin(volume_cfg) -> np.ndarray:
    """World origin (3,) of the volume: centred on the tray in x, y; floor_voxels below z = 0."""
    shape = np.array(volume_cfg.shape, dtype=np.float64)
    v = float(volume_cfg.voxel_size_m)
    return np.array([-0.5 * shape[0] * v, -0.5 * shape[1] * v, -float(volume_cfg.floor_voxels) * v])


class TSDFVolume:
    """A TSDF volume: fused frame by frame, and read by trilinear lookups at world points.

    origin (3,) world position (m) of the corner of voxel (0, 0, 0) (voxel centres at
    ``origin + (ijk + 0.5) * voxel_size_m``), voxel_size_m, shape (X,Y,Z), truncation_m.

    Two ways to get one:

    * ``TSDFVolume(origin, voxel_size_m, shape, truncation_m, device)`` (or :meth:`from_config`):
      an empty volume to fuse depth frames into (:meth:`integrate`); its state lives in float32
      torch tensors on ``device`` ('cpu' or 'cuda');
    * :meth:`from_arrays`: a read-only volume over stored arrays (a shard's volume, an analytic
      field); :meth:`copy` takes one from a volume being fused.

    ``tsdf`` / ``weight`` are (X,Y,Z) host arrays: float32 truncation units in [-1, 1] (> 0
    free, < 0 inside; unobserved voxels of a fused volume keep 1) and the fusion weights
    (frames that observed the voxel, 0 = never; None for a read-only volume given none).
    Voxels of weight 0 are masked out of marching cubes (no phantom surface where the observed
    region ends), count as occupied in the detector's lookups (a gripper point there is not known
    to be free, and a ray through them has not left the object), and an exit crossing must lie
    between observed samples.

    floor_z: world height of the support surface (default: ``origin[2]``).
    outside_free_above_z: points outside the volume count as free above this height (default:
    ``floor_z``; set it to the top of the tray walls to keep the hand off them).
    """

    def __init__(self, origin, voxel_size_m: float, shape, truncation_m: float, device: str = "cpu", slab_voxels: int = 8):
        import torch

        self.torch = torch
        self._geometry(origin, voxel_size_m, truncation_m)
        self.shape = tuple(int(s) for s in shape)
        self.device = torch.device(device)
        # GPU: one pass over the whole volume; CPU: cache-sized slabs.
        self.slab = self.shape[0] if self.device.type == "cuda" else max(1, int(slab_voxels))
        self._tsdf_t = torch.ones(self.shape, dtype=torch.float32, device=self.device)
        self._weight_t = torch.zeros(self.shape, dtype=torch.float32, device=self.device)
        self._tsdf = self._weight = None
        self.frames = 0
        X, Y, Z = self.shape
        dev = self.device
        # voxel centre coordinates relative to the origin along each axis (1-D ramps)
        self._ramp = [(torch.arange(n, dtype=torch.float64, device=dev) + 0.5) * self.voxel_size_m for n in (X, Y, Z)]
        s = self.slab
        self._buf = [torch.empty((s, Y, Z), dtype=torch.float32, device=dev) for _ in range(3)]
        # masks are float32 (0/1): torch's CPU comparisons into float outputs are ~4x faster than
        # into bool, and they multiply straight into the update
        self._mask = torch.empty((s, Y, Z), dtype=torch.float32, device=dev)
        self._tmp_mask = torch.empty((s, Y, Z), dtype=torch.float32, device=dev)
        self._padded = None  # the depth image with its zero border, kept for the next frame of that size
        self._kernel = self.device.type == "cpu" and kernels.enabled()  # the compiled loop (datagen.kernels)
        self.unseen_free_beyond_m = None  # unseen voxels occupied for the free tests (see from_arrays)

    def _geometry(self, origin, voxel_size_m, truncation_m, floor_z=None, outside_free_above_z=None) -> None:
        self.origin = np.asarray(origin, dtype=np.float64).reshape(3)
        self.voxel_size_m = float(voxel_size_m)
        self.truncation_m = float(truncation_m)
        if not self.voxel_size_m > 0 or not self.truncation_m > 0:
            raise ValueError(f"voxel_size_m and truncation_m must be > 0, got {voxel_size_m}, {truncation_m}")
        self.floor_z = float(self.origin[2]) if floor_z is None else float(floor_z)
        self.outside_free_above_z = self.floor_z if outside_free_above_z is None else float(outside_free_above_z)
        self._invalidate()

    def _invalidate(self) -> None:
        """Drop the cached lookup grids and host copies (the volume's values changed)."""
        self._grid = None
        self._fgrid = None
        self._host = None

    @classmethod
    def from_config(cls, volume_cfg, device: str | None = None) -> TSDFVolume:
        return cls(
            volume_origin(volume_cfg),
            volume_cfg.voxel_size_m,
            volume_cfg.shape,
            volume_cfg.truncation_m,
            device=device or resolve_device(volume_cfg.device, "volume.device"),
            slab_voxels=volume_cfg.slab_voxels,
        )

    @classmethod
    def from_arrays(
        cls,
        tsdf,
        origin,
        voxel_size_m: float,
        truncation_m: float,
        weight=None,
        floor_z: float | None = None,
        outside_free_above_z: float | None = None,
        unseen_free_beyond_m: float | None = None,
    ) -> TSDFVolume:
        """A read-only volume over ``tsdf`` (X,Y,Z) (kept as float32) and optional ``weight``
        (X,Y,Z) (kept in its own dtype). ``unseen_free_beyond_m``: for the free-space tests
        (:meth:`free`, :meth:`poses_free`), unseen voxels (weight 0) farther than this from every
        seen occupied one (weight > 0, TSDF <= 0), and above the floor, count as free; None:
        every unseen voxel is occupied."""
        self = cls.__new__(cls)
        self.torch = None
        tsdf = np.ascontiguousarray(tsdf, dtype=np.float32)
        if tsdf.ndim != 3 or min(tsdf.shape) < 2:
            raise ValueError(f"TSDF volume must be (X, Y, Z) with every side >= 2, got shape {tsdf.shape}")
        if not np.isfinite(tsdf).all():
            raise ValueError("TSDF volume holds non-finite values")
        if weight is not None:
            if np.shape(weight) != tsdf.shape:
                raise ValueError(f"weight shape {np.shape(weight)} differs from the TSDF's {tsdf.shape}")
            weight = np.asarray(weight)
        self._geometry(origin, voxel_size_m, truncation_m, floor_z, outside_free_above_z)
        self._tsdf, self._weight = tsdf, weight
        self._tsdf_t = self._weight_t = None
        self.unseen_free_beyond_m = None if unseen_free_beyond_m is None else float(unseen_free_beyond_m)
        self.shape = tsdf.shape
        self.device = None
        self.frames = 0
        return self

    def copy(self, **kwargs) -> TSDFVolume:
        """A read-only copy of the current values (``floor_z``, ``outside_free_above_z`` as
        :meth:`from_arrays`; default: this volume's)."""
        kw = {
            "floor_z": self.floor_z,
            "outside_free_above_z": self.outside_free_above_z,
            "unseen_free_beyond_m": self.unseen_free_beyond_m,
            **kwargs,
        }
        w = self.weight
        return TSDFVolume.from_arrays(
            self.tsdf.copy(), self.origin, self.voxel_size_m, self.truncation_m, weight=None if w is None else w.copy(), **kw
        )

    # ----------------------------------------------------------------- host arrays
    @property
    def tsdf(self) -> np.ndarray:
        """(X,Y,Z) float32 host array (a view of the fused tensor on the CPU, a copy from a GPU)."""
        return self._tsdf if self._tsdf_t is None else self._host_arrays()[0]

    @property
    def weight(self) -> np.ndarray | None:
        """(X,Y,Z) fusion weights on the host (float32 for a fused volume), or None."""
        return self._weight if self._tsdf_t is None else self._host_arrays()[1]

    def _host_arrays(self):
        if self._host is None:
            self._host = (self._tsdf_t.detach().cpu().numpy(), self._weight_t.detach().cpu().numpy())
        return self._host

    # ----------------------------------------------------------------- fusion
    def reset(self) -> None:
        self._writable()
        self._tsdf_t.fill_(1.0)
        self._weight_t.zero_()
        self.frames = 0
        self._invalidate()

    def _writable(self) -> None:
        if self._tsdf_t is None:
            raise ValueError("this TSDF volume is read-only (from stored arrays); fuse into TSDFVolume(...)")

    def integrate(self, depth, K: np.ndarray, T_world_camera: np.ndarray, near_m: float = 1e-3) -> None:
        """Fuse one depth image (H,W) metres (0 = no return; numpy or torch), pinhole K (3,3)
        and OpenCV T_world_camera (4,4). Pixel (v,u) covers [u,u+1) x [v,v+1) in K's coordinates.

        Voxels nearer the camera than ``max(near_m, 1.01 truncation)`` are left alone."""
        self._writable()
        self._invalidate()
        torch = self.torch
        depth_t = torch.as_tensor(
            np.ascontiguousarray(depth, dtype=np.float32) if isinstance(depth, np.ndarray) else depth, dtype=torch.float32
        ).to(self.device)
        H, W = depth_t.shape
        # A zero border: pixels outside the image read "no return", so no bounds masks are needed.
        # The buffer is kept (its border stays zero): a fresh megabyte per frame costs its page
        # faults again.
        padded = self._padded
        if padded is None or padded.shape != (H + 2, W + 2):
            padded = self._padded = torch.zeros((H + 2, W + 2), dtype=torch.float32, device=self.device)
        padded[1:-1, 1:-1] = depth_t
        depth_flat = padded.reshape(-1)
        K = np.asarray(K, dtype=np.float64)
        T = np.asarray(T_world_camera, dtype=np.float64)
        R_cw = T[:3, :3].T  # world -> camera rotation
        M = K @ R_cw  # rows give (u z, v z, z)
        b = M @ (self.origin - T[:3, 3])  # value at the origin
        X, Y, Z = self.shape
        ramps = [r.cpu().numpy() for r in self._ramp]
        dev = self.device
        # (Y,Z) part of each affine row, shared by every slab; the x part per slab
        yz = [
            torch.as_tensor((M[r, 1] * ramps[1])[:, None] + (M[r, 2] * ramps[2])[None, :] + b[r], dtype=torch.float32, device=dev)
            for r in range(3)
        ]
        xs = [torch.as_tensor(M[r, 0] * ramps[0], dtype=torch.float32, device=dev) for r in range(3)]
        trunc = self.truncation_m
        # a return d = 0 gives sdf = -z < -trunc, so "sdf >= -trunc" alone also rejects no-returns
        near = max(float(near_m), 1.01 * trunc)
        modes = self._slab_modes(M, b, ramps, near, W, H)
        if self._kernel:
            kernels.fuse(
                self._tsdf_t.numpy(),
                self._weight_t.numpy(),
                depth_flat.numpy(),
                [t.numpy() for t in yz],
                [t.numpy() for t in xs],
                modes,
                self.slab,
                near,
                trunc,
                W,
                H,
            )
            self.frames += 1
            return
        for s, mode in enumerate(modes.tolist()):
            if mode == 0:
                continue
            i0 = s * self.slab
            i1 = min(X, i0 + self.slab)
            n = i1 - i0
            uz, vz, z = (torch.add(yz[r][None, :, :], xs[r][i0:i1, None, None], out=self._buf[r][:n]) for r in range(3))
            m = self._mask[:n]
            behind = mode == 2
            if behind:  # rare: part of the slab too near the camera
                zmask = torch.ge(z, near, out=self._tmp_mask[:n])
                z.clamp_(min=near)
            u = uz.div_(z).add_(1.0).clamp_(0.0, W + 1.0)  # +1: the padded image's column
            v = vz.div_(z).add_(1.0).clamp_(0.0, H + 1.0)
            idx = v.floor_().mul_(float(W + 2)).add_(u.floor_()).to(torch.int32)  # exact below 2**24
            d = torch.index_select(depth_flat, 0, idx.reshape(-1)).reshape(n, Y, Z)
            sdf = d.sub_(z)
            torch.ge(sdf, -trunc, out=m)  # float mask: 1 where the voxel is updated
            if behind:
                m.mul_(zmask)
            obs = sdf.div_(trunc).clamp_(max=1.0)
            w = self._weight_t[i0:i1]
            w.add_(m)
            wt = torch.clamp(w, min=1.0, out=self._buf[0][:n])
            self._tsdf_t[i0:i1].lerp_(obs, m.div_(wt))
        self.frames += 1

    def _slab_modes(self, M, b, ramps, near, W, H) -> np.ndarray:
        """Per x-slab: 0 culled (its 8 corners behind the camera or projecting outside the
        image: a box projects inside the hull of its corners when it is in front of the camera),
        1 in front of the camera, 2 partly nearer than ``near`` (int8, all slabs at once)."""
        X, Y, Z = self.shape
        starts = np.arange(0, X, self.slab)
        ends = np.minimum(X, starts + self.slab) - 1
        corners_yz = np.array([[M[:, 1] * ramps[1][a] + M[:, 2] * ramps[2][c] + b for a in (0, -1)] for c in (0, -1)])
        corners_yz = corners_yz.reshape(-1, 3)  # (4, 3) rows (u z, v z, z) at the 4 y-z corners
        cx = np.concatenate(
            [
                corners_yz[None] + (M[:, 0] * ramps[0][starts][:, None])[:, None],
                corners_yz[None] + (M[:, 0] * ramps[0][ends][:, None])[:, None],
            ],
            axis=1,
        )  # (slabs, 8, 3)
        zc = cx[..., 2]
        z_min = zc.min(axis=1)  # an affine function's minimum is at a corner
        modes = np.where(z_min <= near, 2, 1).astype(np.int8)
        modes[zc.max(axis=1) <= near] = 0
        front = z_min > near
        with np.errstate(divide="ignore", invalid="ignore"):
            uc, vc = cx[..., 0] / zc, cx[..., 1] / zc
        outside = (uc.max(axis=1) < 0) | (uc.min(axis=1) >= W) | (vc.max(axis=1) < 0) | (vc.min(axis=1) >= H)
        modes[front & outside] = 0
        return modes

    def snapshot(self) -> tuple[np.ndarray, np.ndarray]:
        """(tsdf float16 (X,Y,Z), weight uint8 (X,Y,Z), saturating at 255) on the host."""
        torch = self.torch
        self._writable()
        tsdf = self._tsdf_t.to(torch.float16).cpu().numpy()
        weight = self._weight_t.clamp(max=255).to(torch.uint8).cpu().numpy()
        return tsdf, weight

    def voxel_centres(self) -> np.ndarray:
        """(X,Y,Z,3) float64 world coordinates of the voxel centres."""
        ax = [self.origin[a] + (np.arange(n) + 0.5) * self.voxel_size_m for a, n in enumerate(self.shape)]
        return np.stack(np.meshgrid(*ax, indexing="ij"), axis=-1)

    # ----------------------------------------------------------------- the dataset's lookups
    def sample_with_weight(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Trilinear TSDF and the smallest corner weight at world points, in float64.

        points (M,3) world metres. Returns (M,) float32 tsdf (1 outside the volume) and (M,)
        float32 weight (0 outside the volume; the scene stage's observed flags)."""
        tsdf, weight = self.tsdf, self.weight
        if weight is None:
            raise ValueError("sample_with_weight needs a volume with fusion weights")
        pts = np.asarray(points, dtype=np.float64)
        shape = np.array(tsdf.shape)
        f = (pts - np.asarray(self.origin, dtype=np.float64)) / self.voxel_size_m - 0.5
        i0 = np.floor(f).astype(np.int64)
        inside = np.all((i0 >= 0) & (i0 + 1 < shape), axis=1)
        i0 = np.clip(i0, 0, shape - 2)
        t = np.clip(f - i0, 0.0, 1.0)
        val = np.zeros(len(pts))
        wmin = np.full(len(pts), np.inf)
        for corner in range(8):  # 8 corners of the cell, each one vectorised gather
            o = np.array([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1])
            idx = i0 + o
            c = np.prod(np.where(o == 1, t, 1.0 - t), axis=1)
            val += c * tsdf[idx[:, 0], idx[:, 1], idx[:, 2]].astype(np.float64)
            wmin = np.minimum(wmin, weight[idx[:, 0], idx[:, 1], idx[:, 2]].astype(np.float64))
        val[~inside] = 1.0
        wmin[~inside] = 0.0
        return val.astype(np.float32), wmin.astype(np.float32)

    def pairs_observed(self, p1, p2, tsdf_max: float) -> np.ndarray:
        """(M,) bool: both contacts (M,3) on the fused surface (|tsdf| <= tsdf_max, weight > 0
        at both)."""
        t1, w1 = self.sample_with_weight(p1)
        t2, w2 = self.sample_with_weight(p2)
        return (np.abs(t1) <= tsdf_max) & (np.abs(t2) <= tsdf_max) & (w1 > 0) & (w2 > 0)

    # ----------------------------------------------------------------- the detector's lookups
    @property
    def known(self) -> np.ndarray | None:
        """(X, Y, Z) bool observed voxels, or None when every voxel is (no weights given)."""
        return None if self.weight is None else self.weight > 0

    @property
    def upper(self) -> np.ndarray:
        """(3,) world corner opposite ``origin``."""
        return self.origin + np.asarray(self.shape) * self.voxel_size_m

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) world points -> (...) bool, inside the volume's box."""
        p = np.asarray(points)
        return np.all((p >= self.origin) & (p <= self.upper), axis=-1)

    def _torch(self):
        """Lookup grids as (1,1,Z,Y,X) float32 tensors for ``grid_sample`` (cached): the TSDF with
        unobserved voxels set to -1, and the observed indicator (None without weights)."""
        if self._grid is None:
            import torch

            eff = self.tsdf if self.weight is None else np.where(self.weight > 0, self.tsdf, np.float32(-1.0))
            self._grid = torch.from_numpy(np.ascontiguousarray(eff.transpose(2, 1, 0)))[None, None]
            self._known = (
                None
                if self.weight is None
                else torch.from_numpy(np.ascontiguousarray((self.weight > 0).transpose(2, 1, 0), dtype=np.float32))[None, None]
            )
            dims = np.asarray(self.shape, dtype=np.float64)
            # world -> grid_sample's [-1, 1] coordinates (align_corners: -1 and 1 are the end voxel centres)
            self._scale = torch.tensor(2.0 / ((dims - 1) * self.voxel_size_m), dtype=torch.float32)
            self._offset = torch.tensor(-2.0 * (self.origin / self.voxel_size_m + 0.5) / (dims - 1) - 1.0, dtype=torch.float32)
            self._lo = torch.tensor(self.origin, dtype=torch.float32)
            self._hi = torch.tensor(self.upper, dtype=torch.float32)
        return self._grid

    def _lookup(self, grid, points):
        import torch.nn.functional as F

        g = points * self._scale + self._offset
        return F.grid_sample(grid, g.view(1, 1, 1, -1, 3), mode="bilinear", padding_mode="border", align_corners=True).view(-1)

    def sample_torch(self, points, fill: float = 1.0):
        """Trilinear TSDF (unobserved = -1) at (N,3) float32 torch world points -> values (N,)
        and inside (N,) bool; ``fill`` outside the volume's box."""
        import torch

        v = self._lookup(self._torch(), points)
        inside = ((points >= self._lo) & (points <= self._hi)).all(dim=-1)
        return torch.where(inside, v, torch.full_like(v, fill)), inside

    def known_torch(self, points):
        """(N,3) float32 torch world points -> (N,) trilinear observed fraction (1 without weights)."""
        import torch

        self._torch()
        if self._known is None:
            return torch.ones(points.shape[0])
        return self._lookup(self._known, points)

    def _free_grid(self):
        """The lookup grid padded by one voxel layer that encodes the space outside the volume:
        +1 where the padded voxel's centre is above ``outside_free_above_z``, -1 below. With
        ``grid_sample``'s border clamp every point anywhere reads the right side of that rule (to
        within one voxel at the volume's faces), so a free test is one lookup and a sign, no
        inside/outside bookkeeping. Returns the (1,1,Z+2,Y+2,X+2) grid, the world -> normalised
        scale (3,) and offset (3,) as float32 tensors (cached)."""
        if getattr(self, "_fgrid", None) is None:
            import torch

            eff = self.tsdf if self.weight is None else np.where(self.weight > 0, self.tsdf, self._unseen_value())
            X, Y, Z = self.shape
            zc = self.origin[2] + (np.arange(Z + 2) - 0.5) * self.voxel_size_m
            out = np.where(zc > self.outside_free_above_z, np.float32(1.0), np.float32(-1.0))
            padded = np.broadcast_to(out[None, None, :], (X + 2, Y + 2, Z + 2)).copy()
            padded[1:-1, 1:-1, 1:-1] = eff
            dims = np.asarray(padded.shape, dtype=np.float64)
            origin = self.origin - self.voxel_size_m
            self._fgrid = (
                torch.from_numpy(np.ascontiguousarray(padded.transpose(2, 1, 0)))[None, None],
                torch.tensor(2.0 / ((dims - 1) * self.voxel_size_m), dtype=torch.float32),
                torch.tensor(-2.0 * (origin / self.voxel_size_m + 0.5) / (dims - 1) - 1.0, dtype=torch.float32),
            )
        return self._fgrid

    def _unseen_value(self):
        """What an unseen voxel reads in the free-space grid: -1 (occupied), or with
        ``unseen_free_beyond_m`` +1 where it is farther than that from every seen occupied voxel
        and its centre above the floor (an (X,Y,Z) array then)."""
        margin = self.unseen_free_beyond_m
        if margin is None or self.weight is None:
            return np.float32(-1.0)
        from scipy.ndimage import distance_transform_edt

        seen = self.weight > 0
        occupied = seen & (self.tsdf <= 0)
        if not occupied.any():
            far = np.ones(self.shape, dtype=bool)
        else:
            far = distance_transform_edt(~occupied) * self.voxel_size_m > margin
        zc = self.origin[2] + (np.arange(self.shape[2]) + 0.5) * self.voxel_size_m
        far &= (zc > self.floor_z)[None, None, :]
        return np.where(far, np.float32(1.0), np.float32(-1.0))

    def free_torch(self, points):
        """(N,3) float32 torch world points -> (N,) bool free (see :meth:`free`)."""
        import torch.nn.functional as F

        grid, scale, offset = self._free_grid()
        g = points * scale + offset
        v = F.grid_sample(grid, g.view(1, 1, 1, -1, 3), mode="bilinear", padding_mode="border", align_corners=True).view(-1)
        return v > 0.0

    def poses_free(self, R, t, local, shift=None, chunk_points: int = 1 << 21, clearance_m: float = 0.0):
        """Whether point sets are entirely free, for many poses at once (with ``clearance_m`` > 0:
        every point at least that far from the fused surface, TSDF > clearance / truncation).

        R (B,3,3), t (B,3) float32 torch: hand poses in the world; local (P,3) float32 torch
        points in the hand frame, shared by every pose; shift: optional ((B,) float32, (P,)
        float32) -> the points of pose b are ``local + shift[0][b] * shift[1][:, None] * e_y``
        (the fingers' opening), and with a third (B,) float32 ``+ shift[2][b] * e_z`` too (a
        linkage gripper's fingers moving along the approach as they open). Returns (B,) bool torch. One GEMM per batch: the normalisation
        to grid coordinates is folded into the poses."""
        import torch
        import torch.nn.functional as F

        if not 0.0 <= clearance_m < self.truncation_m:
            raise ValueError(f"eval.clearance_m must be in [0, the volume's truncation {self.truncation_m} m), got {clearance_m}")
        level = float(clearance_m) / self.truncation_m
        grid, scale, offset = self._free_grid()
        B, P = R.shape[0], local.shape[0]
        Rn = R * scale[None, :, None]  # rows scaled: world -> grid
        tn = t * scale + offset
        out = torch.empty(B, dtype=torch.bool)
        per = max(1, chunk_points // max(1, P))
        for s in range(0, B, per):  # batches of poses
            e = min(B, s + per)
            # (P,3) @ (3, 3b) -> (P, b, 3) grid coordinates
            g = (local @ Rn[s:e].permute(2, 0, 1).reshape(3, -1)).view(P, e - s, 3)
            g = g + tn[s:e][None]
            if shift is not None:
                g = g + (shift[1][:, None, None] * shift[0][s:e][None, :, None]) * Rn[s:e, :, 1][None]
                if len(shift) > 2:
                    g = g + shift[2][s:e][None, :, None] * Rn[s:e, :, 2][None]
            v = F.grid_sample(grid, g.view(1, 1, 1, -1, 3), mode="bilinear", padding_mode="border", align_corners=True).view(
                P, e - s
            )
            out[s:e] = v.amin(dim=0) > level
        return out

    def _np(self, fn, points):
        import torch

        p = np.asarray(points)
        pt = torch.from_numpy(np.ascontiguousarray(p.reshape(-1, 3), dtype=np.float32))
        with torch.no_grad():
            out = fn(pt)
        if isinstance(out, tuple):
            return tuple(o.numpy().reshape(p.shape[:-1]) for o in out)
        return out.numpy().reshape(p.shape[:-1])

    def sample(self, points: np.ndarray, fill: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """Trilinear TSDF at (..., 3) world points -> values (...) float32, inside (...) bool.

        Unobserved voxels read as -1. Points outside the volume's box get ``fill``; points
        between the box and the outermost voxel centres take the border value."""
        return self._np(lambda pt: self.sample_torch(pt, fill), points)

    def observed(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) world points -> (...) float32 observed fraction of the 8 surrounding voxels."""
        return self._np(self.known_torch, points)

    def gradient(self, points: np.ndarray) -> np.ndarray:
        """TSDF gradient (..., 3) per metre at world points (central differences, one voxel)."""
        p = np.asarray(points, dtype=np.float64)
        h = self.voxel_size_m
        offs = np.concatenate([np.eye(3), -np.eye(3)]) * h  # (6,3)
        v, _ = self.sample(p[..., None, :] + offs)  # (...,6)
        return (v[..., :3] - v[..., 3:]) / (2 * h)

    def normals(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Outward unit normals (..., 3) (towards free space) and a (...) bool where defined."""
        g = self.gradient(points)
        norm = np.linalg.norm(g, axis=-1)
        ok = norm > 1e-6
        return g / np.maximum(norm, 1e-12)[..., None], ok

    def free(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) world points -> (...) bool: in free space (TSDF > 0 inside the volume, above
        ``outside_free_above_z`` outside it, to within a voxel at the volume's faces)."""
        return self._np(self.free_torch, points)


def volume_from_sdf(
    sdf: Callable[[np.ndarray], np.ndarray], origin, shape, voxel_size_m: float, truncation_m: float, **kwargs
) -> TSDFVolume:
    """An exact TSDF from a signed distance function (metres, > 0 outside) sampled at the voxel
    centres: ``clip(sdf / truncation, -1, 1)``. For tests and benchmarks."""
    origin = np.asarray(origin, dtype=np.float64)
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    centres = origin + (idx + 0.5) * voxel_size_m
    tsdf = np.clip(sdf(centres) / truncation_m, -1.0, 1.0).astype(np.float32)
    return TSDFVolume.from_arrays(tsdf, origin, voxel_size_m, truncation_m, **kwargs)


def fuse_frames(volume: TSDFVolume, depths, K, T_world_camera, keep_after) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fuse frames in order, keeping the volume after each count in ``keep_after``.

    depths (F,H,W) metres, T_world_camera (F,4,4). Counts larger than F are dropped; when none
    is <= F the volume after all F frames is kept. Returns tsdf (V,X,Y,Z) float16, weight
    (V,X,Y,Z) uint8 and frames (V,) int16."""
    F = len(depths)
    keep = [int(k) for k in keep_after if int(k) <= F] or [F]
    volume.reset()
    tsdfs, weights = [], []
    for f in range(F):
        volume.integrate(depths[f], K, T_world_camera[f])
        if f + 1 in keep:
            t, w = volume.snapshot()
            tsdfs.append(t)
            weights.append(w)
    return np.stack(tsdfs), np.stack(weights), np.asarray(keep, dtype=np.int16)


def observed_cubes(weight: np.ndarray) -> np.ndarray:
    """(X,Y,Z) bool mask for marching cubes: the voxel and its 26 neighbours are observed.

    skimage's marching cubes tests one corner of each cube against the mask (not all eight);
    without an eroded mask the boundary between observed voxels and never-observed ones (tsdf
    1) shows up as a spurious surface about one truncation behind the real one. Requiring the
    whole 3x3x3 neighbourhood makes every cube whose tested corner passes fully observed,
    whichever corner is tested."""
    out = np.asarray(weight) > 0
    for axis in range(3):  # separable 3-wide AND along each axis = 3x3x3 erosion
        a = np.moveaxis(out, axis, 0)
        eroded = a.copy()
        eroded[:-1] &= a[1:]
        eroded[1:] &= a[:-1]
        eroded[0] = eroded[-1] = False
        out = np.moveaxis(eroded, 0, axis)
    return out


def surface_mesh(tsdf: np.ndarray, weight: np.ndarray, origin, voxel_size_m: float, step: int = 1):
    """Zero level set of a fused volume by marching cubes, on observed cubes only.

    tsdf, weight (X,Y,Z). Returns vertices (P,3) world metres, faces (F,3) int, vertex normals
    (P,3) pointing into free space; empty arrays when the volume has no observed surface."""
    from skimage.measure import marching_cubes

    tsdf = np.asarray(tsdf, dtype=np.float32)
    mask = observed_cubes(weight)
    if not mask.any() or tsdf[mask].min() > 0 or tsdf[mask].max() < 0:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), np.zeros((0, 3))
    try:
        verts, faces, normals, _ = marching_cubes(tsdf, 0.0, mask=mask, step_size=step)
    except (ValueError, RuntimeError):
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), np.zeros((0, 3))
    # skimage's normals follow the gradient's negative: flip so they point to tsdf > 0 (free space)
    return (
        np.asarray(origin, dtype=np.float64) + (verts + 0.5) * voxel_size_m,
        faces.astype(np.int64),
        -normals.astype(np.float64),
    )
