"""The VGN representation of our scenes: a 40^3 TSDF grid and grasps as (voxel, quaternion, width),
and ``stage=export format=vgn``, the public layout of VGN (Breyer et al., CoRL 2020).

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
(the scene export's candidates, :func:`datagen.exports.scenes.scene_candidates`); re-paired
pairs once, negative. Per pair, without label files: each pair once, label ``pairs/label``
(kind 0 positive); its rotation about the grasp axis is the approach angle free in the scene
that comes nearest to straight down (:func:`pair_frames`); for a pair with no free angle or a
shard without ``pairs/approach_free``, the frame of angle 0 built in the world (the top-down
approach about the same axis).

**Export layout** (``<out>/export/vgn/<set>/``), VGN's raw dataset as ``vgn/io.py`` reads it:
``scenes/<scene_id>.npz`` with ``grid`` (1, 40, 40, 40) float32, ``grasps.csv`` with the
columns :data:`CSV_COLUMNS` (``scene_id, qx, qy, qz, qw, x, y, z, width, label``: positions in
metres in the grid's frame, the cube's corner at the origin and the world's axes; width in
metres; label 0/1) and ``setup.json`` (``size``, the cube's side in m, ``max_opening_width``,
``finger_depth``, and our ``origin_world`` and volume). The grid follows Open3D's voxel export
that VGN reads: ``(tsdf + 1) / 2`` where the voxel was observed and |tsdf| < 0.98, 0 elsewhere
(the band is our volume's truncation, not VGN's 4 voxels). The scene's last volume (most frames)
is exported with the pairs observed in it (less those wider than the max opening or centred
outside the cube: ``left_out`` in the counts). ``shards/<shard>.json`` and ``shards/<shard>.csv``
are the resumable units' outputs; ``grasps.csv`` is their concatenation in shard order.
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datagen import geometry as geo
from datagen.exports.scenes import made_with, scene_candidates
from datagen.fileio import atomic_output, write_json_atomic
from datagen.gripper import Gripper
from datagen.paths import labels_beside
from datagen.shards import ShardReader

RESOLUTION = 40
FORMAT_VERSION = 2  # 2: one row per tried (pair, approach angle) where the label files are found
CSV_COLUMNS = ("scene_id", "qx", "qy", "qz", "qw", "x", "y", "z", "width", "label")
OPEN3D_BAND = 0.98  # Open3D exports voxels with |tsdf| below this (VGN's grid input)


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


def vgn_grid_values(tsdf_grid: np.ndarray, observed: np.ndarray | None = None) -> np.ndarray:
    """Our resampled TSDF -> the values of VGN's grid: (t + 1) / 2 in the observed band, else 0."""
    t = np.asarray(tsdf_grid, dtype=np.float32)
    band = np.abs(t) < OPEN3D_BAND
    if observed is not None:
        band &= np.asarray(observed) > 0.5
    return np.where(band, 0.5 * (t + 1.0), 0.0).astype(np.float32)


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


def scene_grasp_table(g, labels_dir=None, threshold: float = 0.5, gripper=None) -> dict:
    """Every labelled grasp of a shard scene (all its volumes): ``pair`` (G,) the shard pair
    row, ``T_world_grasp`` (G,4,4), ``width_m`` (G,), ``label`` (G,) uint8, ``kind`` (G,) uint8,
    ``angle`` (G,) int16 (the column of ``pairs/approach_free``; -1 for the per-pair rule).

    With ``labels_dir`` (the per-angle rule, the module docstring): every physically tried
    (pair, approach angle) of the label files, positive where that angle's success fraction
    reaches ``threshold`` and the hand is free there in the scene, and each re-paired pair once
    (:func:`datagen.exports.scenes.scene_candidates`). Without: each pair once, label
    ``pairs/label``, in the frame of :func:`pair_frames`."""
    if labels_dir is not None:
        c = scene_candidates(g, Path(labels_dir), threshold, gripper or Gripper())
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


# --------------------------------------------------------------------------- the export
def scene_record(
    g, scene_id: str, max_opening_m: float, resolution: int = RESOLUTION, labels_dir=None, threshold: float = 0.5
) -> tuple[np.ndarray, list, VGNGrid, int]:
    """(grid (1,R,R,R) float32 in VGN's values, CSV rows, the grid, the grasps before leaving
    out) of a scene's last volume.
    Grasps whose centre is outside the cube or whose width exceeds ``max_opening_m`` (re-paired
    contacts can be) are left out. ``labels_dir``: the per-angle rule (:func:`scene_grasp_table`)."""
    vol = g["volume"]
    v = len(vol["frames"]) - 1
    tsdf = vol["tsdf"][v].astype(np.float32)
    weight = vol["weight"][v] if "weight" in vol else None
    origin = np.asarray(vol.attrs["origin"], dtype=np.float64)
    voxel = float(vol.attrs["voxel_size_m"])
    grid = grid_for_volume(origin, tsdf.shape, voxel, resolution)
    res = resample_tsdf(tsdf, origin, voxel, grid, weight)
    t, seen = res if weight is not None else (res, None)
    values = vgn_grid_values(t, seen)[None]
    gr = scene_grasps(g, v, labels_dir=labels_dir, threshold=threshold)
    ijk, quat, width, inside = grasp_to_voxel(gr["T_world_grasp"], gr["width_m"], grid)
    pos = gr["T_world_grasp"][:, :3, 3] - np.asarray(grid.origin)
    rows = [
        (scene_id, *(float(x) for x in quat[i]), *(float(x) for x in pos[i]), float(width[i]), int(gr["label"][i]))
        for i in np.flatnonzero(inside & (width > 0) & (width <= max_opening_m))
    ]
    return values, rows, grid, len(gr["rows"])


def _csv_text(rows: list, header: bool) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    if header:
        w.writerow(CSV_COLUMNS)
    for r in rows:
        w.writerow([r[0]] + [f"{x:.9g}" for x in r[1:9]] + [int(r[9])])
    return buf.getvalue()


def export_shard(shard: Path, root: Path, csv_path: Path, max_opening_m: float, labels_dir=None, threshold: float = 0.5) -> dict:
    """Every scene of a shard -> ``scenes/<scene_id>.npz``; its grasps -> ``csv_path`` (no header).
    ``labels_dir``: one grasp per tried (pair, approach angle) (:func:`scene_grasp_table`)."""

    counts = {"scenes": 0, "grasps": 0, "positive_grasps": 0, "negative_grasps": 0, "left_out": 0}
    rows_all: list = []
    with ShardReader(shard) as r:
        for sid in r.scene_ids:
            g = r.file[sid]
            values, rows, _, total = scene_record(g, sid, max_opening_m, labels_dir=labels_dir, threshold=threshold)
            with atomic_output(Path(root) / "scenes" / f"{sid}.npz") as tmp, open(tmp, "wb") as fh:
                np.savez_compressed(fh, grid=values)
            counts["left_out"] += total - len(rows)
            counts["scenes"] += 1
            counts["grasps"] += len(rows)
            counts["positive_grasps"] += sum(int(x[9]) for x in rows)
            rows_all += rows
    counts["negative_grasps"] = counts["grasps"] - counts["positive_grasps"]
    with atomic_output(csv_path) as tmp:
        Path(tmp).write_text(_csv_text(rows_all, header=False))
    return counts


def write_table(root: Path, parts: list) -> int:
    """``grasps.csv``: the header and the per-shard parts in order; returns the row count."""

    n = 0
    with atomic_output(Path(root) / "grasps.csv") as tmp, open(tmp, "w") as out:
        out.write(",".join(CSV_COLUMNS) + "\n")
        for p in parts:
            text = Path(p).read_text()
            n += text.count("\n")
            out.write(text)
    return n


def write_setup(root: Path, cfg, grid: VGNGrid, summary, labels: str = "pair") -> None:
    """``setup.json``: VGN's setup keys plus what a reader needs to place the grid in our world."""

    gripper = cfg.gripper.model()
    write_json_atomic(
        Path(root) / "setup.json",
        {
            "format": "vgn",
            "format_version": FORMAT_VERSION,
            "size": grid.size_m,
            "resolution": grid.resolution,
            "voxel_size_m": grid.voxel_size_m,
            "origin_world": list(grid.origin),
            "max_opening_width": float(gripper.max_opening_m),
            "finger_depth": float(gripper.finger_length_m),
            "columns": list(CSV_COLUMNS),
            "labels": labels,
            "object_set": cfg.objects.name,
            "config_hash": cfg.hash("export"),
            "counts": summary.counts,
        },
    )


# --------------------------------------------------------------------------- the check
def check_scene_file(path: Path, problems: list, resolution: int = RESOLUTION) -> dict:
    """A ``scenes/<id>.npz``: one ``grid`` (1,R,R,R) float32 with values in [0, 1]."""
    with np.load(path, allow_pickle=False) as z:
        keys = list(z.files)
        grid = z["grid"] if "grid" in keys else None
    if grid is None:
        problems.append(f"no array 'grid' (has {keys})")
        return {"files": 1}
    if grid.shape != (1, resolution, resolution, resolution) or grid.dtype != np.float32:
        problems.append(f"grid: shape {grid.shape} {grid.dtype}, expected (1, {resolution}, {resolution}, {resolution}) float32")
    elif not np.isfinite(grid).all() or grid.min() < 0 or grid.max() > 1:
        problems.append(f"grid: values outside [0, 1] (min {grid.min():.3g}, max {grid.max():.3g})")
    elif not (grid > 0).any():
        problems.append("grid: no observed surface voxel")
    return {"files": 1, "scenes": 1}


def check_table(path: Path, root: Path, problems: list) -> dict:
    """``grasps.csv``: the columns in VGN's order, every scene id a file, unit quaternions,
    positions inside the cube (``setup.json``), widths in (0, max opening], labels 0/1."""
    counts: dict = {"files": 1}
    with open(path, newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        rows = list(reader)
    if header is None or tuple(header) != CSV_COLUMNS:
        problems.append(f"columns {header}, expected {list(CSV_COLUMNS)}")
        return counts
    try:
        setup = json.loads((Path(root) / "setup.json").read_text())
    except (OSError, ValueError):
        problems.append("setup.json is missing or unreadable")
        return counts
    if not rows:
        problems.append("no grasps")
        return counts
    try:
        num = np.array([[float(x) for x in r[1:10]] for r in rows], dtype=np.float64)
    except (ValueError, IndexError):
        problems.append("a row is not scene_id followed by 9 numbers")
        return counts
    ids = sorted({r[0] for r in rows})
    missing = [s for s in ids if not (Path(root) / "scenes" / f"{s}.npz").is_file()]
    if missing:
        problems.append(f"{len(missing)} scene id(s) without scenes/<id>.npz, e.g. {missing[0]}")
    qn = np.linalg.norm(num[:, 0:4], axis=1)
    if np.abs(qn - 1).max() > 1e-5:
        problems.append(f"quaternions off unit length by up to {np.abs(qn - 1).max():.2g}")
    size = float(setup["size"])
    pos = num[:, 4:7]
    if (pos < 0).any() or (pos > size).any():
        problems.append(f"{int(((pos < 0) | (pos > size)).any(axis=1).sum())} position(s) outside the {size} m cube")
    w = num[:, 7]
    if (w <= 0).any() or (w > float(setup["max_opening_width"]) + 1e-9).any():
        problems.append("widths outside (0, max_opening_width]")
    lab = num[:, 8]
    if not np.isin(lab, (0, 1)).all():
        problems.append("labels other than 0 and 1")
    counts.update(grasps=len(rows), positive_grasps=int((lab == 1).sum()), negative_grasps=int((lab == 0).sum()))
    if counts["positive_grasps"] == 0 or counts["negative_grasps"] == 0:
        problems.append("only one class of labels")
    return counts
