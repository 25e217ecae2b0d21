"""``stage=verify data=<export folder>``: check an ACRONYM or scene export and report.

Recognised folders: an ACRONYM root (``grasps/*.h5`` beside ``meshes/``) or its ``grasps/``
folder; a scene export root (``scene_contacts/*.npz``) or its ``scene_contacts/`` folder.
One unit per file, run on the configured executor; reports go to
``<out>/verify/export-<format>-<set>/`` (``report.json`` with summed counts, one JSON per file).

ACRONYM files are checked for: the format's datasets with their shapes and dtypes
(``grasps/transforms`` (G,4,4), ``grasps/qualities/flex/object_in_gripper`` (G,) of 0/1,
``object/file``, ``object/scale``, ``gripper/type`` = ``panda``, ``gripper/configuration`` one
value in (0, 0.04]); the name ``<Category>_<id>_<scale>.h5`` against ``object/file``
(``meshes/<Category>/<id>.obj``, present) and ``object/scale``; rigid transforms (orthonormal,
det +1, last row 0 0 0 1); contacts (``grasps/contacts``) on the scaled mesh (within
:data:`SURFACE_TOL_M`) and between the fingers (their midpoint at the fingertip centre, their
line along the gripper's x axis; for pushed negatives on the approach axis behind it); the
label sources; and both classes present in every file
with at least ``export.min_grasps`` grasps. Scene files: every field of
``datagen.exports.scenes.FIELDS`` with its shape, rigid object, grasp and camera poses, mesh
files present, positive contacts on their object's mesh placed by ``obj_transforms`` (the
centred mesh) and by ``T_world_object``, positives and candidates consistent. VGN exports
(``grasps.csv`` beside ``scenes/``): each ``scenes/<id>.npz`` holds ``grid`` (1,40,40,40)
float32 in [0, 1] with an observed surface; ``grasps.csv`` has VGN's columns in order, a scene
file for every scene id, unit quaternions, positions inside the cube of ``setup.json``, widths
in (0, max opening] and both labels (:mod:`datagen.exports.vgn`).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from datagen.exports import vgn
from datagen.exports.scenes import FIELDS
from datagen.fileio import write_check_report

SURFACE_TOL_M = 1e-4
RIGID_TOL = 1e-5
FINGERTIP_DEPTH_M = 0.1034  # panda: flange to the fingertip centre along z
NAME = re.compile(r"^(?P<category>[^_]+)_(?P<id>[^_]+)_(?P<scale>[^_]+)\.h5$")


class ExportProblem(Exception):
    pass


def detect(src: Path) -> tuple[str, Path] | None:
    """(format, export root) when ``src`` is an export folder, else None."""
    src = Path(src)
    if (src / "grasps").is_dir() and any((src / "grasps").glob("*.h5")):
        return "acronym", src
    if src.name == "grasps" and (src.parent / "meshes").is_dir() and any(src.glob("*.h5")):
        return "acronym", src.parent
    if (src / "scene_contacts").is_dir():
        return "scenes", src
    if src.name == "scene_contacts" and any(src.glob("*.npz")):
        return "scenes", src.parent
    if (src / "grasps.csv").is_file() and (src / "scenes").is_dir():
        return "vgn", src
    return None


def _rigid_problems(T: np.ndarray, name: str) -> list[str]:
    if T.size == 0:
        return []
    R = T[..., :3, :3]
    out = []
    orth = np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max(axis=(-1, -2))
    det = np.linalg.det(R)
    bottom = np.abs(T[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=-1)
    bad = np.atleast_1d(
        (orth > RIGID_TOL) | (np.abs(det - 1) > RIGID_TOL) | (bottom > RIGID_TOL) | ~np.isfinite(T).all(axis=(-1, -2))
    )
    if bad.any():
        out.append(f"{name}: {int(bad.sum())} of {len(bad)} transforms are not rigid (first at {int(np.argmax(bad))})")
    return out


def _surface_distance(mesh, points: np.ndarray) -> np.ndarray:
    import trimesh

    if len(points) == 0:
        return np.zeros(0)
    return trimesh.proximity.closest_point(mesh, points)[1]


def _str(v) -> str:
    v = v[()] if hasattr(v, "shape") else v
    return v.decode() if isinstance(v, bytes) else str(v)


# --------------------------------------------------------------------------- ACRONYM
def check_acronym_file(path: Path, root: Path, min_grasps: int, problems: list) -> dict:
    import h5py
    import trimesh

    counts: dict = {"files": 1, "grasps": 0, "positives": 0, "negatives": 0}
    with h5py.File(path, "r") as f:
        need = {
            "grasps/transforms": 3,
            "grasps/qualities/flex/object_in_gripper": 1,
            "object/file": 0,
            "object/scale": 0,
            "gripper/type": 0,
            "gripper/configuration": 0,
        }
        missing = [k for k in need if k not in f]
        if missing:
            problems.append(f"missing datasets {missing}")
            return counts
        T = f["grasps/transforms"][()]
        success = f["grasps/qualities/flex/object_in_gripper"][()]
        G = len(T)
        counts["grasps"] = G
        if T.shape != (G, 4, 4):
            problems.append(f"grasps/transforms: shape {T.shape}, expected (G, 4, 4)")
            return counts
        if success.shape != (G,):
            problems.append(f"grasps/qualities/flex/object_in_gripper: shape {success.shape}, expected ({G},)")
            return counts
        if T.dtype.kind != "f" or success.dtype.kind not in "iub":
            problems.append(
                f"dtypes: grasps/transforms {T.dtype}, object_in_gripper {success.dtype}; expected floating point and integer"
            )
        if not np.isin(success, (0, 1)).all():
            problems.append("grasps/qualities/flex/object_in_gripper: values other than 0 and 1")
        gtype = _str(f["gripper/type"])
        if gtype != "panda":
            problems.append(f"gripper/type is {gtype!r}, the format's Franka gripper is 'panda'")
        conf = np.asarray(f["gripper/configuration"][()], dtype=np.float64)
        if conf.size != 1 or not (0 < float(conf.ravel()[0]) <= 0.04 + 1e-9):
            problems.append(f"gripper/configuration: {conf.tolist()}, expected one opening in (0, 0.04] m")
        scale = float(np.asarray(f["object/scale"][()]).ravel()[0])
        mesh_rel = _str(f["object/file"])
        m = NAME.match(path.name)
        if not m:
            problems.append("file name is not <Category>_<id>_<scale>.h5")
        else:
            if mesh_rel != f"meshes/{m['category']}/{m['id']}.obj":
                problems.append(f"object/file is {mesh_rel!r}, the name says meshes/{m['category']}/{m['id']}.obj")
            try:
                if not np.isclose(float(m["scale"]), scale, rtol=1e-12):
                    problems.append(f"the name's scale {m['scale']} differs from object/scale {scale!r}")
            except ValueError:
                problems.append(f"the name's scale {m['scale']!r} is not a number")
        problems.extend(_rigid_problems(T, "grasps/transforms"))
        pos = int((success == 1).sum())
        counts["positives"], counts["negatives"] = pos, G - pos
        if "grasps/qualities/datagen/label_source" in f:
            src = f["grasps/qualities/datagen/label_source"][()]
            names = json.loads(f.attrs.get("label_sources", "{}")) if "label_sources" in f.attrs else {}
            if src.shape != (G,):
                problems.append(f"grasps/qualities/datagen/label_source: shape {src.shape}, expected ({G},)")
            else:
                for code in np.unique(src):
                    name = names.get(str(int(code)), str(int(code)))
                    counts[f"source_{name}"] = int((src == code).sum())
                    if int(code) != 0 and (success[src == code] != 0).any():
                        problems.append(f"grasps labelled by the analysis ({name}) include successes")
        if G >= min_grasps and (pos == 0 or pos == G):
            problems.append(
                f"{G} grasps but no {'positive' if pos == 0 else 'negative'}: readers that sample both "
                f"classes fail on this object"
            )
        mesh_path = root / mesh_rel
        if not mesh_path.is_file():
            problems.append(f"object/file {mesh_rel} is missing from the export")
        elif "grasps/contacts" in f:
            contacts = f["grasps/contacts"][()].astype(np.float64)
            if contacts.shape != (G, 2, 3):
                problems.append(f"grasps/contacts: shape {contacts.shape}, expected ({G}, 2, 3)")
            else:
                mesh = trimesh.load(mesh_path, force="mesh", process=False)
                mesh.apply_scale(scale)
                d = _surface_distance(mesh, contacts.reshape(-1, 3))
                off = d > SURFACE_TOL_M
                if off.any():
                    problems.append(
                        f"grasps/contacts: {int(off.sum())} contact(s) off the mesh surface (up to {d.max() * 1000:.2f} mm)"
                    )
                counts["contact_max_off_mesh_mm"] = float(d.max() * 1000) if len(d) else 0.0
                tip = T[:, :3, 3] + FINGERTIP_DEPTH_M * T[:, :3, 2]
                off_tip = contacts.mean(axis=1) - tip
                # pushed negatives (label_source 3) hold the contacts of the grasp they were pushed
                # from: on the gripper's approach axis, behind the fingertip centre (towards the palm)
                pushed = (
                    f["grasps/qualities/datagen/label_source"][()] == 3
                    if "grasps/qualities/datagen/label_source" in f
                    else np.zeros(G, bool)
                )
                ahead = np.sum(off_tip * T[:, :3, 2], axis=1)
                mid_err = np.linalg.norm(off_tip - np.where(pushed, ahead, 0.0)[:, None] * T[:, :3, 2], axis=1)
                axis = contacts[:, 1] - contacts[:, 0]
                axis /= np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-12)
                along = np.abs(np.sum(axis * T[:, :3, 0], axis=1))
                if G and (mid_err.max() > 1e-4 or along.min() < 1 - 1e-4 or (ahead[pushed] > 1e-4).any()):
                    problems.append(
                        f"grasps/contacts are not between the fingers: fingertip centre up to "
                        f"{mid_err.max() * 1000:.2f} mm from their midpoint, |cos| to x down to {along.min():.4f}"
                    )
    return counts


# --------------------------------------------------------------------------- scenes
def check_scene_file(path: Path, root: Path, problems: list) -> dict:
    import trimesh

    counts: dict = {"files": 1, "scenes": 1}
    with np.load(path, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    missing = [k for k in FIELDS if k not in data]
    if missing:
        problems.append(f"missing fields {missing}")
        return counts
    dims: dict = {}
    for k, (shape, _, _) in FIELDS.items():
        want = shape.strip("()").split(",") if shape != "()" else []
        got = data[k].shape
        if len([w for w in want if w]) != len(got):
            problems.append(f"{k}: shape {got}, expected {shape}")
            continue
        for w, g in zip([w for w in want if w], got, strict=False):
            if w.isdigit():
                if int(w) != g:
                    problems.append(f"{k}: shape {got}, expected {shape}")
            elif dims.setdefault(w, g) != g:
                problems.append(f"{k}: {w} = {g}, other fields have {dims[w]}")
    if problems:
        return counts
    for k in (
        "obj_transforms",
        "T_world_object",
        "grasp_transforms",
        "candidate_transforms",
        "camera_poses",
        "camera_poses_opengl",
    ):
        problems.extend(_rigid_problems(data[k], k))
    labels = data["candidate_labels"]
    P = int(labels.sum())
    counts.update(candidates=int(len(labels)), positives=P, negatives=int(len(labels) - P))
    for code, name in enumerate(("positive", "failed", "collides", "repaired")):
        counts[f"kind_{name}"] = int((data["candidate_kind"] == code).sum())
    if ((data["candidate_kind"] == 0) != (labels == 1)).any():
        problems.append("candidate_labels and candidate_kind disagree")
    if len(data["grasp_transforms"]) != P or not np.allclose(data["grasp_transforms"], data["candidate_transforms"][labels == 1]):
        problems.append("grasp_transforms are not the positive candidates")
    obj_of_pos = data["candidate_object"][labels == 1]
    if P and (np.diff(obj_of_pos) < 0).any():
        problems.append("positives are not grouped by object")
    if not np.array_equal(data["obj_grasp_idcs"], np.searchsorted(obj_of_pos, np.arange(len(data["obj_paths"])))):
        problems.append("obj_grasp_idcs do not index each object's first positive")
    if not (root / str(data["support_path"])).is_file():
        problems.append(f"support_path {data['support_path']} is missing")
    cand_c = data["candidate_contact_points"]
    worst = 0.0
    for k, rel in enumerate(data["obj_paths"]):
        mp = root / str(rel)
        if not mp.is_file():
            problems.append(f"obj_paths[{k}] {rel} is missing")
            continue
        sel = data["candidate_object"] == k
        if not sel.any():
            continue
        mesh = trimesh.load(mp, force="mesh", process=False)
        mesh.apply_scale(float(data["obj_scales"][k]))
        pts = cand_c[sel].reshape(-1, 3)
        # Contacts carried into each frame: the file's (T_world_object) and the centred one.
        local = (np.linalg.inv(data["T_world_object"][k]) @ np.c_[pts, np.ones(len(pts))].T).T[:, :3]
        d = _surface_distance(mesh, local)
        centred = mesh.copy()
        centred.vertices -= centred.vertices.mean(axis=0)
        local_c = (np.linalg.inv(data["obj_transforms"][k]) @ np.c_[pts, np.ones(len(pts))].T).T[:, :3]
        d_c = _surface_distance(centred, local_c)
        worst = max(worst, float(d.max()), float(d_c.max()))
    if worst > SURFACE_TOL_M:
        problems.append(f"candidate contacts off their object's surface by up to {worst * 1000:.2f} mm")
    counts["contact_max_off_mesh_mm"] = worst * 1000
    T = data["candidate_transforms"]
    if len(T):
        tip = T[:, :3, 3] + FINGERTIP_DEPTH_M * T[:, :3, 2]
        mid_err = np.linalg.norm(tip - cand_c.mean(axis=1), axis=1).max()
        if mid_err > 1e-4:
            problems.append(f"candidate contacts are not between the fingers ({mid_err * 1000:.2f} mm)")
    return counts


# --------------------------------------------------------------------------- one unit of stage=verify
def process(unit, cfg, rng) -> dict:
    """One export file checked (the unit function of ``stage=verify`` on an export folder)."""
    path, root = Path(unit.payload["path"]), Path(unit.payload["root"])
    problems: list[str] = []
    try:
        if unit.payload["format"] == "acronym":
            counts = check_acronym_file(path, root, int(cfg.export.min_grasps), problems)
        elif unit.payload["format"] == "vgn":
            counts = vgn.check_table(path, root, problems) if path.suffix == ".csv" else vgn.check_scene_file(path, problems)
        else:
            counts = check_scene_file(path, root, problems)
    except (OSError, ValueError, KeyError) as e:
        counts = {"files": 1}
        problems.append(f"unreadable: {str(e).splitlines()[0]}")
    summary = write_check_report(unit.output, path, counts, problems)
    if summary:
        raise ExportProblem(summary)
    return counts
