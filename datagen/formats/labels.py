"""The labels file (stage=label): the analysis datasets copied, plus the physics results;
``write`` and ``read`` side by side, checked against ``DATASETS["labels"]`` and
``DATASETS["analysis"]`` of :mod:`datagen.schema` (docs/dataset-format.md, section labels)."""

from __future__ import annotations

from pathlib import Path

from datagen.formats import Record, read_file, write_file

KIND = "labels"
REQUIRED = ("p1", "p2", "approach_angles", "physics/trials", "physics/success")


def write(path: str | Path, data: dict, attrs: dict) -> Path:
    """Write one labels file atomically: ``data`` holds the analysis arrays and the label arrays
    (``physics/*`` in the physics group), ``attrs`` holds ``config_hash`` and the run's
    attributes."""
    return write_file(path, KIND, data, attrs)


def read(path: str | Path, keys=None, required=None) -> Record:
    """The file's checked arrays and root attributes: ``keys``, default every schema dataset it
    holds; ``required`` (default ``keys``, or ``REQUIRED`` when reading everything) must be there."""
    return read_file(path, KIND, keys, required, REQUIRED)
