"""Fixtures for the label stage: box objects and analytic grasp candidates, no other stage needed.

A box's object folder (object.json, visual.obj, one convex hull) as stage=meshes writes it, and
an analysis file as stage=analyze writes it, with candidates computed analytically: contact
pairs across opposite faces on a grid (antipodal 1), and an approach angle counted
collision-free when the box does not reach the palm (its support along -z of the grasp frame
stays below the palm's distance from the fingertip centre).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from datagen import geometry as geo
from datagen.catalog import ObjectRecord, write_catalog
from datagen.gripper import Gripper

# The palm's lowest point is 0.066 m along z from the flange, 0.0374 m behind the fingertip
# centre; keep 3 mm of margin.
PALM_CLEARANCE_M = 0.1034 - 0.066 - 0.003


def box_record(folder: str | Path, extents, mass_kg: float, object_id: str = "box") -> ObjectRecord:
    """Write a box object folder (centred at its COM) and return its record."""
    import trimesh

    folder = Path(folder)
    (folder / "hulls").mkdir(parents=True, exist_ok=True)
    ext = np.asarray(extents, dtype=np.float64)
    mesh = trimesh.creation.box(extents=ext)
    mesh.export(folder / "hulls" / "hull_000.obj")
    mesh.export(folder / "visual.obj")
    sx, sy, sz = ext
    inertia = mass_kg / 12.0 * np.diag([sy * sy + sz * sz, sx * sx + sz * sz, sx * sx + sy * sy])
    rec = ObjectRecord(
        id=object_id,
        source=f"box({list(ext)})",
        kind="box",
        scale=1.0,
        mass_kg=float(mass_kg),
        inertia=inertia.tolist(),
        extents_m=ext.tolist(),
        volume_m3=float(np.prod(ext)),
        density_kg_m3=float(mass_kg / np.prod(ext)),
        num_vertices=8,
        num_faces=12,
        num_hulls=1,
        hull_files=["hulls/hull_000.obj"],
        content_hash="",
        convex=True,
        dir=str(folder.resolve()),
    )
    rec.write(folder)
    return rec


def sphere_record(folder: str | Path, radius: float, mass_kg: float, object_id: str = "sphere") -> ObjectRecord:
    """Write a sphere object folder (an icosphere, its own convex hull) and return its record."""
    import trimesh

    folder = Path(folder)
    (folder / "hulls").mkdir(parents=True, exist_ok=True)
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    mesh.export(folder / "hulls" / "hull_000.obj")
    mesh.export(folder / "visual.obj")
    volume = float(mesh.volume)
    inertia = 0.4 * mass_kg * radius * radius * np.eye(3)
    rec = ObjectRecord(
        id=object_id,
        source=f"sphere({radius})",
        kind="sphere",
        scale=1.0,
        mass_kg=float(mass_kg),
        inertia=inertia.tolist(),
        extents_m=[2 * radius] * 3,
        volume_m3=volume,
        density_kg_m3=float(mass_kg / volume),
        num_vertices=len(mesh.vertices),
        num_faces=len(mesh.faces),
        num_hulls=1,
        hull_files=["hulls/hull_000.obj"],
        content_hash="",
        convex=True,
        dir=str(folder.resolve()),
    )
    rec.write(folder)
    return rec


def face_pairs(extents, grid: int = 3, margin: float = 0.2) -> tuple[np.ndarray, ...]:
    """Contact pairs across the three pairs of opposite faces on a grid x grid pattern.

    Returns p1, p2, n1, n2 (N,3) float32 in the object frame, N = 3 * grid^2."""
    ext = np.asarray(extents, dtype=np.float64)
    h = 0.5 * ext
    u = np.linspace(-(1 - margin), 1 - margin, grid) if grid > 1 else np.zeros(1)
    out = [[], [], [], []]
    for axis in range(3):
        a, b = [i for i in range(3) if i != axis]
        ua, ub = np.meshgrid(u * h[a], u * h[b], indexing="ij")
        p = np.zeros((ua.size, 3))
        p[:, a], p[:, b] = ua.ravel(), ub.ravel()
        p1, p2 = p.copy(), p.copy()
        p1[:, axis], p2[:, axis] = -h[axis], h[axis]
        n = np.zeros_like(p)
        n[:, axis] = 1.0
        out[0].append(p1), out[1].append(p2), out[2].append(-n), out[3].append(n)
    return tuple(np.vstack(x).astype(np.float32) for x in out)


def box_candidates(extents, angles: int = 8, grid: int = 3, gripper: Gripper = Gripper()) -> dict:
    """Analysis arrays (as stage=analyze writes them) for a box."""
    ext = np.asarray(extents, dtype=np.float64)
    p1, p2, n1, n2 = face_pairs(ext, grid)
    width = np.linalg.norm(p2 - p1, axis=1).astype(np.float32)
    antipodal = geo.antipodal_score(p1, p2, n1, n2).astype(np.float32)
    approach = geo.approach_angles(angles).astype(np.float32)
    T = geo.grasp_frames(p1, p2, approach)  # (N,A,4,4)
    corners = 0.5 * ext * np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    rel = corners[None, None, :, :] - T[:, :, None, :3, 3]
    support_back = np.einsum("nakj,naj->nak", rel, -T[:, :, :3, 2]).max(-1)
    collision_free = support_back < PALM_CLEARANCE_M
    ok = (antipodal >= 0.93) & (width <= gripper.max_opening_m)
    return {
        "p1": p1,
        "p2": p2,
        "n1": n1,
        "n2": n2,
        "width_m": width,
        "antipodal": antipodal,
        "analytic_ok": ok,
        "approach_angles": approach,
        "collision_free": collision_free & ok[:, None],
        "source": np.zeros(len(p1), np.uint8),
    }


def write_analysis(path: str | Path, arrays: dict, object_id: str, config_hash: str = "fixture") -> Path:
    from datagen.formats import analysis

    return analysis.write(path, arrays, {"config_hash": config_hash, "object_id": object_id, "gripper": "franka"})


def box_set(
    out: str | Path, set_name: str, boxes: list[tuple[str, list, float]], angles: int = 8, grid: int = 3
) -> list[ObjectRecord]:
    """A fixture object set with analysis files: boxes = [(id, extents, mass_kg), ...]."""
    out = Path(out)
    mdir = out / "meshes" / set_name
    recs = [box_record(mdir / oid, ext, mass, oid) for oid, ext, mass in boxes]
    write_catalog(mdir, set_name, recs)
    for r in recs:
        write_analysis(out / "analysis" / set_name / f"{r.id}.h5", box_candidates(r.extents_m, angles, grid), r.id)
    return recs
