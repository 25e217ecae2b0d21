"""Batched collision checks of the parallel-jaw hand against an environment (see ``checker``)."""

from datagen.collision.checker import CheckStats, HandCollisionChecker, covering_radius, mesh_bvh, rot_y

__all__ = ["CheckStats", "HandCollisionChecker", "covering_radius", "mesh_bvh", "rot_y"]
