"""Files shipped with the package: the Hydra configs (``conf``), the default CPN checkpoint
(``checkpoints``) and the Franka hand's meshes (``assets``), found through the package.

An installed package (``pip install .``, a wheel) carries them inside ``datagen/`` as package
data (pyproject.toml maps the project's top-level ``conf/`` and ``checkpoints/`` there); a
source checkout used in place (``PYTHONPATH``, an editable install) has them at the top level of
the project. Standard library only.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

SOURCE_ROOT = Path(__file__).resolve().parent.parent


def package_data(name: str) -> Path:
    """The shipped folder ``name`` (``conf``, ``checkpoints``, ``assets``) as a filesystem path:
    the package's own copy when it has one, else the source checkout's top-level folder."""
    shipped = resources.files("datagen").joinpath(name)
    if shipped.is_dir():
        return Path(str(shipped))
    source = SOURCE_ROOT / name
    if source.is_dir():
        return source
    raise FileNotFoundError(
        f"datagen: the package data folder {name!r} is missing from {shipped} and {source}; reinstall the package"
    )
