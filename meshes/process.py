"""Mesh processing for object sets: repair, checks, scaling, centring, mass, remeshing, hulls.

Imported meshes are first made watertight solids by :mod:`meshes.watertight`; the repair and
the manifold3d conversions both use are :mod:`meshes.repair`. A mesh becomes an object in a fixed chain (see :func:`build_object`): check
(finite, watertight, positive volume) -> scale -> size check -> centre at the centre of mass ->
mass and inertia from the density -> collision hulls -> visual remesh -> files. Every check
raises :class:`MeshError` with what is wrong; the stage turns it into a skipped unit.

Arrays: vertices (V,3) float64 metres, faces (F,3) int64, object frame = centre of mass.
"""

from __future__ import annotations

import hashlib
import json
import os
import uuid
from pathlib import Path

import numpy as np
import trimesh

from datagen.catalog import ObjectRecord
from meshes.config import ObjectsConfig
from meshes.repair import MeshError, check_solid, from_arrays, simplify

MIN_HULL_VOLUME_M3 = 1e-9  # hull slivers below 1 mm^3 carry no contact and upset inertia


def check_size(mesh: trimesh.Trimesh, min_size_m: float, max_size_m: float) -> None:
    size = float(np.max(mesh.extents))
    if size < min_size_m:
        raise MeshError(
            f"too small: largest extent {size:.4g} m < objects.min_size_m={min_size_m} "
            f"(wrong units? try objects.scale or objects.target_size_m)"
        )
    if size > max_size_m:
        raise MeshError(
            f"too large: largest extent {size:.4g} m > objects.max_size_m={max_size_m} "
            f"(wrong units? try objects.scale or objects.target_size_m)"
        )


def normalise_scale(mesh: trimesh.Trimesh, scale: float = 1.0, target_size_m: float | None = None) -> float:
    """Scale in place: by ``scale``, or so the largest extent is ``target_size_m``. Returns the factor."""
    factor = float(scale)
    if target_size_m is not None:
        size = float(np.max(mesh.extents))
        if size <= 0:
            raise MeshError("zero extent: cannot scale to objects.target_size_m")
        factor = float(target_size_m) / size
    if factor != 1.0:
        mesh.apply_scale(factor)
    return factor


# --------------------------------------------------------------------------- physical properties
def centre_of_mass(mesh: trimesh.Trimesh) -> np.ndarray:
    """(3,) centre of mass of a watertight mesh of uniform density."""
    return np.asarray(mesh.center_mass, dtype=np.float64)


def mass_properties(mesh: trimesh.Trimesh, density_kg_m3: float) -> dict:
    """Mass (kg), volume (m^3), inertia (3,3) kg m^2 about the centre of mass, mesh frame axes.

    ``mesh`` should already be centred at its centre of mass (then ``com`` is ~0)."""
    props = trimesh.triangles.mass_properties(mesh.triangles, density=float(density_kg_m3), skip_inertia=False)
    return {
        "mass_kg": float(props["mass"]),
        "volume_m3": float(props["volume"]),
        "com": np.asarray(props["center_mass"], dtype=np.float64),
        "inertia": np.asarray(props["inertia"], dtype=np.float64),
    }


def is_convex(mesh: trimesh.Trimesh, rtol: float = 1e-3) -> bool:
    """Whether the solid equals its convex hull (volume within ``rtol``)."""
    hull = mesh.convex_hull
    return bool(hull.volume <= mesh.volume * (1 + rtol))


# --------------------------------------------------------------------------- remeshing
def remesh(mesh: trimesh.Trimesh, target_edge_m: float) -> trimesh.Trimesh:
    """A visual mesh with edges of about ``target_edge_m`` for contact sampling, still watertight.

    Long edges are bisected (trimesh.remesh.subdivide_to_size: shared midpoints, no cracks);
    a mesh much denser than the target is first simplified with manifold3d within a tolerance
    of a twentieth of the target edge. The geometry of flat faces is unchanged."""
    m = decimate(mesh, target_edge_m)
    # max_edge 1.5x the target: bisection halves edges, so the mean lands near the target.
    v, f = trimesh.remesh.subdivide_to_size(m.vertices, m.faces, max_edge=1.5 * target_edge_m, max_iter=12)
    out = from_arrays(v, f)
    if not out.is_watertight:
        # merge by position only when needed: a converted surface may touch itself (two
        # vertices at one point), and merging those would pinch it open
        out.merge_vertices()
    if not out.is_watertight:
        raise MeshError("remeshing broke watertightness")
    return out


def decimate(mesh: trimesh.Trimesh, target_edge_m: float) -> trimesh.Trimesh:
    """``mesh`` simplified within ``target_edge_m / 20`` when its median edge is under a third
    of the target (a dense scan), else ``mesh`` itself."""
    edges = mesh.edges_unique_length
    if len(edges) and np.median(edges) < 0.35 * target_edge_m:
        return simplify(mesh, tolerance=0.05 * target_edge_m)
    return mesh


# --------------------------------------------------------------------------- hulls
def convex_hull(points: np.ndarray) -> trimesh.Trimesh | None:
    """Convex hull of (N,3) points as a valid MuJoCo mesh (>= 4 non-coplanar vertices), or None."""
    points = np.asarray(points, dtype=np.float64)
    if len(points) < 4:
        return None
    try:
        hull = trimesh.convex.convex_hull(points)
    except Exception:  # noqa: BLE001 - qhull fails on flat/degenerate point sets
        return None
    if len(hull.vertices) < 4 or not hull.is_volume or hull.volume < MIN_HULL_VOLUME_M3:
        return None
    return hull


COACD_SEED = 0  # CoACD's own random seed: fixed, so a decomposition is repeatable


def _coacd_settings(ocfg: ObjectsConfig) -> dict:
    """The CoACD settings of the ``objects`` section as CoACD names them (also the cache key)."""
    return {
        "threshold": float(ocfg.coacd_threshold),
        "max_hulls": int(ocfg.coacd_max_hulls),
        "mcts_iterations": int(ocfg.coacd_mcts_iterations),
        "preprocess_resolution": int(ocfg.coacd_preprocess_resolution),
        "resolution": int(ocfg.coacd_resolution),
        "seed": COACD_SEED,
    }


def content_hash(mesh: trimesh.Trimesh, extra: dict | None = None) -> str:
    """sha256 over the vertices (float64), faces (int64) and ``extra`` settings (hex, 64 chars)."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    if extra:
        h.update(json.dumps(extra, sort_keys=True).encode())
    return h.hexdigest()


def coacd_hulls(mesh: trimesh.Trimesh, ocfg: ObjectsConfig, cache_dir: str | Path | None = None) -> tuple[list, bool]:
    """Convex decomposition with CoACD (settings: the ``objects`` section's ``coacd_*`` fields,
    read directly), cached by a content hash of (mesh, settings).

    Returns ([trimesh.Trimesh hulls], cache_hit). Hulls are valid MuJoCo meshes, at most
    ``ocfg.coacd_max_hulls`` of them."""
    settings = _coacd_settings(ocfg)
    key = content_hash(mesh, {"coacd": settings, "v": 1})
    path = Path(cache_dir) / key[:2] / f"{key}.npz" if cache_dir else None
    if path is not None and path.is_file():
        try:
            with np.load(path) as z:
                counts, verts = z["counts"], z["vertices"]
            pieces = np.split(verts, np.cumsum(counts)[:-1])
            hulls = [h for h in (convex_hull(p) for p in pieces) if h is not None]
            if hulls:
                return hulls, True
        except Exception:  # noqa: BLE001 - a corrupt cache entry is recomputed
            pass
    coacd = _import_coacd()
    parts = coacd.run_coacd(
        coacd.Mesh(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int32)),
        threshold=settings["threshold"],
        max_convex_hull=settings["max_hulls"],
        preprocess_resolution=settings["preprocess_resolution"],
        resolution=settings["resolution"],
        mcts_iterations=settings["mcts_iterations"],
        seed=settings["seed"],
    )
    hulls = [h for h in (convex_hull(np.asarray(v)) for v, _ in parts) if h is not None]
    hulls = cap_hulls(hulls, settings["max_hulls"])
    if not hulls:
        whole = convex_hull(mesh.vertices)
        if whole is None:
            raise MeshError("no valid convex hull (flat mesh?)")
        hulls = [whole]
    if path is not None:
        counts = np.array([len(h.vertices) for h in hulls], dtype=np.int64)
        verts = np.concatenate([h.vertices for h in hulls]).astype(np.float64)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}-{uuid.uuid4().hex[:8]}.npz")
        np.savez(tmp, counts=counts, vertices=verts)
        os.replace(tmp, path)
    return hulls, False


def _import_coacd():
    """coacd with one OpenMP thread: its multi-threaded runs differ from run to run (hull count
    and time), one thread gives the same hulls for the same input. libgomp reads the variable
    when coacd loads, so it is set around the first import only (torch etc. keep theirs)."""
    import sys

    if "coacd" not in sys.modules:
        old = os.environ.get("OMP_NUM_THREADS")
        os.environ["OMP_NUM_THREADS"] = "1"
        try:
            import coacd  # noqa: F401
        finally:
            if old is None:
                os.environ.pop("OMP_NUM_THREADS", None)
            else:
                os.environ["OMP_NUM_THREADS"] = old
    import coacd

    coacd.set_log_level("error")
    return coacd


def cap_hulls(hulls: list, max_hulls: int) -> list:
    """Merge hulls (the pair whose joint hull adds the least volume) until at most ``max_hulls``."""
    hulls = list(hulls)
    while len(hulls) > max_hulls:
        vols = np.array([h.volume for h in hulls])
        best, best_cost = None, np.inf
        for i in range(len(hulls)):  # a few dozen hulls at most: not a hot path
            for j in range(i + 1, len(hulls)):
                merged = convex_hull(np.concatenate([hulls[i].vertices, hulls[j].vertices]))
                if merged is None:
                    continue
                cost = merged.volume - vols[i] - vols[j]
                if cost < best_cost:
                    best, best_cost = (i, j, merged), cost
        if best is None:
            break
        i, j, merged = best
        hulls = [h for k, h in enumerate(hulls) if k not in (i, j)] + [merged]
    return hulls


def part_hulls(parts: list, max_hulls: int) -> list:
    """Hulls from a known convex decomposition: the convex hull of each part."""
    hulls = [h for h in (convex_hull(p.vertices) for p in parts) if h is not None]
    return cap_hulls(hulls, max_hulls)


# --------------------------------------------------------------------------- files
def write_obj(path: str | Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Plain OBJ (v and f lines, 1-based), fixed float format so the same mesh gives the same bytes."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64) + 1
    v = np.where(v == 0, 0.0, v)  # no "-0" in the file
    lines = ["# datagen object mesh, metres, object frame (centre of mass)"]
    lines += [f"v {a:.9g} {b:.9g} {c:.9g}" for a, b, c in v.tolist()]
    lines += [f"f {a} {b} {c}" for a, b, c in f.tolist()]
    Path(path).write_text("\n".join(lines) + "\n")


# --------------------------------------------------------------------------- the chain
def _rounded(info: dict) -> dict:
    """Floats to 6 significant digits (object.json is read by people; seconds vary run to run
    and are left out so the same input gives the same bytes)."""
    return {k: (float(f"{v:.6g}") if isinstance(v, float) else v) for k, v in info.items() if k != "seconds"}


def build_object(
    mesh: trimesh.Trimesh,
    *,
    object_id: str,
    source: str,
    kind: str,
    ocfg,
    folder: str | Path,
    parts: list | None = None,
    scale: float = 1.0,
    hulls: str = "auto",
    cache_dir: str | Path | None = None,
    known_convex: bool | None = None,
    solid_info: dict | None = None,
) -> tuple:
    """Turn a (repaired, scaled) mesh into an object folder: object.json, visual.obj, hulls/.

    mesh: watertight, metres, any frame. parts: a known convex decomposition (same frame) or
    None. hulls: ``auto`` (convex -> own hull, parts -> parts, else CoACD), ``coacd`` (CoACD for
    every non-convex mesh) or ``convex`` (one convex hull). solid_info: how an imported mesh was
    made watertight (``meshes.watertight.make_solid``), stored in object.json. Returns
    (ObjectRecord, info dict)."""

    check_solid(mesh)
    check_size(mesh, ocfg.min_size_m, ocfg.max_size_m)
    com = centre_of_mass(mesh)
    mesh = mesh.copy()
    mesh.apply_translation(-com)
    parts = [p.copy() for p in parts] if parts else None
    for p in parts or []:
        p.apply_translation(-com)
    props = mass_properties(mesh, ocfg.density_kg_m3)
    convex = is_convex(mesh) if known_convex is None else bool(known_convex)

    # a dense scan is decimated once: hulls (CoACD's time grows with the face count; a convex
    # hull of 40k points is a slow MuJoCo geom) and the visual mesh both start from it
    coarse = decimate(mesh, ocfg.target_edge_m)
    info = {"coacd": 0, "coacd_cache_hits": 0}
    if convex or hulls == "convex":
        hull_meshes = [convex_hull(coarse.vertices)]
        if hull_meshes[0] is None:
            raise MeshError("degenerate convex hull (flat mesh)")
    elif hulls == "auto" and parts:
        hull_meshes = part_hulls(parts, ocfg.coacd_max_hulls)
    else:
        cache = cache_dir if getattr(ocfg, "coacd_cache", True) else None
        hull_meshes, hit = coacd_hulls(coarse, ocfg, cache)
        info["coacd"] = 1
        info["coacd_cache_hits"] = int(hit)

    visual = remesh(coarse, ocfg.target_edge_m)
    record = ObjectRecord(
        id=object_id,
        source=source,
        kind=kind,
        scale=float(scale),
        mass_kg=props["mass_kg"],
        inertia=props["inertia"].tolist(),
        extents_m=np.round(visual.extents, 9).tolist(),
        volume_m3=props["volume_m3"],
        density_kg_m3=float(ocfg.density_kg_m3),
        num_vertices=int(len(visual.vertices)),
        num_faces=int(len(visual.faces)),
        num_hulls=len(hull_meshes),
        hull_files=[f"hulls/hull_{i:03d}.obj" for i in range(len(hull_meshes))],
        content_hash=content_hash(visual)[:16],
        convex=convex,
        offset_m=(-com).tolist(),
        watertight=_rounded(solid_info or {}),
    )
    folder = Path(folder)
    (folder / "hulls").mkdir(parents=True, exist_ok=True)
    write_obj(folder / record.visual_file, visual.vertices, visual.faces)
    for name, h in zip(record.hull_files, hull_meshes, strict=False):
        write_obj(folder / name, h.vertices, h.faces)
    record.write(folder)
    info.update({"vertices": record.num_vertices, "hulls": record.num_hulls, "mass_kg": record.mass_kg})
    return record, info
