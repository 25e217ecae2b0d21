"""Compiled CPU loops of the scene stage's per-voxel work (numba).

The TSDF fusion of a frame (:meth:`datagen.tsdf.TSDFVolume.integrate`) touches each of a 4 mm
volume's ~660,000 voxels, twenty frames a scene. Written as torch array passes it reads and
writes a dozen temporaries per voxel; here each voxel row is visited once, in one thread (the
workers' one-core contract), in branch-free loops the compiler vectorises, with the very float32
operations of the array code in the same order: the fused volume is the array code's bit for
bit (``tests/test_tsdf.py`` compares them), about 2.5 times faster on one core
(``benchmarks/scenes.py``'s fuse line). torch's vector ``lerp`` is one fused multiply-add,
reproduced here as an exact float64 product and sum rounded to float32 (equal to the fused
operation except where the float64 sum rounds to a float32 tie, not met in the tests' 13 million
updates), so the kernel's volumes do not depend on the CPU's instruction set. The torch code
stays the reference and the GPU's path; ``DATAGEN_KERNELS=0`` selects it on the CPU too.

The sensor noise of a depth frame was tried the same way and was no faster than its numpy passes
(four table lookups per pixel dominate either way); it stays in numpy.

Compiled on first use and cached beside this file (``__pycache__``); a process pays the
compilation (about a second) once per machine and only a cache load (tens of milliseconds) after.
"""

from __future__ import annotations

import os
from functools import lru_cache

import numpy as np


def enabled() -> bool:
    """Whether the compiled loops are used (numba importable and ``DATAGEN_KERNELS`` not 0)."""
    if os.environ.get("DATAGEN_KERNELS", "1").strip() in ("0", "false", "off", "no"):
        return False
    return _numba() is not None


@lru_cache(maxsize=1)
def _numba():
    try:
        import numba
    except ImportError:  # the array passes serve
        return None
    return numba


@lru_cache(maxsize=1)
def _compiled() -> dict:
    numba = _numba()
    njit = numba.njit(
        cache=True,
        nogil=True,
        boundscheck=False,
        fastmath=False,
        error_model="numpy",
    )

    @njit
    def fuse(tsdf, weight, depth_pad, yz0, yz1, yz2, xs0, xs1, xs2, modes, slab, near, trunc, wmax, hmax, wpad):
        # modes per x-slab: 0 culled, 1 in front of the camera, 2 partly nearer than ``near``.
        # Each (i, j) row of Z voxels in three branch-free passes (the compiler vectorises them):
        # the pixel index, the gathered depth, the update (a voxel not updated gets weight + 0
        # and a lerp by 0, which leave it as it was, as in the array code).
        X, Y, Z = tsdf.shape
        one = np.float32(1.0)
        zero = np.float32(0.0)
        half = np.float32(0.5)
        neg_trunc = -trunc
        zs = np.empty(Z, dtype=np.float32)
        ok = np.empty(Z, dtype=np.float32)
        idx = np.empty(Z, dtype=np.int32)
        ds = np.empty(Z, dtype=np.float32)
        for s in range(modes.shape[0]):
            mode = modes[s]
            if mode == 0:
                continue
            for i in range(s * slab, min(X, (s + 1) * slab)):
                a0 = xs0[i]
                a1 = xs1[i]
                a2 = xs2[i]
                for j in range(Y):
                    r0 = yz0[j]
                    r1 = yz1[j]
                    r2 = yz2[j]
                    if mode == 2:
                        for k in range(Z):
                            z = r2[k] + a2
                            ok[k] = one if z >= near else zero
                            zs[k] = max(z, near)
                    else:
                        for k in range(Z):
                            zs[k] = r2[k] + a2
                            ok[k] = one
                    for k in range(Z):
                        z = zs[k]
                        u = min(max((r0[k] + a0) / z + one, zero), wmax)
                        v = min(max((r1[k] + a1) / z + one, zero), hmax)
                        # u, v >= 0: their floors are their integer parts; the array code's float32
                        # floor(v) (W + 2) + floor(u) is exact below 2**24, so the same index
                        idx[k] = np.int32(v) * wpad + np.int32(u)
                    for k in range(Z):
                        ds[k] = depth_pad[idx[k]]
                    tr = tsdf[i, j]
                    wr = weight[i, j]
                    for k in range(Z):
                        sdf = ds[k] - zs[k]
                        m = ok[k] if sdf >= neg_trunc else zero
                        obs = min(sdf / trunc, one)
                        w = wr[k] + m
                        wr[k] = w
                        r = m / max(w, one)
                        t0 = tr[k]
                        diff = obs - t0
                        # torch's vector lerp: t0 + r (obs - t0) as one fused multiply-add
                        lo = np.float32(np.float64(t0) + np.float64(r) * np.float64(diff))
                        hi = obs - diff * (one - r)
                        tr[k] = lo if r < half else hi

    return {"fuse": fuse}


def fuse(tsdf, weight, depth_pad, yz, xs, modes, slab, near, trunc, W, H) -> None:
    """One frame of :meth:`datagen.tsdf.TSDFVolume.integrate` in one pass over the slabs
    ``modes`` leaves (numpy views of the volume's float32 tensors, updated in place)."""
    _compiled()["fuse"](
        tsdf,
        weight,
        depth_pad,
        yz[0],
        yz[1],
        yz[2],
        xs[0],
        xs[1],
        xs[2],
        modes,
        int(slab),
        np.float32(near),
        np.float32(trunc),
        np.float32(W + 1.0),
        np.float32(H + 1.0),
        np.int32(W + 2),
    )
