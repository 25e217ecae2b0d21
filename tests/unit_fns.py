"""Module-level unit functions for the executor tests (workers import them by name)."""

from __future__ import annotations

import json
import os
from pathlib import Path

from datagen.units import SkipUnit, atomic_output


def write_random(unit, cfg, rng):
    """Writes a few random numbers; fails on demand (payload) to test retries and resume."""
    marker = unit.payload.get("fail_marker")
    if marker and not Path(marker).exists():
        raise RuntimeError(f"planned failure of {unit.id}")
    if unit.payload.get("always_fail"):
        raise RuntimeError(f"unit {unit.id} always fails")
    if unit.payload.get("bad_input"):
        raise SkipUnit(f"bad input in {unit.id}")
    if unit.payload.get("kill_marker"):
        marker = Path(unit.payload["kill_marker"])
        if not marker.exists():
            marker.write_text("killed once")
            os._exit(17)  # the worker process dies mid-unit
    values = rng.random(4).tolist()
    with atomic_output(unit.output) as tmp:
        Path(tmp).write_text(json.dumps({"id": unit.id, "values": values}))
    return {"numbers": len(values)}


def slow_write(unit, cfg, rng):
    """Sleeps a little, then writes: for interrupt/resume tests. With a ``gate`` path in the
    payload it first waits (at most 120 s) until that file exists, so a test can hold units
    back until it has interrupted the driver, whatever the machine's load."""
    import time

    gate = unit.payload.get("gate")
    deadline = time.time() + 120
    while gate and not Path(gate).exists() and time.time() < deadline:
        time.sleep(0.02)
    time.sleep(float(unit.payload.get("sleep", 0.3)))
    return write_random(unit, cfg, rng)


def write_h5(unit, cfg, rng):
    """A small HDF5 output with the pipeline's root attributes (kind ``test``)."""
    import h5py

    from datagen.schema import write_root_attrs

    values = rng.random(256)
    with atomic_output(unit.output) as tmp, h5py.File(tmp, "w") as f:
        write_root_attrs(f, "test", "0" * 16)
        f.create_dataset("values", data=values)
    return {"numbers": len(values)}


def runner_cfg(executor: str = "serial", **kw):
    """A default config for the runner tests: ``executor``, 2 workers, no progress bars, and
    root keys from ``kw``."""
    from datagen.config import Config

    cfg = Config()
    cfg.executor.name = executor
    cfg.executor.workers = 2
    cfg.progress = False
    for k, v in kw.items():
        setattr(cfg, k, v)
    return cfg
