"""Per-mesh antipodal analysis: contacts, matched contacts along -n, scores, approach collisions.

For one watertight mesh in its object frame (metres, origin at the centre of mass):

1. contacts p1 with outward normals n1, sampled on the surface (area-weighted, or vertices);
2. a ray from just inside the surface (p1 - eps n1) along -n1; its first hit is where it leaves
   the solid again, the matched contact p2 with normal n2 (a first hit that enters the solid
   instead means p1 was not on a solid wall thicker than eps: dropped);
   plus ``cone_contacts`` more contacts matched along a direction drawn uniformly inside a cone
   of half-angle ``cone_half_angle_deg`` around -n1 (the friction-cone sampler of large grasp
   datasets such as ACRONYM and Dex-Net: pairs spread over the whole range of antipodal scores);
   ``source`` (N,) tells them apart (:data:`SOURCE_NORMAL`, :data:`SOURCE_CONE`);
3. pairs whose width |p2 - p1| is outside [min_width_m, max opening] are dropped;
4. antipodal score s = |cos a1| * |cos a2| (:func:`datagen.geometry.antipodal_score`);
5. every kept pair x approach angle is checked for collision of the real Franka hand meshes with
   the object (:class:`datagen.collision.HandCollisionChecker`), fingers opened to
   min(width + 2 clearance, max opening).

Rays go through trimesh's ``mesh.ray`` (embree through embreex when installed).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from datagen import geometry as geo
from datagen.collision import HandCollisionChecker

RAY_OFFSET_M = 1e-5  # rays start this far inside the surface (well above float error)
SOURCE_NORMAL = 0  # p2 matched along -n1
SOURCE_CONE = 1  # p2 matched along a direction inside a cone around -n1


@dataclass
class PairSet:
    """Matched contact pairs of one mesh, object frame (all arrays have N rows)."""

    p1: np.ndarray  # (N,3) float64 contact, m
    p2: np.ndarray  # (N,3) float64 matched contact along -n1, m
    n1: np.ndarray  # (N,3) float64 outward unit normal at p1
    n2: np.ndarray  # (N,3) float64 outward unit normal at p2
    width_m: np.ndarray  # (N,) float64 |p2 - p1|
    antipodal: np.ndarray  # (N,) float64 |cos a1| * |cos a2|
    sampled: int = 0  # contacts sampled before matching
    no_hit: int = 0  # rays that hit nothing or entered the solid first
    out_of_range: int = 0  # widths outside [min_width_m, max_width_m]

    def __len__(self) -> int:
        return len(self.p1)


def sample_contacts(mesh, count: int, rng: np.random.Generator, method: str = "area"):
    """Surface contacts and outward unit normals, object frame.

    ``area``: ``count`` points uniform over the surface (face chosen by area, uniform
    barycentric), with the face normal. ``vertices``: ``count`` distinct vertices drawn without
    replacement (all when there are fewer), with the area-weighted vertex normal.
    Returns (points (n,3) float64, normals (n,3) float64)."""
    if count < 1:
        raise ValueError(f"analyze.contacts must be >= 1, got {count}")
    if method == "area":
        tri = np.asarray(mesh.triangles, dtype=np.float64)
        areas = np.asarray(mesh.area_faces, dtype=np.float64)
        if len(tri) == 0 or not np.isfinite(areas).all() or areas.sum() <= 0:
            raise ValueError("mesh has no surface area to sample contacts from")
        cdf = np.cumsum(areas)
        face = np.minimum(np.searchsorted(cdf, rng.random(count) * cdf[-1], side="right"), len(tri) - 1)
        u, v = rng.random(count), rng.random(count)
        su = np.sqrt(u)
        b = np.stack([1.0 - su, su * (1.0 - v), su * v], -1)  # uniform barycentric
        points = np.einsum("nk,nkj->nj", b, tri[face])
        normals = np.asarray(mesh.face_normals, dtype=np.float64)[face]
    elif method == "vertices":
        nv = len(mesh.vertices)
        if nv == 0:
            raise ValueError("mesh has no vertices to sample contacts from")
        idx = np.sort(rng.choice(nv, size=min(count, nv), replace=False))
        points = np.asarray(mesh.vertices, dtype=np.float64)[idx]
        normals = np.asarray(mesh.vertex_normals, dtype=np.float64)[idx]
    else:
        raise ValueError(f"analyze.sampling must be 'area' or 'vertices', got {method!r}")
    return points, geo.normalize(normals)


def cone_directions(normals, half_angle_deg: float, rng: np.random.Generator) -> np.ndarray:
    """Unit directions (n,3) uniform (in solid angle) inside the cone of half-angle
    ``half_angle_deg`` around ``-normals`` (n,3)."""
    axis = -geo.normalize(np.asarray(normals, dtype=np.float64).reshape(-1, 3))
    n = len(axis)
    cos_max = np.cos(np.deg2rad(half_angle_deg))
    c = 1.0 - rng.random(n) * (1.0 - cos_max)  # cos of the angle to the axis
    phi = 2.0 * np.pi * rng.random(n)
    # an orthonormal basis (u, v) of the plane normal to each axis
    helper = np.where(np.abs(axis[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    u = geo.normalize(np.cross(axis, helper))
    v = np.cross(axis, u)
    s = np.sqrt(np.maximum(1.0 - c * c, 0.0))
    return geo.normalize(c[:, None] * axis + s[:, None] * (np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v))


def match_contacts(
    mesh, points, normals, max_width_m: float, min_width_m: float = 0.0, offset_m: float = RAY_OFFSET_M, directions=None
) -> PairSet:
    """Cast rays from ``points - offset * normals`` along ``-normals`` (or ``directions`` (n,3),
    unit, pointing into the solid); keep exits in range.

    points, normals (n,3), object frame. The first hit of each ray must leave the solid
    (its face normal points along the ray); otherwise, or with no hit, the contact is dropped.
    Returns the kept pairs in the order of ``points``."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    normals = geo.normalize(np.asarray(normals, dtype=np.float64).reshape(-1, 3))
    n = len(points)
    empty = np.zeros((0, 3))
    if n == 0:
        return PairSet(empty, empty, empty, empty, np.zeros(0), np.zeros(0))
    dirs = -normals if directions is None else geo.normalize(np.asarray(directions, np.float64).reshape(-1, 3))
    locs, ray, tri = mesh.ray.intersects_location(points - offset_m * normals, dirs, multiple_hits=False)
    ray = np.asarray(ray, dtype=np.int64)
    hit_pos = np.full((n, 3), np.nan)
    hit_tri = np.full(n, -1, np.int64)
    hit_pos[ray] = locs
    hit_tri[ray] = tri
    has = hit_tri >= 0
    n2 = np.zeros((n, 3))
    n2[has] = np.asarray(mesh.face_normals, dtype=np.float64)[hit_tri[has]]
    leaves = has & (np.sum(n2 * dirs, -1) > 0)
    width = np.linalg.norm(hit_pos - points, axis=-1)
    in_range = leaves & (width <= max_width_m) & (width >= min_width_m)
    keep = np.flatnonzero(in_range)
    p1, p2, nn1, nn2 = points[keep], hit_pos[keep], normals[keep], n2[keep]
    return PairSet(
        p1,
        p2,
        nn1,
        nn2,
        width[keep],
        geo.antipodal_score(p1, p2, nn1, nn2),
        sampled=n,
        no_hit=int((~leaves).sum()),
        out_of_range=int((leaves & ~in_range).sum()),
    )


def finger_opening(width_m, clearance_m: float, max_opening_m: float) -> np.ndarray:
    """Opening the fingers are set to for a pair: width + 2 clearance, capped at the maximum."""
    return np.minimum(np.asarray(width_m, dtype=np.float64) + 2.0 * clearance_m, max_opening_m)


def _concat(a: PairSet, b: PairSet) -> PairSet:
    return PairSet(
        *(np.concatenate([getattr(a, k), getattr(b, k)]) for k in ("p1", "p2", "n1", "n2", "width_m", "antipodal")),
        sampled=a.sampled + b.sampled,
        no_hit=a.no_hit + b.no_hit,
        out_of_range=a.out_of_range + b.out_of_range,
    )


def analyze_mesh(
    mesh,
    gripper,
    rng: np.random.Generator,
    *,
    contacts: int = 2000,
    sampling: str = "area",
    min_width_m: float = 0.002,
    antipodal_threshold: float = 0.93,
    approach_angles: int = 64,
    clearance_m: float = 0.005,
    checker=None,
    environment=None,
    cone_contacts: int = 0,
    cone_half_angle_deg: float = 45.0,
) -> dict:
    """The whole analysis of one mesh.

    ``checker``: a :class:`datagen.collision.HandCollisionChecker` for ``gripper`` (built here
    when None); ``environment``: what it checks against (default: ``mesh`` itself; a list of
    convex hulls works too). ``cone_contacts`` further contacts are matched by the friction-cone
    sampler (:func:`cone_directions`); their rows follow the normal-ray pairs and have
    ``source`` = :data:`SOURCE_CONE`. Returns a dict of the arrays in the analysis file (object
    frame, float64 here) plus ``counts`` and ``seconds`` (per step)."""

    t0 = time.perf_counter()
    pts, nrm = sample_contacts(mesh, contacts, rng, sampling)
    pairs = match_contacts(mesh, pts, nrm, gripper.max_opening_m, min_width_m)
    source = np.full(len(pairs), SOURCE_NORMAL, np.uint8)
    if cone_contacts > 0:
        cpts, cnrm = sample_contacts(mesh, cone_contacts, rng, sampling)
        cone = match_contacts(
            mesh, cpts, cnrm, gripper.max_opening_m, min_width_m, directions=cone_directions(cnrm, cone_half_angle_deg, rng)
        )
        pairs = _concat(pairs, cone)
        source = np.concatenate([source, np.full(len(cone), SOURCE_CONE, np.uint8)])
    t1 = time.perf_counter()
    angles = geo.approach_angles(approach_angles)
    if checker is None:
        checker = HandCollisionChecker(gripper)
    calls0 = checker.stats.fcl_calls
    checker.set_environment([mesh] if environment is None else [environment])
    t2 = time.perf_counter()
    # every kept pair is checked: they are exactly the pairs the fingers can straddle, and
    # labelling / scene negatives need the approach mask whatever the analytic score
    T0 = geo.grasp_frames(pairs.p1, pairs.p2, np.zeros(1))[:, 0]
    collides = checker.grasp_collisions(T0, angles, finger_opening(pairs.width_m, clearance_m, gripper.max_opening_m))
    t3 = time.perf_counter()
    analytic_ok = (pairs.antipodal >= antipodal_threshold) & (pairs.width_m <= gripper.max_opening_m)
    free = ~collides
    return {
        "p1": pairs.p1,
        "p2": pairs.p2,
        "n1": pairs.n1,
        "n2": pairs.n2,
        "width_m": pairs.width_m,
        "antipodal": pairs.antipodal,
        "analytic_ok": analytic_ok,
        "approach_angles": angles,
        "collision_free": free,
        "source": source,
        "counts": {
            "contacts": pairs.sampled,
            "cone_pairs": int((source == SOURCE_CONE).sum()),
            "no_hit": pairs.no_hit,
            "out_of_range": pairs.out_of_range,
            "pairs": len(pairs),
            "analytic_ok": int(analytic_ok.sum()),
            "poses": int(free.size),
            "collision_free": int(free.sum()),
            "analytic_ok_free": int((free & analytic_ok[:, None]).any(1).sum()),
            "fcl_calls": checker.stats.fcl_calls - calls0,
        },
        "seconds": {"pairs": t1 - t0, "environment": t2 - t1, "collision": t3 - t2},
    }
