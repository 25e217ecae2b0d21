"""The HDF5 schema: version, root attributes, and the checks every reader makes.

One module for every HDF5 file the pipeline writes (analysis, labels, scene shards). The
datasets of each file kind are documented in ``docs/dataset-format.md``; a test keeps that
document and the ``DATASETS`` tables below in step.
"""
from __future__ import annotations

import datetime as _dt
from pathlib import Path

SCHEMA_VERSION = 1
PRODUCER = "datagen"

# Compression used for every array dataset (chunked automatically by h5py).
COMPRESSION = dict(compression="gzip", compression_opts=4, shuffle=True)

# kind -> {dataset path: (shape, dtype, meaning)}; kept in step with docs/dataset-format.md.
DATASETS: dict[str, dict[str, tuple[str, str, str]]] = {
    "analysis": {
        "p1": ("(N,3)", "float32", "contact, object frame, m"),
        "p2": ("(N,3)", "float32", "matched contact along -n1, object frame, m"),
        "n1": ("(N,3)", "float32", "outward unit normal at p1, object frame"),
        "n2": ("(N,3)", "float32", "outward unit normal at p2, object frame"),
        "width_m": ("(N,)", "float32", "|p2 - p1|, m"),
        "antipodal": ("(N,)", "float32", "|cos a1| * |cos a2|"),
        "analytic_ok": ("(N,)", "bool", "antipodal >= threshold and width within the opening"),
        "approach_angles": ("(A,)", "float32", "approach angles about the grasp axis, rad"),
        "collision_free": ("(N,A)", "bool", "hand free of the object at that approach"),
        "source": ("(N,)", "uint8", "how p2 was matched: 0 ray along -n1, 1 ray inside the friction cone around -n1"),
    },
    "labels": {   # plus every "analysis" dataset, copied
        "physics/trials": ("(N,A)", "uint8", "valid physical trials run at (pair, angle)"),
        "physics/success": ("(N,A)", "uint8", "successful trials among them"),
        "physics/invalid": ("(N,A)", "uint8", "trials marked invalid (MuJoCo warning or non-finite state)"),
        "physics/angle_quality": ("(N,A)", "float32", "success / trials at (pair, angle); NaN where not tried"),
        "physics/alt_trials": ("(N,A)", "uint8", "valid trials under the comparison contact model (same trials)"),
        "physics/alt_success": ("(N,A)", "uint8", "successful trials under the comparison contact model"),
        "physics/angle_flip": ("(N,A)", "bool", "tried under both contact models and the candidate's verdict differs"),
        "quality": ("(N,)", "float32", "successes / valid trials over all the pair's tried angles; NaN untried"),
        "quality_best": ("(N,)", "float32", "best success fraction over the pair's tried angles; NaN untried"),
        "label": ("(N,)", "bool", "quality >= label.quality_threshold (False where untried)"),
        "tried": ("(N,)", "bool", "the pair has at least one valid trial (quality finite)"),
        "stratum": ("(N,)", "uint8", "budget stratum the pair was drawn in: 0 analytic, 1 near_miss, 2 below, "
                                     "3 cone; 255 not drawn"),
        "alt_label": ("(N,)", "bool", "the label under the comparison contact model"),
        "model_flip": ("(N,)", "bool", "tried under both contact models and the labels differ"),
    },
    # one group per scene: /<scene_id>/<name>
    "scenes": {
        "objects/id": ("(K,)", "str", "object id in the set's catalog"),
        "objects/T_world_object": ("(K,4,4)", "float64", "settled object pose, world <- object (COM frame), m"),
        "objects/scale": ("(K,)", "float32", "scale applied to the object's source geometry"),
        "camera/K": ("(3,3)", "float64", "pinhole intrinsics, pixels"),
        "camera/T_world_camera": ("(F,4,4)", "float64", "camera poses, OpenCV convention (x right, y down, z forward), m"),
        "camera/depth": ("(F,H,W)", "float16", "depth frames as fused (noisy), m along z, 0 = no return; optional"),
        "volume/tsdf": ("(V,X,Y,Z)", "float16", "TSDF in truncation units [-1,1], >0 free, <0 inside, index x,y,z"),
        "volume/weight": ("(V,X,Y,Z)", "uint8", "frames that observed the voxel, 0 = unobserved"),
        "volume/frames": ("(V,)", "int16", "frames fused into each kept volume"),
        "pairs/p1": ("(M,3)", "float32", "contact, world frame, m"),
        "pairs/p2": ("(M,3)", "float32", "matched contact, world frame, m"),
        "pairs/n1": ("(M,3)", "float32", "outward unit normal at p1, world frame"),
        "pairs/n2": ("(M,3)", "float32", "outward unit normal at p2, world frame"),
        "pairs/object": ("(M,)", "int16", "index into objects/"),
        "pairs/label": ("(M,)", "uint8", "1 positive (kind 0), 0 negative"),
        "pairs/kind": ("(M,)", "uint8", "0 positive, 1 physically failed, 2 no physically good approach free in the scene, 3 re-paired"),
        "pairs/quality": ("(M,)", "float32", "physical success fraction (0 for re-paired)"),
        "pairs/observed": ("(V,M)", "bool", "both contacts on the fused surface of volume v"),
        "pairs/approach_free": ("(M,A)", "bool", "hand free of the whole scene at approach angle a"),
        "pairs/approach_angles": ("(A,)", "float32", "approach angles about the grasp axis, rad"),
    },
}


class SchemaError(ValueError):
    """A file does not follow the schema this reader knows."""


def root_attrs(kind: str, config_hash: str, **extra) -> dict:
    return {
        "schema_version": SCHEMA_VERSION,
        "producer": PRODUCER,
        "kind": kind,
        "config_hash": config_hash,
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        **extra,
    }


def write_root_attrs(f, kind: str, config_hash: str, **extra) -> None:
    for k, v in root_attrs(kind, config_hash, **extra).items():
        f.attrs[k] = v


def check_file(f, kind: str | None = None, path: str | Path | None = None) -> None:
    """Refuse a file whose ``schema_version`` (or kind) this reader does not know."""
    name = path or getattr(f, "filename", "?")
    if "schema_version" not in f.attrs:
        raise SchemaError(f"{name}: no schema_version attribute; not a file written by {PRODUCER}")
    version = int(f.attrs["schema_version"])
    if version != SCHEMA_VERSION:
        raise SchemaError(
            f"{name}: schema_version {version} is not supported (this reader knows {SCHEMA_VERSION}); "
            f"regenerate the data or use a matching version of {PRODUCER}"
        )
    if kind is not None:
        got = f.attrs.get("kind")
        got = got.decode() if isinstance(got, bytes) else got
        if got != kind:
            raise SchemaError(f"{name}: file kind {got!r}, expected {kind!r}")


def open_checked(path: str | Path, kind: str | None = None, mode: str = "r"):
    """h5py.File opened for reading after the schema check (closes the file on failure)."""
    import h5py

    f = h5py.File(path, mode)
    try:
        check_file(f, kind, path)
    except Exception:
        f.close()
        raise
    return f


def write_array(group, name: str, data, compress: bool = True, **kwargs):
    """Create a dataset, compressed when it is an array of more than a few elements."""
    import numpy as np

    data = np.asarray(data)
    if compress and data.ndim > 0 and data.size >= 64:
        return group.create_dataset(name, data=data, **COMPRESSION, **kwargs)
    return group.create_dataset(name, data=data, **kwargs)
