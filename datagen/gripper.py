"""The parallel-jaw gripper model shared by analysis, labelling, scenes and evaluation.

Only the Franka hand is shipped (real meshes under ``datagen/assets/franka_hand``). Frames:

* hand frame ``h``: origin at the flange, z the approach axis, fingers slide along +-y;
* finger frame: the left finger sits at ``(0, +w/2, finger_base_z_m)``, the right one at
  ``(0, -w/2, finger_base_z_m)`` turned half a turn about z, ``w`` the opening width;
* grasp frame ``g`` (see :mod:`datagen.geometry`): the fingertip centre, i.e.
  ``T_grasp_hand = translation(0, 0, -fingertip_depth_m)``.

numpy only at import time; trimesh is imported where meshes are loaded.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache, lru_cache
from pathlib import Path

import numpy as np

from datagen import geometry as geo
from datagen.resources import package_data

ASSETS = package_data("assets") / "franka_hand"


@dataclass(frozen=True)
class Gripper:
    name: str = "franka"
    max_opening_m: float = 0.08  # both fingers fully open
    finger_travel_m: float = 0.04  # each finger
    finger_base_z_m: float = 0.0584  # finger bodies along the approach axis
    fingertip_depth_m: float = 0.1034  # fingertip centre along the approach axis
    finger_length_m: float = 0.054  # pad extent along z from the finger base
    finger_width_m: float = 0.021  # pad extent along x
    collision_dir: Path = ASSETS / "collision"
    visual_dir: Path = ASSETS / "visual"

    @property
    def T_grasp_hand(self) -> np.ndarray:
        """Hand frame in the grasp frame (4,4)."""
        return geo.translation([0.0, 0.0, -self.fingertip_depth_m])

    def hand_poses(self, T_ref_grasp: np.ndarray) -> np.ndarray:
        """(...,4,4) grasp frames -> (...,4,4) hand frames in the same reference frame."""
        return np.asarray(T_ref_grasp) @ self.T_grasp_hand

    def finger_transforms(self, width_m) -> tuple[np.ndarray, np.ndarray]:
        """T_hand_leftfinger, T_hand_rightfinger for opening widths (...) -> (...,4,4) each."""
        w = np.clip(np.asarray(width_m, dtype=np.float64), 0.0, self.max_opening_m)
        half = 0.5 * w
        zeros = np.zeros_like(half)
        base = np.full_like(half, self.finger_base_z_m)
        left = geo.translation(np.stack([zeros, half, base], -1))
        R_flip = np.diag([-1.0, -1.0, 1.0])
        right = geo.make_transform(np.broadcast_to(R_flip, half.shape + (3, 3)), np.stack([zeros, -half, base], -1))
        return left, right

    def mesh_paths(self, kind: str = "collision") -> dict[str, Path]:
        d = self.collision_dir if kind == "collision" else self.visual_dir
        return {"hand": d / "hand.stl", "finger": d / "finger.stl"}

    def surface_points(self, width_m: float, spacing_m: float = 0.005) -> np.ndarray:
        """Points on the collision surfaces of palm and both fingers in the hand frame (P,3).

        Used to test a pose against a TSDF: every point must lie in free space."""
        return _surface_points(self, float(width_m), float(spacing_m))


@cache
def collision_meshes(gripper: Gripper = Gripper()):
    """trimesh meshes (hand, finger) of the collision geometry, each in its own frame."""
    import trimesh

    paths = gripper.mesh_paths("collision")
    return trimesh.load(paths["hand"], force="mesh"), trimesh.load(paths["finger"], force="mesh")


@lru_cache(maxsize=64)
def _surface_points(gripper: Gripper, width_m: float, spacing_m: float) -> np.ndarray:
    import trimesh

    hand, finger = collision_meshes(gripper)
    pts = []
    for mesh, T in (
        (hand, np.eye(4)),
        (finger, gripper.finger_transforms(width_m)[0]),
        (finger, gripper.finger_transforms(width_m)[1]),
    ):
        count = max(16, int(np.ceil(mesh.area / spacing_m**2)))
        # Even spacing (deterministic seed) so the check is reproducible.
        samples, _ = trimesh.sample.sample_surface_even(mesh, count, seed=0)
        pts.append(geo.transform_points(T, np.vstack([samples, mesh.vertices])))
    return np.ascontiguousarray(np.vstack(pts), dtype=np.float64)


def get_gripper(name: str = "franka", **overrides) -> Gripper:
    if name != "franka":
        raise ValueError(f"gripper.name: unknown gripper {name!r}; available: ['franka']")
    return Gripper(**overrides)
