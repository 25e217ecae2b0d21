"""Procedural object set: unions of 2-5 overlapping convex primitives (non-convex, held out).

Each new part is centred at a point inside an earlier part, so the union is always one
connected solid without rejection sampling. The parts are the exact convex decomposition used
as collision hulls; the visual mesh is their boolean union (manifold3d).
"""

from __future__ import annotations

import numpy as np

from datagen.geometry import make_transform, random_rotations
from meshes import primitives as P

PART_KINDS = ("box", "cylinder", "sphere", "capsule", "ellipsoid")
MAX_SIZE_M = 0.15  # the whole object is scaled down to fit this largest extent
MIN_PART_M = 0.015


def _part(kind: str, rng: np.random.Generator, target_edge_m: float):
    """A convex part centred at the origin and the half extent of a box inscribed in it (3,)."""
    if kind == "box":
        ext = rng.uniform(MIN_PART_M, 0.06, size=3)
        return P.box(ext), 0.5 * ext, {"extents": ext.tolist()}
    if kind == "cylinder":
        r, h = rng.uniform(0.008, 0.025), rng.uniform(0.02, 0.08)
        return (
            P.cylinder(r, h, P.cylinder_sections(r, target_edge_m)),
            np.array([0.7 * r, 0.7 * r, 0.5 * h]),
            {"radius": r, "height": h},
        )
    if kind == "sphere":
        r = rng.uniform(0.01, 0.03)
        return P.sphere(r, P.sphere_subdivisions(r, target_edge_m)), np.full(3, 0.57 * r), {"radius": r}
    if kind == "capsule":
        r, h = rng.uniform(0.008, 0.02), rng.uniform(0.015, 0.06)
        return P.capsule(r, h), np.array([0.7 * r, 0.7 * r, 0.5 * h + 0.5 * r]), {"radius": r, "height": h}
    if kind == "ellipsoid":
        radii = rng.uniform(0.008, 0.03, size=3)
        return P.ellipsoid(radii, P.sphere_subdivisions(radii.max(), target_edge_m)), 0.57 * radii, {"radii": radii.tolist()}
    raise ValueError(kind)


def generate(index: int, rng: np.random.Generator, target_edge_m: float = 0.004) -> P.Shape:
    """The procedural object of ``index``: 2-5 parts, kinds, sizes and poses from ``rng``."""
    n = int(rng.integers(2, 6))
    parts, specs, inner, poses = [], [], [], []
    for k in range(n):  # a loop over <= 5 parts
        kind = PART_KINDS[int(rng.integers(len(PART_KINDS)))]
        mesh, half, spec = _part(kind, rng, target_edge_m)
        R = random_rotations(rng, 1)[0]
        if k == 0:
            t = np.zeros(3)
        else:
            j = int(rng.integers(k))  # attach to an earlier part, centre inside it
            Rj, tj = poses[j]
            t = tj + Rj @ (rng.uniform(-0.8, 0.8, size=3) * inner[j])
        mesh.apply_transform(make_transform(R, t))
        parts.append(mesh)
        inner.append(half)
        poses.append((R, t))
        specs.append({"kind": kind, **spec})
    lo = np.min([p.bounds[0] for p in parts], axis=0)
    hi = np.max([p.bounds[1] for p in parts], axis=0)
    size = float(np.max(hi - lo))
    factor = min(1.0, MAX_SIZE_M / size)
    if factor < 1.0:
        for p in parts:
            p.apply_scale(factor)
    return P.Shape("procedural", parts, {"parts": [s["kind"] for s in specs], "scale": factor, "num_parts": n}, convex=False)
