"""datagen: physically validated contact-grasp datasets, the CPN detector and its evaluation."""
import os as _os

__version__ = "0.1.0"

# Offscreen rendering backend: must be chosen before mujoco is first imported, in every
# process (workers import this package first). EGL uses the GPU when one is present and Mesa's
# software rasteriser otherwise; set MUJOCO_GL=osmesa to force the pure-software path.
_os.environ.setdefault("MUJOCO_GL", "egl")
if _os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
    _os.environ.setdefault("PYOPENGL_PLATFORM", _os.environ["MUJOCO_GL"])
