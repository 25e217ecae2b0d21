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
float passes over the volume per frame.
"""
from __future__ import annotations

import numpy as np


def resolve_device(name: str = "auto") -> str:
    import torch

    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("volume.device=cuda but torch sees no CUDA device; use volume.device=auto or cpu")
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return name


def volume_origin(volume_cfg) -> np.ndarray:
    """World origin (3,) of the volume: centred on the tray in x, y; floor_voxels below z = 0."""
    shape = np.array(volume_cfg.shape, dtype=np.float64)
    v = float(volume_cfg.voxel_size_m)
    return np.array([-0.5 * shape[0] * v, -0.5 * shape[1] * v, -float(volume_cfg.floor_voxels) * v])


class TSDFVolume:
    """A TSDF volume fused frame by frame.

    origin (3,) world metres, voxel_size_m, shape (X,Y,Z), truncation_m; device 'cpu' or 'cuda'.
    ``tsdf``/``weight`` are float32 torch tensors (X,Y,Z) on that device."""

    def __init__(self, origin, voxel_size_m: float, shape, truncation_m: float, device: str = "cpu",
                 slab_voxels: int = 8):
        import torch

        self.torch = torch
        self.origin = np.asarray(origin, dtype=np.float64)
        self.voxel_size_m = float(voxel_size_m)
        self.shape = tuple(int(s) for s in shape)
        self.truncation_m = float(truncation_m)
        self.device = torch.device(device)
        # GPU: one pass over the whole volume; CPU: cache-sized slabs.
        self.slab = self.shape[0] if self.device.type == "cuda" else max(1, int(slab_voxels))
        self.tsdf = torch.ones(self.shape, dtype=torch.float32, device=self.device)
        self.weight = torch.zeros(self.shape, dtype=torch.float32, device=self.device)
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

    @classmethod
    def from_config(cls, volume_cfg, device: str | None = None) -> "TSDFVolume":
        return cls(volume_origin(volume_cfg), volume_cfg.voxel_size_m, volume_cfg.shape, volume_cfg.truncation_m,
                   device=device or resolve_device(volume_cfg.device), slab_voxels=volume_cfg.slab_voxels)

    def reset(self) -> None:
        self.tsdf.fill_(1.0)
        self.weight.zero_()
        self.frames = 0

    def integrate(self, depth, K: np.ndarray, T_world_camera: np.ndarray, near_m: float = 1e-3) -> None:
        """Fuse one depth image (H,W) metres (0 = no return; numpy or torch), pinhole K (3,3)
        and OpenCV T_world_camera (4,4). Pixel (v,u) covers [u,u+1) x [v,v+1) in K's coordinates.

        Voxels nearer the camera than ``max(near_m, 1.01 truncation)`` are left alone."""
        torch = self.torch
        depth_t = torch.as_tensor(np.ascontiguousarray(depth, dtype=np.float32) if isinstance(depth, np.ndarray) else depth,
                                  dtype=torch.float32).to(self.device)
        H, W = depth_t.shape
        # A zero border: pixels outside the image read "no return", so no bounds masks are needed.
        padded = torch.zeros((H + 2, W + 2), dtype=torch.float32, device=self.device)
        padded[1:-1, 1:-1] = depth_t
        depth_flat = padded.reshape(-1)
        K = np.asarray(K, dtype=np.float64)
        T = np.asarray(T_world_camera, dtype=np.float64)
        R_cw = T[:3, :3].T                                   # world -> camera rotation
        M = K @ R_cw                                         # rows give (u z, v z, z)
        b = M @ (self.origin - T[:3, 3])                     # value at the origin
        X, Y, Z = self.shape
        ramps = [r.cpu().numpy() for r in self._ramp]
        dev = self.device
        # (Y,Z) part of each affine row, shared by every slab; the x part per slab
        yz = [torch.as_tensor((M[r, 1] * ramps[1])[:, None] + (M[r, 2] * ramps[2])[None, :] + b[r],
                              dtype=torch.float32, device=dev) for r in range(3)]
        xs = [torch.as_tensor(M[r, 0] * ramps[0], dtype=torch.float32, device=dev) for r in range(3)]
        trunc = self.truncation_m
        # a return d = 0 gives sdf = -z < -trunc, so "sdf >= -trunc" alone also rejects no-returns
        near = max(float(near_m), 1.01 * trunc)
        corners_yz = np.array([[M[:, 1] * ramps[1][a] + M[:, 2] * ramps[2][c] + b for a in (0, -1)] for c in (0, -1)])
        corners_yz = corners_yz.reshape(-1, 3)                # (4, 3) rows (u z, v z, z) at the 4 y-z corners
        for i0 in range(0, X, self.slab):
            i1 = min(X, i0 + self.slab)
            n = i1 - i0
            # slab culling from its 8 corners (a box projects inside the hull of its corners when
            # it is in front of the camera): skip slabs outside the image or behind the camera
            cx = np.concatenate([corners_yz + M[:, 0] * ramps[0][i0], corners_yz + M[:, 0] * ramps[0][i1 - 1]])
            zc = cx[:, 2]
            z_min = zc.min()                                  # an affine function's minimum is at a corner
            if zc.max() <= near:
                continue
            if zc.min() > near:
                uc, vc = cx[:, 0] / zc, cx[:, 1] / zc
                if uc.max() < 0 or uc.min() >= W or vc.max() < 0 or vc.min() >= H:
                    continue
            uz, vz, z = (torch.add(yz[r][None, :, :], xs[r][i0:i1, None, None], out=self._buf[r][:n]) for r in range(3))
            m = self._mask[:n]
            behind = z_min <= near
            if behind:                                        # rare: part of the slab too near the camera
                zmask = torch.ge(z, near, out=self._tmp_mask[:n])
                z.clamp_(min=near)
            u = uz.div_(z).add_(1.0).clamp_(0.0, W + 1.0)    # +1: the padded image's column
            v = vz.div_(z).add_(1.0).clamp_(0.0, H + 1.0)
            idx = v.floor_().mul_(float(W + 2)).add_(u.floor_()).to(torch.int32)   # exact below 2**24
            d = torch.index_select(depth_flat, 0, idx.reshape(-1)).reshape(n, Y, Z)
            sdf = d.sub_(z)
            torch.ge(sdf, -trunc, out=m)                      # float mask: 1 where the voxel is updated
            if behind:
                m.mul_(zmask)
            obs = sdf.div_(trunc).clamp_(max=1.0)
            w = self.weight[i0:i1]
            w.add_(m)
            wt = torch.clamp(w, min=1.0, out=self._buf[0][:n])
            self.tsdf[i0:i1].lerp_(obs, m.div_(wt))
        self.frames += 1

    def snapshot(self) -> tuple[np.ndarray, np.ndarray]:
        """(tsdf float16 (X,Y,Z), weight uint8 (X,Y,Z), saturating at 255) on the host."""
        torch = self.torch
        tsdf = self.tsdf.to(torch.float16).cpu().numpy()
        weight = self.weight.clamp(max=255).to(torch.uint8).cpu().numpy()
        return tsdf, weight

    def voxel_centres(self) -> np.ndarray:
        """(X,Y,Z,3) float64 world coordinates of the voxel centres."""
        ax = [self.origin[a] + (np.arange(n) + 0.5) * self.voxel_size_m for a, n in enumerate(self.shape)]
        return np.stack(np.meshgrid(*ax, indexing="ij"), axis=-1)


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
    return (np.asarray(origin, dtype=np.float64) + (verts + 0.5) * voxel_size_m, faces.astype(np.int64),
            -normals.astype(np.float64))
