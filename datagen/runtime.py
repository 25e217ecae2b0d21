"""Devices and CPU threads: the one place that decides how many cores and which device a run uses.

Standard library only (torch is imported inside :func:`resolve_device`), so a worker process can
apply the thread policy before any native library loads.

Policy:

* local worker processes: at most two per core and one per unit (:func:`local_workers`); each
  runs its native thread pools (OpenMP, MKL, OpenBLAS, Mesa's software rasteriser) with one thread (:data:`SINGLE_THREAD_ENV`),
  since the processes already use the cores;
* torch intra-op threads of a training run: ``train.threads`` or half the usable cores
  (:func:`cpu_threads`); of a worker that fuses or evaluates: its share (:func:`share_threads`);
* devices: ``auto`` is CUDA when torch sees one, else the CPU; asking for ``cuda`` without one
  is refused naming the config key (:func:`resolve_device`).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

# environment of a worker process: one thread per native pool (set before numpy/torch load).
# LP_NUM_THREADS is Mesa's software rasteriser (llvmpipe, the offscreen renderer without a GPU):
# 0 rasterises in the calling thread instead of handing every frame to a pool of one thread per
# core (the same depth, byte for byte; on 2 busy cores 5.4 instead of 7.7 ms a 640x480 frame).
# A GPU's EGL driver ignores it.
SINGLE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "LP_NUM_THREADS": "0"}


def cpu_count() -> int:
    """Cores this process may run on (its affinity mask where the platform has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def local_workers(requested: int, units: int | None = None) -> int:
    """Worker processes for this machine: ``requested`` (0: one per core), at most two per core
    (more only adds memory and contention) and at most one per unit."""
    n = min(requested or cpu_count(), 2 * cpu_count())
    return max(1, min(n, units) if units else n)


def single_threaded_workers() -> None:
    """Set one thread per native pool for this process (unless the user set a count)."""
    for var, value in SINGLE_THREAD_ENV.items():
        os.environ.setdefault(var, value)


def cpu_threads(threads: int = 0) -> int:
    """torch intra-op threads: ``threads``, or for 0 half the usable cores (at least 1).

    Measured on a 2-core machine shared with other jobs: one thread trained 2.7 volumes/s, two
    threads 0.36 (OpenMP threads spin-waiting on each other when cores are oversubscribed); the
    DataLoader workers need some CPU too. Set ``train.threads`` on a dedicated machine."""
    return int(threads) if threads else max(1, cpu_count() // 2)


def share_threads(workers: int) -> int:
    """torch threads of one of ``workers`` processes sharing this machine's cores (at least 1)."""
    return max(1, (os.cpu_count() or 1) // max(1, workers))


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """torch intra-op threads set to ``n`` inside the block, restored after it."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(max(1, int(n)))
    try:
        yield
    finally:
        torch.set_num_threads(before)


def resolve_device(name: str = "auto", key: str = "device") -> str:
    """``auto`` -> ``cuda`` when torch sees a CUDA device, else ``cpu``; any other name as given.
    ``key`` is the config key the name came from (``train.device``, ``volume.device``), named
    in the error when CUDA is asked for and absent."""
    import torch

    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"{key}=cuda but torch sees no CUDA device; use {key}=auto or cpu")
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return name
