"""Small object sets and label files with analytically known pairs, for the scenes tests.

``make_fixture_set(out)`` writes what stage=meshes and stage=label would (a box and a
cylinder as :class:`datagen.catalog.ObjectRecord` folders with hull OBJ files, and one label
file per object) so the scenes stage can run before those stages exist:

* box 0.05 x 0.04 x 0.03 m: antipodal pairs across the y faces (width 0.04) and the z faces
  (0.03) are physical positives; pairs across the x faces (0.05) are tried and failed;
* cylinder r 0.02 m, h 0.06 m: diametral pairs (width 0.04) are positives; axial pairs
  (0.06, top to bottom face) are tried and failed; a few diametral pairs are left untried.

Per angle, as the label stage records them: each tried pair has half its angles tried
(alternating), a positive pair fails at one of them (0 of ``trials``) and holds at the
others, a failed pair holds in one trial of one angle only. So a positive pair's scene kind
depends on which of its angles are free in the scene, and the kind test can fail.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

BOX_EXTENTS = (0.05, 0.04, 0.03)
CYL_RADIUS, CYL_HEIGHT = 0.02, 0.06
DENSITY = 400.0


def _record(mesh, oid: str, kind: str, folder: Path):
    from datagen.catalog import ObjectRecord

    folder.mkdir(parents=True, exist_ok=True)
    (folder / "hulls").mkdir(exist_ok=True)
    mesh.export(folder / "visual.obj")
    mesh.export(folder / "hulls" / "hull_000.obj")  # convex: the mesh is its own hull
    mesh.density = DENSITY
    rec = ObjectRecord(
        id=oid,
        source=f"fixture:{kind}",
        kind=kind,
        scale=1.0,
        mass_kg=float(mesh.mass),
        inertia=np.asarray(mesh.moment_inertia).tolist(),
        extents_m=np.asarray(mesh.extents).tolist(),
        volume_m3=float(mesh.volume),
        density_kg_m3=DENSITY,
        num_vertices=len(mesh.vertices),
        num_faces=len(mesh.faces),
        num_hulls=1,
        hull_files=["hulls/hull_000.obj"],
        content_hash=oid,
        convex=True,
        dir=str(folder.resolve()),
    )
    rec.write(folder)
    return rec


def box_pairs(rng, n_per_axis: int):
    """Antipodal pairs across the three face pairs of the box: p1, p2, n1, n2 (3n,3), axis (3n,)."""
    e = np.asarray(BOX_EXTENTS) / 2
    p1s, p2s, n1s, axes = [], [], [], []
    for axis in range(3):
        p = rng.uniform(-0.8, 0.8, size=(n_per_axis, 3)) * e
        p[:, axis] = -e[axis]
        q = p.copy()
        q[:, axis] = e[axis]
        n = np.zeros((n_per_axis, 3))
        n[:, axis] = -1.0
        p1s.append(p), p2s.append(q), n1s.append(n), axes.append(np.full(n_per_axis, axis))
    p1, p2, n1 = np.concatenate(p1s), np.concatenate(p2s), np.concatenate(n1s)
    return p1, p2, n1, -n1, np.concatenate(axes)


def cylinder_pairs(rng, n_diametral: int, n_axial: int):
    a = rng.uniform(0, 2 * np.pi, size=n_diametral)
    h = rng.uniform(-0.8, 0.8, size=n_diametral) * CYL_HEIGHT / 2
    radial = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], -1)
    p1 = radial * CYL_RADIUS + np.stack([0 * a, 0 * a, h], -1)
    p2 = -radial * CYL_RADIUS + np.stack([0 * a, 0 * a, h], -1)
    r = np.sqrt(rng.uniform(0, 0.6, size=n_axial)) * CYL_RADIUS
    b = rng.uniform(0, 2 * np.pi, size=n_axial)
    xy = np.stack([r * np.cos(b), r * np.sin(b)], -1)
    q1 = np.concatenate([xy, np.full((n_axial, 1), -CYL_HEIGHT / 2)], 1)
    q2 = np.concatenate([xy, np.full((n_axial, 1), CYL_HEIGHT / 2)], 1)
    up = np.tile([0.0, 0.0, 1.0], (n_axial, 1))
    P1, P2 = np.concatenate([p1, q1]), np.concatenate([p2, q2])
    N1, N2 = np.concatenate([radial, -up]), np.concatenate([-radial, up])
    diametral = np.concatenate([np.ones(n_diametral, bool), np.zeros(n_axial, bool)])
    return P1, P2, N1, N2, diametral


def write_label_file(
    path: Path,
    object_id: str,
    p1,
    p2,
    n1,
    n2,
    label,
    tried,
    angles: int = 8,
    trials: int = 4,
    config_hash: str = "fixture",
    collision_free=None,
) -> Path:
    """A label file in the layout stage=label writes (root kind 'labels'); ``collision_free``
    (N,A) the analysis' own-object answer (default: every approach free)."""
    from datagen import geometry as geo
    from datagen.formats import labels

    N = len(p1)
    A = int(angles)
    path.parent.mkdir(parents=True, exist_ok=True)
    label, tried = np.asarray(label, bool), np.asarray(tried, bool)
    i = np.arange(N)[:, None]
    a = np.arange(A)[None, :]
    angle_tried = tried[:, None] & ((a % 2) == (i % 2))  # half the angles, alternating
    rank = a // 2  # 0.. among the tried angles
    n_tried = max((A + 1) // 2, 1)
    failing = rank == (i % n_tried)  # one failing angle per pair
    physics_trials = np.where(angle_tried, trials, 0).astype(np.uint8)
    success = np.where(label[:, None], np.where(failing, 0, trials), np.where(failing, 1, 0))
    success = np.where(angle_tried, success, 0).astype(np.uint8)
    quality = np.where(tried, success.sum(1) / np.maximum(physics_trials.sum(1), 1), np.nan).astype(np.float32)
    assert np.all((np.nan_to_num(quality, nan=-1) >= 0.5) == (label & tried))
    labels.write(
        path,
        {
            "p1": np.asarray(p1, np.float32),
            "p2": np.asarray(p2, np.float32),
            "n1": np.asarray(n1, np.float32),
            "n2": np.asarray(n2, np.float32),
            "width_m": np.linalg.norm(np.asarray(p2) - np.asarray(p1), axis=1).astype(np.float32),
            "antipodal": geo.antipodal_score(p1, p2, n1, n2).astype(np.float32),
            "analytic_ok": np.ones(N, bool),
            "approach_angles": geo.approach_angles(A).astype(np.float32),
            "collision_free": np.ones((N, A), bool) if collision_free is None else np.asarray(collision_free, bool),
            "physics/trials": physics_trials,
            "physics/success": success,
            "quality": quality,
            "label": label,
            "tried": tried,
        },
        {"config_hash": config_hash, "object_id": object_id, "gripper": "franka"},
    )
    return path


def make_fixture_set(out: str | Path, set_name: str = "fixture", pairs: int = 12, angles: int = 8, seed: int = 0) -> list:
    """Box + cylinder set under ``<out>/meshes/<set>`` and labels under ``<out>/labels/<set>``."""
    import trimesh

    from datagen.catalog import write_catalog

    out = Path(out)
    rng = np.random.default_rng(seed)
    set_dir = out / "meshes" / set_name
    box = _record(trimesh.creation.box(extents=BOX_EXTENTS), "box", "box", set_dir / "box")
    cyl = _record(
        trimesh.creation.cylinder(radius=CYL_RADIUS, height=CYL_HEIGHT, sections=48), "cylinder", "cylinder", set_dir / "cylinder"
    )
    write_catalog(set_dir, set_name, [box, cyl])
    labels = out / "labels" / set_name
    p1, p2, n1, n2, axis = box_pairs(rng, pairs)
    write_label_file(labels / "box.h5", "box", p1, p2, n1, n2, label=axis != 0, tried=np.ones(len(p1), bool), angles=angles)
    p1, p2, n1, n2, diam = cylinder_pairs(rng, pairs, pairs // 2)
    tried = np.ones(len(p1), bool)
    tried[:3] = False
    write_label_file(labels / "cylinder.h5", "cylinder", p1, p2, n1, n2, label=diam & tried, tried=tried, angles=angles)
    return [box, cyl]
