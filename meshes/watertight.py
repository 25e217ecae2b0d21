"""Watertight solids from real-world meshes: face cap, solid check, conversion, surface distance.

A user's mesh goes through :func:`make_solid` (called by the folder importer):

1. **Face cap.** A mesh over ``objects.max_faces`` is decimated before anything else (a closed
   manifold by manifold3d's simplification at a growing tolerance, anything else by vertex
   clustering on a grid), so every later step sees at most that many faces.
2. **Repair that never makes it worse** (:func:`meshes.repair.repair`): each cleaning step is
   kept only if it does not add an open or non-manifold edge, so a mesh closed on input stays
   closed.
3. **Closed as it is?** Watertight, consistently wound, positive volume: kept as it is; several
   closed bodies (overlapping hulls, a handle through a body) become their boolean union.
4. **Otherwise** by ``objects.watertight``: ``reject`` skips it; ``repair`` fills small holes
   (a triangle, a quad) and skips what is still open; ``convert`` (the default) converts it:

   * closed bodies are first joined exactly (manifold3d union), so the conversion only has the
     open parts to close;
   * point-cloud-utils' Manifold conversion (Huang et al. 2018, the conversion ACRONYM runs over
     ShapeNet) at ``objects.convert_resolution`` octree leaves gives a watertight manifold that
     wraps the input at about one leaf's distance: the outside of every surface and, for an
     open surface (a bottle's or mug's inside), its other side too;
   * each of its vertices is moved back: onto its closest input point where solid material lies
     behind that point, else (both sides of an open sheet, the rim of an opening) to half
     ``objects.wall_thickness_m`` from it, so an open shell becomes a wall of that thickness
     centred on the sheet while closed parts keep their surface (the input's face orientation
     is not trusted: real meshes often have it wrong);
   * manifold3d simplifies the result within a tenth of ``objects.target_edge_m``.

   The conversion is measured: two-sided Hausdorff and mean surface distance between the input
   and the result (:func:`surface_distance`). A result whose Hausdorff distance exceeds
   ``objects.convert_max_shift`` times the object's largest extent is redone at 4x the
   resolution (``objects.convert_tries`` tries in all) and then refused with that figure.

Where the conversion cannot keep a wall: an opening narrower than about one octree leaf (the
object's size over roughly ``sqrt(convert_resolution / 6)``) is closed over and what is behind
it is filled; walls of a container whose inside the conversion does not reach come out solid.
Raising ``objects.convert_resolution`` reaches narrower openings (time and faces grow with it).

Arrays: vertices (V,3) float64 metres, faces (F,3) int64.
"""

from __future__ import annotations

import numpy as np
import trimesh

from meshes.repair import (
    MeshError,
    bad_edge_count,
    check_finite,
    check_solid,
    from_arrays,
    from_manifold,
    is_solid,
    repair,
    simplify,
    to_manifold,
    union,
)

DISTANCE_SAMPLES = 20000  # points per side for the surface distances (seeded)


# --------------------------------------------------------------------------- scale
def scale_pieces(pieces: list, scale: float = 1.0, target_size_m: float | None = None) -> float:
    """Scale every piece in place by ``scale``, or so the largest extent of all of them together
    is ``target_size_m``. Returns the factor."""
    factor = float(scale)
    if target_size_m is not None:
        lo = np.min([p.bounds[0] for p in pieces], axis=0)
        hi = np.max([p.bounds[1] for p in pieces], axis=0)
        size = float(np.max(hi - lo))
        if not size > 0:
            raise MeshError("zero extent: cannot scale to objects.target_size_m")
        factor = float(target_size_m) / size
    if factor != 1.0:
        for p in pieces:
            p.apply_scale(factor)
    return factor


# --------------------------------------------------------------------------- face cap
def cap_faces(mesh: trimesh.Trimesh, max_faces: int) -> trimesh.Trimesh:
    """``mesh`` with at most ``max_faces`` faces: itself when it has no more, else a decimated
    copy (manifold3d simplification of a closed manifold, vertex clustering otherwise)."""
    if len(mesh.faces) <= max_faces:
        return mesh

    size = float(np.max(mesh.extents))
    man = to_manifold(mesh) if mesh.is_watertight else None
    if man is not None:
        tol = 1e-4 * size
        for _ in range(8):  # each pass from the original manifold
            out = from_manifold(man.simplify(tol))
            if len(out.faces) <= max_faces:
                if out.is_watertight and out.volume > 0:
                    return out
                break
            # on a smooth surface the faces left go as 1 / tolerance: aim a little under the cap
            tol *= max(1.5, 1.25 * len(out.faces) / max_faces)
    return _cluster(mesh, max_faces)


def _cluster(mesh: trimesh.Trimesh, max_faces: int) -> trimesh.Trimesh:
    """Vertex clustering on a grid whose cell makes about ``max_faces`` faces (an equilateral
    mesh of edge h has ~2.3 area / h^2 faces); the cell grows until the cap holds."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    h = float(np.sqrt(2.3 * mesh.area / max_faces))
    for _ in range(20):
        keys = np.floor((v - v.min(axis=0)) / h).astype(np.int64)
        _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
        inverse = inverse.reshape(-1)
        centres = np.zeros((len(counts), 3))
        np.add.at(centres, inverse, v)
        centres /= counts[:, None]
        nf = inverse[f]
        keep = (nf[:, 0] != nf[:, 1]) & (nf[:, 1] != nf[:, 2]) & (nf[:, 0] != nf[:, 2])
        nf = nf[keep]
        _, first = np.unique(np.sort(nf, axis=1), axis=0, return_index=True)
        nf = nf[np.sort(first)]
        if len(nf) <= max_faces:
            out = from_arrays(centres, nf)
            out.remove_unreferenced_vertices()
            return out
        h *= 1.25
    raise MeshError(f"could not decimate {len(f)} faces to objects.max_faces={max_faces}")


# --------------------------------------------------------------------------- distances
def sample_surface(mesh: trimesh.Trimesh, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n,3) points uniformly on the surface (area-weighted faces, uniform barycentrics)."""
    area = np.asarray(mesh.area_faces, dtype=np.float64)
    fi = rng.choice(len(area), size=n, p=area / area.sum())
    r = rng.random((n, 2))
    s = np.sqrt(r[:, 0])
    bc = np.stack([1.0 - s, s * (1.0 - r[:, 1]), s * r[:, 1]], axis=1)
    return np.einsum("ni,nij->nj", bc, mesh.triangles[fi])


def closest_points(points: np.ndarray, mesh: trimesh.Trimesh):
    """Distances (P,), closest points (P,3) and face ids (P,) of ``points`` on ``mesh``'s surface."""
    import point_cloud_utils as pcu

    v = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    f = np.ascontiguousarray(mesh.faces, dtype=np.int32)
    points = np.ascontiguousarray(points, dtype=np.float64)
    d, fid, bc = pcu.closest_points_on_mesh(points, v, f)
    fid = np.asarray(fid, dtype=np.int64)
    c = np.einsum("ni,nij->nj", np.asarray(bc, dtype=np.float64), v[f[fid]])
    bad = ~np.isfinite(c).all(axis=1)  # a zero-area face: its barycentrics are undefined
    if bad.any():
        tri = v[f[fid[bad]]]
        c[bad] = tri[np.arange(len(tri)), np.argmin(np.linalg.norm(tri - points[bad, None], axis=2), axis=1)]
    return np.asarray(d, dtype=np.float64), c, fid


def surface_distance(
    a: trimesh.Trimesh, b: trimesh.Trimesh, samples: int = DISTANCE_SAMPLES, seed: int = 0
) -> tuple[float, float]:
    """Two-sided (Hausdorff, mean) surface distance in metres between meshes ``a`` and ``b``:
    ``samples`` seeded points on each surface, exact point-to-surface distances to the other."""
    rng = np.random.default_rng(seed)
    d_ab, _, _ = closest_points(sample_surface(a, samples, rng), b)
    d_ba, _, _ = closest_points(sample_surface(b, samples, rng), a)
    return float(max(d_ab.max(), d_ba.max())), float(0.5 * (d_ab.mean() + d_ba.mean()))


# --------------------------------------------------------------------------- conversion
def convert(
    mesh: trimesh.Trimesh, resolution: int, wall_thickness_m: float, simplify_tol_m: float, seed: int = 0
) -> trimesh.Trimesh:
    """Watertight manifold from any triangle mesh (see the module docstring); raises MeshError.

    The Manifold conversion's vertices sit up to about one octree leaf off the input. Each is
    moved to its closest input point ``c`` where solid material lies behind ``c`` (a ray from
    ``c`` on, away from the vertex, stays inside the converted solid for more than two leaves);
    elsewhere (both sides of an open sheet, the rim of an opening) it is kept at most half the
    wall thickness from ``c`` on its own side, so a sheet becomes a wall of that thickness. The
    input's face orientation is not used: real meshes often have it wrong."""
    import point_cloud_utils as pcu

    v = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    f = np.ascontiguousarray(mesh.faces, dtype=np.int32)
    vw, fw = pcu.make_mesh_watertight(v, f, resolution=float(resolution), seed=int(seed))
    vw = np.ascontiguousarray(vw, dtype=np.float64)
    fw = np.ascontiguousarray(fw, dtype=np.int32)
    if len(fw) == 0:
        raise MeshError("watertight conversion produced no surface")
    d, c, fid = closest_points(vw, mesh)
    leaf = float(np.percentile(d, 95))  # how far the conversion sits off the input
    u = (c - vw) / np.maximum(d, 1e-300)[:, None]  # towards the input surface
    eps = 1e-6 * float(np.max(mesh.extents))
    hit, _, t = pcu.ray_mesh_intersection(vw, fw, c + eps * u, np.ascontiguousarray(u), ray_near=0.0)
    t = np.where(np.asarray(hit) >= 0, np.asarray(t, dtype=np.float64), 0.0)
    n = np.asarray(mesh.face_normals, dtype=np.float64)[fid]
    facing = np.abs(np.einsum("ij,ij->i", u, n)) > 0.5  # not the rim of an opening
    solid_behind = (t > 2.0 * leaf) & facing & (d > 0)
    keep = np.minimum(1.0, 0.5 * wall_thickness_m / np.maximum(d, 1e-300))
    moved = np.where(solid_behind[:, None], c, c + (vw - c) * keep[:, None])
    out = from_arrays(moved, fw.astype(np.int64))
    if out.volume < 0:
        out.invert()
    simple = simplify(out, tolerance=simplify_tol_m)
    if not is_solid(simple):
        raise MeshError("watertight conversion did not give a closed solid")
    return simple


def split_closed(mesh: trimesh.Trimesh, debris_share: float = 1e-3) -> tuple[list, list, int]:
    """(closed bodies, open bodies, dropped faces): the bodies of ``mesh``; open bodies that
    together carry under ``debris_share`` of the surface (stray triangles) are dropped."""
    bodies = mesh.split(only_watertight=False) if len(mesh.faces) else []
    closed = [b for b in bodies if is_solid(b) or (b.is_watertight and b.is_winding_consistent and b.volume < 0)]
    open_ = [b for b in bodies if not any(b is c for c in closed)]
    dropped = 0
    if open_ and sum(b.area for b in open_) < debris_share * mesh.area and closed:
        dropped, open_ = sum(len(b.faces) for b in open_), []
    for b in closed:
        if b.volume < 0:
            b.invert()
    return closed, open_, dropped


def _join(closed: list):
    """The union of closed bodies (manifold3d), or None when there are none or it fails."""

    if not closed:
        return None
    try:
        return union(closed)
    except MeshError:
        return None


def make_solid(pieces: list, ocfg) -> tuple[trimesh.Trimesh, dict]:
    """One watertight solid from a file's meshes (see the module docstring).

    Returns (mesh, info); info has ``method`` (``none``: closed as given, after the cleaning
    repair; ``union``: closed bodies joined; ``hole_fill``: small holes filled;
    ``convert``: converted), ``input_faces``, ``decimated_to`` (faces, when capped) and, for a
    conversion, ``resolution``, ``wall_thickness_m``, ``hausdorff_m``, ``mean_distance_m`` and
    ``hausdorff_share`` (of the largest extent). Raises MeshError with an actionable reason."""
    import time

    t0 = time.perf_counter()
    mode = ocfg.watertight
    for p in pieces:
        check_finite(p)
    raw = trimesh.util.concatenate(pieces) if len(pieces) > 1 else pieces[0]
    info = {"method": "none", "input_faces": int(len(raw.faces))}
    capped = cap_faces(raw, int(ocfg.max_faces))
    if capped is not raw:
        info["decimated_to"] = int(len(capped.faces))
        pieces = [capped]

    cleaned = [repair(p, fill_holes=False) for p in pieces]
    whole = trimesh.util.concatenate(cleaned) if len(cleaned) > 1 else cleaned[0]
    closed, open_, dropped = split_closed(whole)
    if dropped:
        info["dropped_stray_faces"] = dropped
    joined = _join(closed)
    if len(closed) > 1 and joined is not None:
        info["bodies_joined"] = len(closed)
    if not open_ and joined is not None and is_solid(joined):
        if len(closed) > 1 or dropped:
            info["method"] = "union"
        return joined, info
    bad = bad_edge_count(whole)
    if bad == 0 and joined is None:
        check_solid(whole)  # closed but flat or inside out: says which (zero volume, winding)
    if mode == "reject":
        raise MeshError(f"not watertight ({bad} open or non-manifold edges); objects.watertight=convert converts such meshes")
    if mode == "repair":
        filled = repair(whole, fill_holes=True)
        closed2, open2, _ = split_closed(filled)
        joined2 = _join(closed2)
        if not open2 and joined2 is not None and is_solid(joined2):
            info["method"] = "hole_fill"
            return joined2, info
        raise MeshError(
            f"not watertight after repair ({bad_edge_count(filled)} open or non-manifold edges); "
            f"objects.watertight=convert converts such meshes"
        )
    # closed bodies joined exactly first, so only the open ones are left to the conversion
    parts = ([joined] if joined is not None else closed) + open_
    whole = trimesh.util.concatenate(parts) if len(parts) > 1 else parts[0]
    size = float(np.max(whole.extents))
    haus = share = mean = None
    for attempt in range(int(ocfg.convert_tries)):
        # a finer octree each try keeps narrower openings and thinner parts (~4x the time)
        res = int(ocfg.convert_resolution) * 4**attempt
        try:
            out = convert(whole, res, float(ocfg.wall_thickness_m), 0.1 * float(ocfg.target_edge_m))
        except MeshError:
            continue
        haus, mean = surface_distance(whole, out)
        share = haus / size
        if share <= float(ocfg.convert_max_shift):
            break
    if haus is None:
        raise MeshError(
            f"watertight conversion did not give a closed solid (up to resolution {res}); "
            f"close the mesh's {bad} open edges in a mesh editor"
        )
    info.update(
        {
            "method": "convert",
            "library": "point-cloud-utils make_mesh_watertight",
            "resolution": res,
            "wall_thickness_m": float(ocfg.wall_thickness_m),
            "hausdorff_m": haus,
            "mean_distance_m": mean,
            "hausdorff_share": share,
            "open_edges_before": bad,
            "seconds": time.perf_counter() - t0,
        }
    )
    if share > float(ocfg.convert_max_shift):
        raise MeshError(
            f"watertight conversion moved the surface by up to {haus * 1000:.2f} mm "
            f"({100 * share:.1f} % of its {size * 1000:.0f} mm size, at resolution {res}) > "
            f"objects.convert_max_shift={ocfg.convert_max_shift}; raise objects.convert_resolution "
            f"or objects.convert_max_shift, or close the mesh's {bad} open edges in a mesh editor"
        )
    return out, info
