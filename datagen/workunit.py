"""The worker side of a stage: one work unit, its seeds, and running it in any process.

A stage lists its :class:`Unit` s; an executor (:mod:`datagen.executors`) calls
:func:`execute_unit` for each in whatever process it chose, which derives the unit's seed,
calls the stage's module-level function ``process(unit, cfg, rng) -> counts``, records the
output's sha256 and returns the result dict the driver (:mod:`datagen.runner`) records.

* Seeds: ``SeedSequence(global seed, spawn_key=hash(stage, unit id))``: independent of the
  order, the executor and the number of workers.
* Bad input: a unit raises :class:`SkipUnit` to be recorded as ``skipped`` with its reason
  (never retried); any other exception becomes a ``failed`` result (never raised).
* A finished unit's result is also left beside its output (:func:`result_path`) until the
  driver has recorded it, so a driver that dies first loses nothing.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from datagen.config import Config
from datagen.fileio import output_digest, write_json_atomic


class SkipUnit(Exception):
    """Raised by a unit for bad input: recorded as skipped with the message, never retried."""


@dataclass(frozen=True)
class Unit:
    id: str  # stable and filename-safe
    output: str  # final output path; its existence means the unit is done
    payload: dict = field(default_factory=dict)  # plain JSON-able data for the unit


def seed_sequence(seed: int, stage: str, unit_id: str) -> np.random.SeedSequence:
    digest = hashlib.sha256(f"{stage}/{unit_id}".encode()).digest()
    key = tuple(int.from_bytes(digest[i : i + 4], "little") for i in range(0, 16, 4))
    return np.random.SeedSequence(entropy=int(seed), spawn_key=key)


def unit_seed(seed: int, stage: str, unit_id: str) -> int:
    """A 63-bit integer seed for a unit (stored in outputs and the manifest)."""
    return int(seed_sequence(seed, stage, unit_id).generate_state(2, dtype=np.uint32).view(np.uint64)[0] >> 1)


def unit_rng(seed: int, stage: str, unit_id: str) -> np.random.Generator:
    """The unit's generator: ``default_rng(unit_seed(...))``, so the seed stored in a unit's
    outputs and manifest line recreates its random stream on its own."""
    return np.random.default_rng(unit_seed(seed, stage, unit_id))


def resolve_function(ref: str) -> Callable:
    module, _, name = ref.partition(":")
    import importlib

    fn: Any = importlib.import_module(module)
    for part in name.split("."):
        fn = getattr(fn, part)
    return fn


def function_ref(fn: Callable) -> str:
    ref = f"{fn.__module__}:{fn.__qualname__}"
    if "<locals>" in ref or fn.__module__ == "__main__":
        raise ValueError(f"unit function {ref} must be a module-level function")
    return ref


def execute_unit(fn_ref: str, unit: Unit, cfg_dict: dict, stage: str) -> dict:
    """Run one unit in whatever process the executor chose. Never raises for unit errors."""

    cfg = Config.from_dict(cfg_dict)
    seed = unit_seed(cfg.seed, stage, unit.id)
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        counts = resolve_function(fn_ref)(unit, cfg, unit_rng(cfg.seed, stage, unit.id)) or {}
        status, error = "ok", ""
    except SkipUnit as e:
        counts, status, error = {}, "skipped", str(e)
    except Exception as e:  # noqa: BLE001 - recorded in the manifest, the stage goes on
        counts, status = {}, "failed"
        text = str(e)
        if isinstance(e, OSError) and not getattr(e, "filename", None) and "/" not in text:
            # an I/O error that names no file (h5py's often do not): name the unit's output
            text = f"{text} (unit {unit.id}, output {unit.output})"
        error = f"{type(e).__name__}: {text}\n{traceback.format_exc(limit=8)}"
    seconds = round(time.perf_counter() - t0, 4)
    cpu_seconds = round(time.process_time() - c0, 4)  # every thread of this process: the unit's core-seconds
    digest = None
    if status == "ok" and Path(unit.output).exists():
        try:
            digest = output_digest(unit.output)
        except OSError as e:
            status, error = "failed", f"OSError: {unit.output}: cannot read the output back ({e})"
    result = {
        "unit": unit.id,
        "status": status,
        "error": error,
        "seed": seed,
        "seconds": seconds,
        "cpu_seconds": cpu_seconds,
        "counts": counts,
        "pid": os.getpid(),
        "sha256": digest,
    }
    if digest is not None:
        # the result beside the output, until the driver has recorded it: a driver that dies
        # first (its result in transit) leaves a finished output that the next run can record
        with contextlib.suppress(OSError, TypeError, ValueError):
            write_json_atomic(result_path(unit.output), result)
    return result


def result_path(output: str | Path) -> Path:
    """Where a worker leaves a finished unit's result until the manifest records it (hidden)."""
    output = Path(output)
    return output.with_name(f".{output.name}.unit-result")
