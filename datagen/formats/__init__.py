"""One module per HDF5 file kind, the reader beside the writer: :mod:`.analysis`, :mod:`.labels`
(scene shards: :mod:`datagen.shards`).

:func:`check_arrays` is the one validator of a file's arrays against the ``DATASETS`` table of
:mod:`datagen.schema`: every writer calls it before writing, every reader (and stage=verify)
after reading, so a shape or dtype is declared once. Library code: it imports only numpy, h5py,
:mod:`datagen.schema` and :mod:`datagen.fileio`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from datagen.fileio import atomic_output, hdf5_file
from datagen.schema import DATASETS, SchemaError, open_checked, write_array, write_root_attrs


class DatasetError(SchemaError):
    """A dataset is missing, unknown, or off the schema's shape or dtype (the file's version and
    kind are fine)."""


def table(kind: str) -> dict[str, tuple[str, str, str]]:
    """Every dataset a file of ``kind`` may hold: name -> (shape, dtype, meaning). A labels file
    holds every analysis dataset too."""
    if kind == "labels":
        return {**DATASETS["analysis"], **DATASETS["labels"]}
    return DATASETS[kind]


def parse_shape(spec: str) -> tuple[str | int, ...]:
    """``"(N,3)"`` -> ``("N", 3)``; ``"()"`` -> ``()``."""
    inner = spec.strip().strip("()").replace(" ", "")
    return tuple(int(t) if t.isdigit() else t for t in inner.split(",") if t)


def _dtype_ok(dtype: np.dtype, want: str) -> bool:
    if want == "str":
        return dtype.kind in "OSU"
    return dtype == np.dtype(want)


def check_arrays(kind: str, arrays: dict, name: str) -> dict[str, int]:
    """Check ``arrays`` (dataset name -> array) against the schema table of ``kind``: a known
    name, the declared dtype, the declared rank and fixed sizes, and one size per symbol
    (``N``, ``A``, ...) across all datasets. Raises :class:`DatasetError` naming ``name`` (the
    file) and the dataset; returns the symbol sizes."""
    spec = table(kind)
    sizes: dict[str, int] = {}
    seen: dict[str, str] = {}
    for key, value in arrays.items():
        if key not in spec:
            raise DatasetError(f"{name}: dataset {key} is not part of the {kind} schema")
        shape_spec, dtype, _ = spec[key]
        a = np.asarray(value) if not hasattr(value, "dtype") else value
        if not _dtype_ok(np.dtype(a.dtype), dtype):
            raise DatasetError(f"{name}: dataset {key} has dtype {a.dtype}, the schema says {dtype}")
        want = parse_shape(shape_spec)
        if len(a.shape) != len(want):
            raise DatasetError(f"{name}: dataset {key} has shape {tuple(a.shape)}, the schema says {shape_spec}")
        for got, w in zip(a.shape, want, strict=False):
            if isinstance(w, int):
                if got != w:
                    raise DatasetError(f"{name}: dataset {key} has shape {tuple(a.shape)}, the schema says {shape_spec}")
            elif sizes.setdefault(w, got) != got:
                raise DatasetError(
                    f"{name}: dataset {key} has shape {tuple(a.shape)}: {w} = {got}, but "
                    f"{seen[w]} has {w} = {sizes[w]} (schema {shape_spec})"
                )
            else:
                seen.setdefault(w, key)
    return sizes


def read_datasets(f, kind: str, name: str, keys=None, required=()) -> dict[str, np.ndarray]:
    """The datasets ``keys`` (default: every schema dataset the open file holds) of an open file,
    checked: the ``required`` ones present, all of them against the schema."""
    spec = table(kind)
    absent = [k for k in required if k not in f]
    if absent:
        raise DatasetError(f"{name}: missing dataset(s) {absent}")
    keys = [k for k in (spec if keys is None else keys) if k in f]
    arrays = {k: f[k][()] for k in keys}
    check_arrays(kind, arrays, name)
    return arrays


def decode_attrs(attrs) -> dict:
    return {k: (v.decode() if isinstance(v, bytes) else v) for k, v in attrs.items()}


@dataclass
class Record:
    """A file read back: its checked arrays and root attributes (``record["p1"]``)."""

    path: Path
    arrays: dict[str, np.ndarray]
    attrs: dict = field(default_factory=dict)

    def __getitem__(self, key: str) -> np.ndarray:
        return self.arrays[key]

    def __contains__(self, key: str) -> bool:
        return key in self.arrays


def write_file(path, kind: str, data: dict, attrs: dict) -> Path:
    """Check ``data`` against the schema of ``kind``, then write it atomically with the root
    attributes (``attrs`` holds ``config_hash`` and the kind's own attributes), each array
    through :func:`datagen.schema.write_array` (compressed beyond a few elements)."""
    path = Path(path)
    check_arrays(kind, data, str(path))
    extra = dict(attrs)
    config_hash = extra.pop("config_hash")
    with atomic_output(path) as tmp, hdf5_file(tmp) as f:
        write_root_attrs(f, kind, config_hash, **extra)
        for k, v in data.items():
            write_array(f, k, v)
    return path


def read_file(path, kind: str, keys=None, required=None, essentials=()) -> Record:
    """Open ``path`` after the schema check (version and kind) and read ``keys`` (default: every
    schema dataset it holds), checked by :func:`read_datasets`. ``required`` must be there; by
    default ``keys``, or the kind's ``essentials`` when reading everything. An unreadable file
    raises ``OSError`` naming it."""
    if required is None:
        required = tuple(essentials) if keys is None else tuple(keys)
    path = Path(path)
    try:
        with open_checked(path, kind) as f:
            arrays = read_datasets(f, kind, str(path), keys, required)
            attrs = decode_attrs(f.attrs)
    except OSError as e:  # h5py's messages (a flipped byte: "inflate() failed") name no file
        raise OSError(f"{path}: unreadable {kind} file ({str(e).splitlines()[0]})") from None
    return Record(path, arrays, attrs)
