"""datagen: physically validated contact-grasp datasets, the CPN detector and its evaluation."""

import os as _os

__version__ = "0.1.0"

# Offscreen rendering backend: must be chosen before mujoco is first imported, in every
# process (workers import this package first). EGL uses the GPU when one is present and Mesa's
# software rasteriser otherwise; set MUJOCO_GL=osmesa to force the pure-software path.
_os.environ.setdefault("MUJOCO_GL", "egl")
if _os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
    _os.environ.setdefault("PYOPENGL_PLATFORM", _os.environ["MUJOCO_GL"])

# The Python API (datagen/api.py), loaded on first use so that `import datagen` stays light.
_LAZY = {
    "load_dataset": "datagen.api",
    "detect": "datagen.api",
    "run": "datagen.api",
    "VolumePairDataset": "training.dataset",
    "UsageError": "datagen.hydra_cli",
}
__all__ = ["__version__", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'datagen' has no attribute {name!r}")
