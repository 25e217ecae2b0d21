"""Shared set-up of the benchmarks: one-core runs and a small primitive object set.

Import it first (before numpy): it pins the BLAS/OpenMP thread pools to one thread so the
figures are per core, and puts the repository on the import path."""

from __future__ import annotations

import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# the repository first, ahead of this folder (the script's own, first on the path): else
# ``benchmarks/meshes.py`` would shadow the ``meshes`` package whenever the repository is on
# PYTHONPATH (which appends it after the script's folder)
sys.path[:] = [str(ROOT)] + [p for p in sys.path if Path(p or ".").resolve() != ROOT]

from datagen.runtime import SINGLE_THREAD_ENV  # noqa: E402  (standard library only: numpy not loaded yet)

for _v, _n in {**SINGLE_THREAD_ENV, "TBB_NUM_THREADS": "1"}.items():
    os.environ.setdefault(_v, _n)  # one core: "per core" figures (as the stage's workers run)


def build_objects(tmp: str, count: int):
    """The first ``count`` objects of the primitive set, built by stage=meshes into ``tmp``."""
    from datagen.config import Config, ObjectsConfig
    from datagen.paths import meshes_dir
    from datagen.stages import meshes as stage
    from datagen.catalog import load_catalog

    cfg = Config()
    cfg.out, cfg.progress = tmp, False
    cfg.executor.name = "serial"
    cfg.objects = ObjectsConfig(name="bench", kind="primitive", count=count)
    summary = stage.run(cfg)
    assert summary.ok == count, summary.lines()
    return load_catalog(meshes_dir(cfg))
