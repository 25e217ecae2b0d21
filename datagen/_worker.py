"""Set-up of a spawned worker process, imported before numpy or any native library loads.

Thread pools (OpenBLAS, OpenMP, MKL) read their size when the library is loaded, so the limits
must be in the environment first: the executor does the parallelism, one core per worker."""
import os

import datagen  # noqa: F401  (sets MUJOCO_GL before anything imports mujoco)


def init() -> None:
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(var, "1")
