"""Small broken real-style meshes, made in code: what asset stores and scans hand a user (open
containers, cut surfaces, slivers and doubled faces a closed surface needs, flipped faces,
parts pushed through each other, overlapping bodies). Used by tests/test_meshes.py and
benchmarks/meshes.py."""

from __future__ import annotations

import numpy as np
import trimesh

from meshes import primitives as P


def revolve(profile, sections=32):
    """A surface of revolution about z from an (r, z) polyline; open where the polyline ends off the axis."""
    return trimesh.creation.revolve(np.asarray(profile, dtype=np.float64), sections=sections)


def sliver_box(extents):
    """A closed box whose top face has a T-junction closed by a zero-area triangle (as exported
    by CAD tools): removing the sliver would open the box."""
    a, b, c = np.asarray(extents) / 2
    v = np.array(
        [[-a, -b, -c], [a, -b, -c], [a, b, -c], [-a, b, -c], [-a, -b, c], [a, -b, c], [a, b, c], [-a, b, c], [0.0, -b, c]]
    )  # 8: on the top front edge
    f = np.array(
        [
            [0, 2, 1],
            [0, 3, 2],  # bottom
            [0, 1, 5],
            [0, 5, 4],  # front (edge 4-5 holds vertex 8 on the top side)
            [1, 2, 6],
            [1, 6, 5],
            [2, 3, 7],
            [2, 7, 6],
            [3, 0, 4],
            [3, 4, 7],
            [4, 8, 7],
            [8, 6, 7],
            [8, 5, 6],  # top, split at 8
            [4, 5, 8],
        ]
    )  # the sliver: 4, 8, 5 are collinear
    return trimesh.Trimesh(v, f, process=False)


def touching_boxes():
    """Two closed boxes stacked face to face, each with its own vertices: closed as given; merging
    vertices doubles the shared face (a duplicate face with the opposite winding)."""
    lo = P.box_at((0, 0, 0), (0.04, 0.05, 0.03))
    hi = P.box_at((0, 0, 0.03), (0.04, 0.05, 0.07))
    return trimesh.util.concatenate([lo, hi])


def flipped_box():
    m = P.box([0.04, 0.05, 0.06])
    faces = m.faces.copy()
    faces[::3] = faces[::3, ::-1]  # a third of the faces wound the wrong way
    return trimesh.Trimesh(m.vertices, faces, process=False)


def cut_can():
    can = revolve([(0, 0), (0.033, 0), (0.033, 0.12), (0, 0.12)], sections=48)
    can = trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(can.vertices, can.faces, 0.01), process=False)
    c = can.triangles_center
    can.update_faces(~((c[:, 2] > 0.085) & (c[:, 0] > 0.01)))  # a window cut out of the top of the wall
    can.remove_unreferenced_vertices()
    return can


def mug():
    """An open cup (a single sheet) with a closed handle pushed through its wall."""
    cup = revolve([(0, 0), (0.04, 0), (0.04, 0.09)])
    handle = trimesh.creation.torus(0.025, 0.006, 24, 12)
    handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    handle.apply_translation([0.062, 0, 0.045])
    return trimesh.util.concatenate([cup, handle])


def overlapping_boxes():
    return trimesh.util.concatenate([P.box_at((0, 0, 0), (0.06, 0.04, 0.04)), P.box_at((0.03, 0.02, 0.02), (0.08, 0.06, 0.05))])


BROKEN = {  # name: (mesh maker, what must come out: "exact" volume, or a "shell" around an open cavity)
    "open_bottle": (lambda: revolve([(0, 0), (0.03, 0), (0.03, 0.10), (0.012, 0.125), (0.012, 0.16)]), "shell"),
    "bowl": (lambda: revolve([(0, 0), (0.04, 0), (0.065, 0.05)]), "shell"),
    "cut_can": (cut_can, "shell"),
    "mug": (mug, "shell"),
    "sliver_box": (lambda: sliver_box([0.04, 0.05, 0.06]), 0.04 * 0.05 * 0.06),
    "touching_boxes": (touching_boxes, 0.04 * 0.05 * 0.07),
    "flipped_box": (flipped_box, 0.04 * 0.05 * 0.06),
    "overlapping_boxes": (overlapping_boxes, 0.06 * 0.04 * 0.04 + 0.05 * 0.04 * 0.03 - 0.03 * 0.02 * 0.02),
}
