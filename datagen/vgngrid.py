"""The VGN representation of our scenes: a 40^3 TSDF grid and grasps as (voxel, quaternion, width).

The grid, the grasp <-> voxel conversion and the labelled grasps of a shard scene that the VGN
network (``training/vgn.py``) trains on and ``stage=export format=vgn``
(:mod:`datagen.exports.vgn`, the public layout of VGN, Breyer et al., CoRL 2020) writes.

**Grid.** VGN sees a cube of ``resolution``^3 voxels (40). Over a scene volume of shape
(X, Y, Z) at ``v`` m (:func:`grid_for_volume`) the cube has the volume's origin (its corner, 2
voxels below the tray floor) and side ``max(X, Y) * v``: the default and the paper volume
(0.384 x 0.384 x 0.288 m) give a 0.384 m cube of 9.6 mm voxels; the part above the volume's top
(0.288 m) is empty space. :func:`resample_tsdf` samples the scene's TSDF (truncation units,
unobserved = +1 as stored) trilinearly at the grid's voxel centres; samples outside the volume
are +1 (free).

**Grasps.** A grasp is a frame ``T_world_grasp`` (the project's hand frame: y the grasp axis
from p1 to p2, z the approach, x = y x z, origin the midpoint of the contacts, which is the
fingertip centre) and an opening ``width_m``. :func:`grasp_to_voxel` maps it to the voxel
holding its origin, its rotation as a unit quaternion ``(qx, qy, qz, qw)`` (scalar last, as
VGN and ``scipy.spatial.transform.Rotation`` write it) and the width; :func:`voxel_to_grasp`
goes back (origin at the voxel centre, so within half a voxel per axis). The hand is symmetric
under a half turn about its approach axis: q and q * Rz(pi) (:func:`half_turn`) are one grasp.

**Labels from our physics** (:func:`scene_grasp_table`). Per approach angle, where the set's
label files are beside the shards: every physically tried (pair, approach angle) of a scene's
pairs is one grasp, VGN's own unit (a hand pose tried in simulation and its outcome): centre
the pair's midpoint, rotation that angle's frame of the label file (``T_world_object @
grasp_frames(p1_obj, p2_obj, approach_angles)``), width the contact distance, positive where
that angle's success fraction reaches the threshold and the hand is free there in the scene
(the scene's candidates, :func:`datagen.candidates.scene_candidates`); re-paired
pairs once, negative. Per pair, without label files: each pair once, label ``pairs/label``
(kind 0 positive); its rotation about the grasp axis is the approach angle free in the scene
that comes nearest to straight down (:func:`pair_frames`); for a pair with no free angle or a
shard without ``pairs/approach_free``, the frame of angle 0 built in the world (the top-down
approach about the same axis).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datagen import candidates
from datagen import geometry as geo
from datagen.paths import labels_beside
from datagen.shards import made_with

RESOLUTION = 40


@dataclass(frozen=True)
class VGNGrid:
    """A cube of ``resolution``^3 voxels: voxel (i, j, k) has its centre at
    ``origin + (ijk + 0.5) * voxel_size_m`` (world, metres; the world's axes)."""

    origin: tuple
    voxel_size_m: float
    resolution: int = RESOLUTION

    @property
    def size_m(self) -> float:
        return self.voxel_size_m * self.resolution

    def centres(self) -> np.ndarray:
        """(R, R, R, 3) world voxel centres, index order x, y, z."""
        r = (np.arange(self.resolution) + 0.5) * self.voxel_size_m
        g = np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1)
        return g + np.asarray(self.origin, dtype=np.float64)

    def voxel_of(self, p_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N,3) world points -> (N,3) int64 voxel indices and (N,) bool inside the cube."""
        w = (np.asarray(p_world, dtype=np.float64) - np.asarray(self.origin)) / self.voxel_size_m
        ijk = np.floor(w).astype(np.int64)
        inside = np.all((ijk >= 0) & (ijk < self.resolution), axis=-1)
        return ijk, inside

    def centre_of(self, ijk: np.ndarray) -> np.ndarray:
        return np.asarray(self.origin) + (np.asarray(ijk, dtype=np.float64) + 0.5) * self.voxel_size_m


def grid_for_volume(origin, shape, voxel_size_m: float, resolution: int = RESOLUTION) -> VGNGrid:
    """The VGN cube over a scene volume: its corner, side ``max(X, Y) * voxel_size_m``."""
    side = max(int(shape[0]), int(shape[1])) * float(voxel_size_m)
    return VGNGrid(tuple(float(o) for o in np.asarray(origin, dtype=np.float64).reshape(3)), side / resolution, int(resolution))


def resample_tsdf(tsdf: np.ndarray, origin, voxel_size_m: float, grid: VGNGrid, weight=None):
    """The scene TSDF (X, Y, Z) trilinearly at the grid's voxel centres -> (R, R, R) float32.

    Samples outside the volume are +1 (free). With ``weight`` (X, Y, Z) also returns the
    observed fraction (trilinear weight of observed voxels) at the same points."""
    from scipy.ndimage import map_coordinates

    c = grid.centres().reshape(-1, 3)
    idx = (c - np.asarray(origin, dtype=np.float64)) / float(voxel_size_m) - 0.5  # voxel-centre index units
    shape = np.asarray(tsdf.shape)
    inside = np.all((idx >= -0.5) & (idx <= shape - 0.5), axis=1)
    coords = np.clip(idx, 0, shape - 1).T
    out = np.ones(len(c), dtype=np.float32)
    out[inside] = map_coordinates(np.asarray(tsdf, dtype=np.float32), coords[:, inside], order=1, mode="nearest")
    R = grid.resolution
    if weight is None:
        return out.reshape(R, R, R)
    seen = np.zeros(len(c), dtype=np.float32)
    seen[inside] = map_coordinates((np.asarray(weight) > 0).astype(np.float32), coords[:, inside], order=1, mode="nearest")
    return out.reshape(R, R, R), seen.reshape(R, R, R)


# --------------------------------------------------------------------------- grasps <-> voxels
def half_turn(quat: np.ndarray) -> np.ndarray:
    """(N,4) quaternions (x, y, z, w) -> q * Rz(pi): the same grasp, the fingers swapped."""
    from scipy.spatial.transform import Rotation

    return (Rotation.from_quat(quat) * Rotation.from_rotvec([0.0, 0.0, np.pi])).as_quat()


def grasp_to_voxel(T_world_grasp: np.ndarray, width_m: np.ndarray, grid: VGNGrid):
    """(N,4,4) grasp frames and (N,) widths -> voxel (N,3) int64, quaternion (N,4) (x, y, z, w),
    width (N,) float64 metres, inside (N,) bool (the origin lies in the cube)."""
    from scipy.spatial.transform import Rotation

    T = np.asarray(T_world_grasp, dtype=np.float64).reshape(-1, 4, 4)
    ijk, inside = grid.voxel_of(T[:, :3, 3])
    quat = Rotation.from_matrix(T[:, :3, :3]).as_quat() if len(T) else np.zeros((0, 4))
    return ijk, quat, np.asarray(width_m, dtype=np.float64).reshape(-1), inside


def voxel_to_grasp(ijk: np.ndarray, quat: np.ndarray, width_m: np.ndarray, grid: VGNGrid):
    """Inverse of :func:`grasp_to_voxel`: (N,4,4) frames at the voxel centres and (N,) widths.
    Quaternions need not be unit (a network's output): they are normalised."""
    from scipy.spatial.transform import Rotation

    q = np.asarray(quat, dtype=np.float64).reshape(-1, 4)
    R = Rotation.from_quat(q).as_matrix() if len(q) else np.zeros((0, 3, 3))
    return geo.make_transform(R, grid.centre_of(ijk)), np.asarray(width_m, dtype=np.float64).reshape(-1)


# --------------------------------------------------------------------------- labels of a shard scene
def pair_frames(g, rows: np.ndarray | None = None) -> np.ndarray:
    """(M,4,4) world grasp frames of a shard scene's pairs (rows), the rotation about the grasp
    axis chosen as the module docstring says."""
    P1 = g["pairs/p1"][()].astype(np.float64)
    P2 = g["pairs/p2"][()].astype(np.float64)
    rows = np.arange(len(P1)) if rows is None else np.asarray(rows, dtype=np.int64)
    p1, p2 = P1[rows], P2[rows]
    T = geo.grasp_frames(p1, p2, np.zeros(1))[:, 0]  # world top-down fallback
    if "pairs/approach_free" not in g or "pairs/approach_angles" not in g or len(rows) == 0:
        return T
    free = g["pairs/approach_free"][()].astype(bool)[rows]
    angles = g["pairs/approach_angles"][()].astype(np.float64)
    has = free.any(axis=1)
    if not has.any() or len(angles) == 0:
        return T
    sel = np.flatnonzero(has)
    T_wo = g["objects/T_world_object"][()].astype(np.float64)
    obj = g["pairs/object"][()].astype(np.int64)[rows][sel]
    T_ow = geo.invert(T_wo[obj])  # (S,4,4)
    p1o = np.einsum("sij,sj->si", T_ow[:, :3, :3], p1[sel]) + T_ow[:, :3, 3]
    p2o = np.einsum("sij,sj->si", T_ow[:, :3, :3], p2[sel]) + T_ow[:, :3, 3]
    frames = T_wo[obj][:, None] @ geo.grasp_frames(p1o, p2o, angles)  # (S,A,4,4) world
    down = np.where(free[sel], -frames[..., 2, 2], -np.inf)  # approach . (0,0,-1)
    a = np.argmax(down, axis=1)
    T[sel] = frames[np.arange(len(sel)), a]
    return T


def label_files_beside(scenes_folder, default_threshold: float = 0.5) -> tuple[Path | None, float]:
    """(label folder, threshold) of the per-angle rule for a folder of scene shards: the set's
    label files in the standard layout (:func:`datagen.paths.labels_beside`), or None where that
    folder does not exist, and the ``label.quality_threshold`` the shards were made with
    (``default_threshold`` where their config does not say)."""

    labels = labels_beside(scenes_folder)
    threshold = float(made_with(Path(scenes_folder), "label").get("quality_threshold", default_threshold))
    return (labels if labels.is_dir() else None), threshold


def scene_grasp_table(g, labels_dir=None, threshold: float = 0.5) -> dict:
    """Every labelled grasp of a shard scene (all its volumes): ``pair`` (G,) the shard pair
    row, ``T_world_grasp`` (G,4,4), ``width_m`` (G,), ``label`` (G,) uint8, ``kind`` (G,) uint8,
    ``angle`` (G,) int16 (the column of ``pairs/approach_free``; -1 for the per-pair rule).

    With ``labels_dir`` (the per-angle rule, the module docstring): every physically tried
    (pair, approach angle) of the label files, positive where that angle's success fraction
    reaches ``threshold`` and the hand is free there in the scene, and each re-paired pair once
    (:func:`datagen.candidates.scene_candidates`). Without: each pair once, label
    ``pairs/label``, in the frame of :func:`pair_frames`."""
    if labels_dir is not None:
        c = candidates.scene_candidates(g, Path(labels_dir), threshold)
        return {
            "pair": c["pair"].astype(np.int64),
            "T_world_grasp": c["frames"],
            "width_m": c["width"].astype(np.float64),
            "label": c["labels"].astype(np.uint8),
            "kind": c["kind"].astype(np.uint8),
            "angle": c["angle"].astype(np.int16),
        }
    M = len(g["pairs/label"])
    p1 = g["pairs/p1"][()].astype(np.float64)
    p2 = g["pairs/p2"][()].astype(np.float64)
    kind = g["pairs/kind"][()].astype(np.uint8) if "pairs/kind" in g else np.zeros(M, np.uint8)
    return {
        "pair": np.arange(M),
        "T_world_grasp": pair_frames(g),
        "width_m": np.linalg.norm(p2 - p1, axis=1),
        "label": g["pairs/label"][()].astype(np.uint8),
        "kind": kind,
        "angle": np.full(M, -1, np.int16),
    }


def scene_grasps(g, v: int, observed_only: bool = True, labels_dir=None, threshold: float = 0.5) -> dict:
    """The grasps of volume ``v`` of a shard scene group ``g`` (:func:`scene_grasp_table`, those
    whose pair is observed in ``v``): ``rows`` (N,) pair rows, ``T_world_grasp`` (N,4,4),
    ``width_m`` (N,), ``label`` (N,) uint8, ``kind`` (N,) uint8, ``angle`` (N,)."""
    t = scene_grasp_table(g, labels_dir, threshold)
    keep = g["pairs/observed"][v].astype(bool)[t["pair"]] if observed_only else np.ones(len(t["pair"]), bool)
    out = {k: val[keep] for k, val in t.items()}
    out["rows"] = out.pop("pair")
    return out
