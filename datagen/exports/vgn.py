"""``stage=export format=vgn``: our scenes in the public layout of VGN (Breyer et al., CoRL 2020).

The grid, the grasps as (voxel, quaternion, width) and their labels are the core's VGN
representation (:mod:`datagen.vgngrid`, the same the VGN network trains on); this module writes
them as VGN's raw dataset.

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
from pathlib import Path

import numpy as np

from datagen.fileio import atomic_output, write_json_atomic
from datagen.shards import ShardReader
from datagen.vgngrid import RESOLUTION, VGNGrid, grasp_to_voxel, grid_for_volume, resample_tsdf, scene_grasps

FORMAT_VERSION = 2  # 2: one row per tried (pair, approach angle) where the label files are found
CSV_COLUMNS = ("scene_id", "qx", "qy", "qz", "qw", "x", "y", "z", "width", "label")
OPEN3D_BAND = 0.98  # Open3D exports voxels with |tsdf| below this (VGN's grid input)


def vgn_grid_values(tsdf_grid: np.ndarray, observed: np.ndarray | None = None) -> np.ndarray:
    """Our resampled TSDF -> the values of VGN's grid: (t + 1) / 2 in the observed band, else 0."""
    t = np.asarray(tsdf_grid, dtype=np.float32)
    band = np.abs(t) < OPEN3D_BAND
    if observed is not None:
        band &= np.asarray(observed) > 0.5
    return np.where(band, 0.5 * (t + 1.0), 0.0).astype(np.float32)


# --------------------------------------------------------------------------- the export
def scene_record(
    g, scene_id: str, max_opening_m: float, resolution: int = RESOLUTION, labels_dir=None, threshold: float = 0.5
) -> tuple[np.ndarray, list, VGNGrid, int]:
    """(grid (1,R,R,R) float32 in VGN's values, CSV rows, the grid, the grasps before leaving
    out) of a scene's last volume.
    Grasps whose centre is outside the cube or whose width exceeds ``max_opening_m`` (re-paired
    contacts can be) are left out. ``labels_dir``: the per-angle rule (:func:`datagen.vgngrid.scene_grasp_table`)."""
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
    ``labels_dir``: one grasp per tried (pair, approach angle) (:func:`datagen.vgngrid.scene_grasp_table`)."""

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
