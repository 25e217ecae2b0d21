"""Limits on what a file from outside may make a reader allocate, checked before anything is read.

* HDF5 (:func:`check_hdf5_sizes`, run by :func:`datagen.schema.check_file` on every file a reader
  opens): a dataset may declare at most :data:`MAX_DATASET_BYTES`, and one that declares more than
  :data:`RATIO_CHECK_BYTES` must not expand more than :data:`MAX_EXPANSION` times over what it
  stores. A declared shape with no data behind it (unallocated chunks read back as the fill
  value) or a compression bomb is refused naming the file and the dataset, in the time it takes
  to read the file's metadata, before a byte of it is decompressed.
* Meshes (:func:`check_mesh_header`): a PLY header's element counts must fit in the file's size.

No dataset this project writes comes near these limits (the largest, a scene's TSDF volume or a
label file's per-angle table, is tens of MB at the paper's sizes and expands at most a few
hundred times: mostly-zero trial counts).
"""

from __future__ import annotations

from pathlib import Path

MAX_DATASET_BYTES = 1 << 30  # 1 GiB declared for one dataset
RATIO_CHECK_BYTES = 64 << 20  # datasets declaring more than this ...
MAX_EXPANSION = 100  # ... may expand at most this many times over their stored bytes


class InputTooLarge(ValueError):
    """A file from outside declares more than a reader will allocate for it. Names the file."""


def check_hdf5_sizes(f, path=None) -> None:
    """Refuse an open HDF5 file any of whose datasets declares an absurd size (see above)."""
    import h5py

    name = path or getattr(f, "filename", "?")
    problems: list[str] = []

    def visit(key, obj):
        if problems or not isinstance(obj, h5py.Dataset):
            return
        declared = int(obj.size) * int(obj.dtype.itemsize)
        if declared > MAX_DATASET_BYTES:
            problems.append(
                f"dataset {key} declares shape {obj.shape} of {obj.dtype} ({declared:,} bytes), above "
                f"the {MAX_DATASET_BYTES:,} a reader allocates for one dataset"
            )
            return
        if declared > RATIO_CHECK_BYTES:
            stored = int(obj.id.get_storage_size())
            if declared > MAX_EXPANSION * max(stored, 1):
                problems.append(
                    f"dataset {key} declares {declared:,} bytes but stores {stored:,} (expands "
                    f"{declared / max(stored, 1):,.0f} times, above {MAX_EXPANSION}): a compression bomb "
                    f"or a declared shape with no data behind it"
                )

    f.visititems(visit)
    if problems:
        raise InputTooLarge(f"{name}: {problems[0]}; refused before reading it")


PLY_MIN_BYTES = {
    "char": 1,
    "uchar": 1,
    "int8": 1,
    "uint8": 1,
    "short": 2,
    "ushort": 2,
    "int16": 2,
    "uint16": 2,
    "int": 4,
    "uint": 4,
    "int32": 4,
    "uint32": 4,
    "float": 4,
    "float32": 4,
    "double": 8,
    "float64": 8,
}


def check_mesh_header(path: str | Path) -> str | None:
    """Why a mesh file's header cannot be true, or None: a PLY's declared elements must fit in the
    file (binary: each element at least the bytes of its fixed properties, a list at least its
    count's; ASCII: at least two characters per value). Reads at most the first 64 kB."""
    p = Path(path)
    if p.suffix.lower() != ".ply":
        return None
    size = p.stat().st_size
    with open(p, "rb") as fh:
        head = fh.read(65536)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        return None  # not a PLY header this check understands: the parser decides
    binary, need = False, 0
    element: list = []  # [count, bytes per element]
    for line in head[:end].decode("ascii", "replace").splitlines():
        words = line.split()
        if not words:
            continue
        if words[0] == "format" and len(words) > 1:
            binary = words[1].startswith("binary")
        elif words[0] == "element" and len(words) == 3 and words[2].isdigit():
            if element:
                need += element[0] * max(element[1], 1)
            element = [int(words[2]), 0]
        elif words[0] == "property" and element:
            kind = words[2] if words[1] == "list" and len(words) > 2 else words[1]
            element[1] += PLY_MIN_BYTES.get(kind, 1) if binary else 2
    if element:
        need += element[0] * max(element[1], 1)
    if need > size:
        counts = ", ".join(w for w in head[:end].decode("ascii", "replace").splitlines() if w.startswith("element"))
        return f"its PLY header declares {counts} (at least {need:,} bytes), but the file holds {size:,} bytes"
    return None
