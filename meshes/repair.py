"""Mesh repair, the one home of what both :mod:`meshes.process` (an object's chain) and
:mod:`meshes.watertight` (making a user's mesh a solid) use: the mesh error, the repair that never
makes a mesh worse (:func:`repair`: each cleaning step kept only if it adds no open or non-manifold
edge, :func:`bad_edge_count`), the solid check, and the manifold3d conversions (:func:`to_manifold`,
:func:`from_manifold`, :func:`simplify`, :func:`union`). It imports neither of them.

Arrays: vertices (V,3) float64 metres, faces (F,3) int64. manifold3d is imported where used.
"""

from __future__ import annotations

import numpy as np
import trimesh


class MeshError(ValueError):
    """The mesh cannot become a valid object (bad input). The message says what is wrong."""


def from_arrays(vertices, faces) -> trimesh.Trimesh:
    return trimesh.Trimesh(
        np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64), process=False, validate=False
    )


def check_finite(mesh: trimesh.Trimesh) -> None:
    if len(mesh.vertices) == 0 or len(mesh.faces) == 0:
        raise MeshError("empty mesh (no vertices or faces)")
    if not np.isfinite(mesh.vertices).all():
        bad = int((~np.isfinite(mesh.vertices)).any(axis=1).sum())
        raise MeshError(f"{bad} vertices are NaN or infinite")


def repair(mesh: trimesh.Trimesh, fill_holes: bool = True) -> trimesh.Trimesh:
    """Merge duplicate vertices, drop degenerate/duplicate faces, fill small holes (when
    ``fill_holes``), fix winding and normals. Returns a new mesh; the geometry is not moved.

    Never makes the mesh worse: a step is kept only if it adds no edge that is open or shared
    by more than two faces, so a mesh closed on input stays closed (a sliver or a doubled face
    that the closed surface needs stays; two closed boxes that touch stay two closed boxes).
    A closed mesh is then cleaned by manifold3d (degenerate triangles collapsed, surface kept)."""
    check_finite(mesh)
    m = mesh.copy()
    bad = bad_edge_count(m)

    def attempt(step) -> None:
        nonlocal m, bad
        trial = m.copy()
        step(trial)
        if len(trial.faces) == 0:
            return
        b = bad_edge_count(trial)
        if b <= bad:
            m, bad = trial, b

    attempt(lambda t: t.merge_vertices())
    attempt(lambda t: (t.update_faces(t.nondegenerate_faces()), t.remove_unreferenced_vertices()))
    attempt(lambda t: (t.update_faces(t.unique_faces()), t.remove_unreferenced_vertices()))
    if len(m.faces) == 0 or float(m.area) <= 0:
        raise MeshError("every face is degenerate (zero area)")
    if fill_holes and not m.is_watertight:
        attempt(_fill_small_holes)
    trimesh.repair.fix_winding(m)
    with np.errstate(invalid="ignore", divide="ignore"):  # a zero-volume shell: check_solid says so
        trimesh.repair.fix_inversion(m, multibody=True)
    if m.is_watertight and (~m.nondegenerate_faces()).any():
        m = _manifold_clean(m)
    return m


def _manifold_clean(m: trimesh.Trimesh) -> trimesh.Trimesh:
    """A closed mesh through manifold3d, which collapses degenerate triangles without opening
    the surface; ``m`` itself when manifold3d refuses it or the result differs in volume."""
    man = to_manifold(m)
    if man is None:
        return m
    out = from_manifold(man)
    with np.errstate(invalid="ignore", divide="ignore"):
        same = abs(float(out.volume) - float(m.volume)) <= 1e-9 * max(abs(float(m.volume)), 1e-30)
    return out if out.is_watertight and same else m


def _fill_small_holes(m: trimesh.Trimesh) -> None:
    """trimesh.repair.fill_holes closes only triangle/quad holes; that is what we want (a large
    hole is a modelling error, not something to guess a surface for)."""
    trimesh.repair.fill_holes(m)


def check_solid(mesh: trimesh.Trimesh) -> None:
    """Watertight, consistently wound, with a positive enclosed volume."""
    if not mesh.is_watertight:
        open_edges = int(len(trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1)))
        raise MeshError(f"not watertight after repair ({open_edges} open edges)")
    if not mesh.is_winding_consistent:
        raise MeshError("inconsistent face winding after repair")
    with np.errstate(invalid="ignore", divide="ignore"):
        vol = float(mesh.volume)
    # relative to the bounding box: a closed but flat shell (coplanar faces) encloses nothing
    if not np.isfinite(vol) or vol <= 1e-9 * float(np.max(mesh.extents)) ** 3:
        raise MeshError(f"zero or negative volume ({vol:.3g} m^3)")


def bad_edge_count(mesh: trimesh.Trimesh) -> int:
    """Edges not shared by exactly two faces (open or non-manifold); 0 for a closed manifold."""
    if len(mesh.faces) == 0:
        return 0
    e = np.asarray(mesh.edges_sorted, dtype=np.int64)
    _, counts = np.unique(e[:, 0] * (int(e.max()) + 1) + e[:, 1], return_counts=True)
    return int((counts != 2).sum())


def is_solid(mesh: trimesh.Trimesh) -> bool:
    if not (mesh.is_watertight and mesh.is_winding_consistent):
        return False
    with np.errstate(invalid="ignore", divide="ignore"):
        vol = float(mesh.volume)
    return bool(np.isfinite(vol) and vol > 1e-9 * float(np.max(mesh.extents)) ** 3)


# --------------------------------------------------------------------------- manifold3d
def to_manifold(mesh: trimesh.Trimesh):
    """``mesh`` as a manifold3d ``Manifold`` (float64), or None where manifold3d refuses it."""
    import manifold3d

    # fresh writable copies: manifold3d refuses read-only buffers (its own earlier output)
    man = manifold3d.Manifold(
        manifold3d.Mesh64(
            vert_properties=np.array(mesh.vertices, dtype=np.float64, order="C", copy=True),
            tri_verts=np.array(mesh.faces, dtype=np.uint64, order="C", copy=True),
        )
    )
    return man if man.status() == manifold3d.Error.NoError else None


def from_manifold(man) -> trimesh.Trimesh:
    """A manifold3d ``Manifold`` as a trimesh (float64 vertices, as exact as the parts)."""
    out = man.to_mesh64()  # float64 throughout: part vertices stay exact
    return from_arrays(np.array(out.vert_properties, dtype=np.float64)[:, :3].copy(), np.array(out.tri_verts, dtype=np.int64))


def simplify(mesh: trimesh.Trimesh, tolerance: float) -> trimesh.Trimesh:
    """``mesh`` simplified by manifold3d within ``tolerance`` (m); ``mesh`` itself where it is not a
    clean manifold or the result is not a closed solid."""
    man = to_manifold(mesh)
    if man is None:
        return mesh  # not a clean manifold for manifold3d: keep the dense mesh
    simple = from_manifold(man.simplify(tolerance))
    if not simple.is_watertight or simple.volume <= 0:
        return mesh
    return simple


def union(parts: list) -> trimesh.Trimesh:
    """Boolean union of watertight meshes (manifold3d, float64): one watertight mesh."""
    if len(parts) == 1:
        return parts[0].copy()
    import manifold3d

    mans = [to_manifold(p) for p in parts]
    if any(m is None for m in mans):
        raise MeshError("a part is not a closed manifold; cannot take the union")
    out = from_manifold(manifold3d.Manifold.batch_boolean(mans, manifold3d.OpType.Add))
    if len(out.faces) == 0:
        raise MeshError("empty union")
    return out
