"""Where each stage reads and writes, from the output root and the object set name."""

from __future__ import annotations

from pathlib import Path


def stage_dir(cfg, stage: str, name: str | None = None) -> Path:
    """<out>/<stage>/<set or run name>."""
    return Path(cfg.out) / stage / (name or cfg.objects.name)


def meshes_dir(cfg) -> Path:
    return stage_dir(cfg, "meshes")


def analysis_dir(cfg) -> Path:
    return stage_dir(cfg, "analysis")


def labels_dir(cfg) -> Path:
    return stage_dir(cfg, "labels")


def scenes_dir(cfg) -> Path:
    return stage_dir(cfg, "scenes")


def labels_beside(scenes_folder) -> Path:
    """The label files of a scenes folder in the standard layout: ``<out>/scenes/<set>`` ->
    ``<out>/labels/<set>`` (whether or not it exists)."""
    folder = Path(scenes_folder)
    return folder.parent.parent / "labels" / folder.name
