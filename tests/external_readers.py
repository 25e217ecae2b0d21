"""Readers of the two export layouts written from the formats' own descriptions, not from our
export code: what a user of ACRONYM's ``acronym_tools`` or of Contact-GraspNet's data loader
would write. The tests read exports back through these.

ACRONYM (``acronym_tools/acronym.py``; file layout of its README and sample data):

* grasp files ``grasps/<Category>_<id>_<scale>.h5``; meshes at ``object/file`` relative to the
  dataset root (``meshes/<Category>/<id>.obj``), scaled by ``object/scale`` on loading;
* ``grasps/transforms`` (G,4,4) gripper poses in the mesh frame,
  ``grasps/qualities/flex/object_in_gripper`` (G,) 1 success / 0 failure;
* ``gripper/type`` ``panda`` and ``gripper/configuration`` the opening of one finger (0.04 open);
* the panda gripper: origin at the hand's flange, z the approach; Contact-GraspNet's model
  (``mesh_utils.PandaGripper``) loads ``hand.stl`` at the origin, the finger mesh at
  ``(-q, 0, 0.0584)`` and the same finger turned half a turn about z at ``(+q, 0, 0.0584)``;
  ``create_gripper_marker`` draws the fingers from ``(+-0.041, 0, 0.066)`` to
  ``(+-0.041, 0, 0.11217)`` and the stem from the origin to ``(0, 0, 0.066)``.

Contact-GraspNet scenes (``contact_graspnet/data.py: load_scene_contacts``,
``tools/create_table_top_scenes.py``, ``scene_renderer.py``): one ``scene_contacts/*.npz`` per
scene with ``obj_paths``, ``obj_scales``, ``obj_transforms`` (pose of the scaled mesh after
subtracting its vertex mean), ``grasp_transforms`` (G,4,4) and ``scene_contact_points``
(G,2,3) of the positive grasps in the scene frame.
"""

from __future__ import annotations

import glob
import os

import h5py
import numpy as np

PANDA_FINGER_Z = 0.0584
MARKER_FINGER_X = 0.041
MARKER_FINGER_Z = (0.066, 0.11217)


def parse_grasp_file_name(path: str) -> tuple[str, str, float]:
    """``Mug_10f6e0_0.00026.h5`` -> ("Mug", "10f6e0", 0.00026), as readers of the dataset split it."""
    stem = os.path.basename(path)[: -len(".h5")]
    category, obj_id, scale = stem.split("_")
    return category, obj_id, float(scale)


def load_grasps(path: str) -> tuple[np.ndarray, np.ndarray]:
    with h5py.File(path, "r") as data:
        return np.array(data["grasps/transforms"]), np.array(data["grasps/qualities/flex/object_in_gripper"])


def load_object_info(path: str) -> dict:
    with h5py.File(path, "r") as data:
        mesh_file = data["object/file"][()]
        gtype = data["gripper/type"][()]
        return {
            "file": mesh_file.decode() if isinstance(mesh_file, bytes) else str(mesh_file),
            "scale": float(np.ravel(data["object/scale"][()])[0]),
            "gripper_type": gtype.decode() if isinstance(gtype, bytes) else str(gtype),
            "configuration": np.asarray(data["gripper/configuration"][()], dtype=np.float64),
        }


def load_mesh(path: str, mesh_root: str):
    import trimesh

    info = load_object_info(path)
    mesh = trimesh.load(os.path.join(mesh_root, info["file"]), force="mesh")
    return mesh.apply_scale(info["scale"])


def read_dataset(root: str) -> list[dict]:
    """Every grasp file of an ACRONYM root: name parts, grasps, labels, object info."""
    out = []
    for path in sorted(glob.glob(os.path.join(root, "grasps", "*.h5"))):
        category, obj_id, scale = parse_grasp_file_name(path)
        T, success = load_grasps(path)
        out.append(
            {
                "path": path,
                "category": category,
                "id": obj_id,
                "name_scale": scale,
                "transforms": T,
                "success": success,
                **load_object_info(path),
            }
        )
    return out


def sample_balanced(success: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """What ACRONYM-trained models do per object: draw positives and negatives (fails on an empty class)."""
    return (rng.choice(np.flatnonzero(success == 1), size=n), rng.choice(np.flatnonzero(success == 0), size=n))


def panda_marker_points(samples: int = 20) -> np.ndarray:
    """Points along the two finger segments of ``create_gripper_marker`` (2*samples, 3), gripper frame."""
    z = np.linspace(*MARKER_FINGER_Z, samples)
    return np.concatenate([np.stack([np.full_like(z, s * MARKER_FINGER_X), np.zeros_like(z), z], -1) for s in (1, -1)])


def panda_gripper_parts(hand_vertices: np.ndarray, finger_vertices: np.ndarray, q: float) -> dict:
    """Contact-GraspNet's PandaGripper assembly: vertices (n,3) of the hand mesh and the finger
    mesh, each in the format's frame -> {"hand", "finger_l" (+x, turned), "finger_r" (-x)}."""
    turn = np.diag([-1.0, -1.0, 1.0])
    return {
        "hand": np.asarray(hand_vertices, np.float64),
        "finger_l": np.asarray(finger_vertices, np.float64) @ turn.T + [q, 0.0, PANDA_FINGER_Z],
        "finger_r": np.asarray(finger_vertices, np.float64) + [-q, 0.0, PANDA_FINGER_Z],
    }


def read_scene_contacts(root: str) -> list[dict]:
    """Every scene file as Contact-GraspNet's ``load_scene_contacts`` reads it (plus every other key)."""
    out = []
    for path in sorted(glob.glob(os.path.join(root, "scene_contacts", "*"))):
        npz = np.load(path, allow_pickle=False)
        out.append({"path": path, **{k: npz[k] for k in npz.files}})
    return out


def place_scene_mesh(root: str, obj_path: str, scale: float, T: np.ndarray):
    """Contact-GraspNet's renderer: load, scale, subtract the vertex mean, place by the transform."""
    import trimesh

    mesh = trimesh.load(os.path.join(root, obj_path), force="mesh")
    mesh.apply_scale(scale)
    mesh.vertices -= np.mean(mesh.vertices, 0, keepdims=True)
    return mesh.apply_transform(T)
