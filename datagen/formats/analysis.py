"""The analysis file (stage=analyze): ``write`` and ``read`` side by side, checked against
``DATASETS["analysis"]`` of :mod:`datagen.schema` (docs/dataset-format.md, section analysis)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from datagen.formats import Record, read_file, table, write_file

KIND = "analysis"
# what a reader of an analysis file cannot do without
REQUIRED = ("p1", "p2", "width_m", "analytic_ok", "approach_angles", "collision_free")


def cast(result: dict) -> dict[str, np.ndarray]:
    """The schema datasets of an analysis result, as the schema's dtypes (geometry (N,3),
    ``collision_free`` (N,A))."""
    spec = table(KIND)
    out = {k: np.asarray(result[k], dtype=spec[k][1]) for k in spec if k in result}
    for k in ("p1", "p2", "n1", "n2"):
        if k in out:
            out[k] = out[k].reshape(-1, 3)
    if "collision_free" in out:
        out["collision_free"] = out["collision_free"].reshape(len(out["p1"]), len(out["approach_angles"]))
    return out


def write(path: str | Path, data: dict, attrs: dict) -> Path:
    """Write one analysis file atomically; ``data`` must already follow the schema (see
    :func:`cast`), ``attrs`` holds ``config_hash`` and the run's attributes."""
    return write_file(path, KIND, data, attrs)


def read(path: str | Path, keys=None, required=None) -> Record:
    """The file's checked arrays and root attributes: ``keys``, default every schema dataset it
    holds; ``required`` (default ``keys``, or ``REQUIRED`` when reading everything) must be there."""
    return read_file(path, KIND, keys, required, REQUIRED)
