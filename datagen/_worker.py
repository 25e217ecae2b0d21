"""Set-up of a spawned worker process, imported before numpy or any native library loads.

Thread pools (OpenBLAS, OpenMP, MKL) read their size when the library is loaded, so the limits
must be in the environment first: the executor does the parallelism, one core per worker.

A worker dies with its driver: on Linux the kernel sends it SIGKILL when the parent exits
(``prctl(PR_SET_PDEATHSIG)``); everywhere a daemon thread checks the parent's pid and ends the
process once it has been re-parented. (A pool worker holds both ends of its call queue, so it
would never see end-of-file and would otherwise wait forever.)"""
import os
import signal
import sys
import threading

import datagen  # noqa: F401  (sets MUJOCO_GL before anything imports mujoco)

PR_SET_PDEATHSIG = 1
WATCH_INTERVAL_S = 0.5


def _die_with_parent_linux() -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _watch_parent(parent: int) -> None:
    import time

    while True:
        if os.getppid() != parent:
            os._exit(1)     # the driver is gone: nothing this worker finishes would be recorded
        time.sleep(WATCH_INTERVAL_S)


def watch_parent(parent: int | None = None) -> None:
    """End this process when ``parent`` (default: the current parent) exits."""
    parent = os.getppid() if parent is None else int(parent)
    _die_with_parent_linux()
    if os.getppid() != parent:       # the parent died before the request took effect
        os._exit(1)
    threading.Thread(target=_watch_parent, args=(parent,), name="parent-watch", daemon=True).start()


def init(parent: int | None = None) -> None:
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    watch_parent(parent)
