"""Module-level unit functions that misbehave on purpose, for the fault tests (workers import
them by name): units that hang, that are killed as the kernel's OOM killer kills, that fill
the disk."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

from tests.unit_fns import write_random


def hang_or_write(unit, cfg, rng):
    """Hangs (a pathological input holding its worker) when the payload says so, else writes."""
    if unit.payload.get("hang"):
        Path(unit.payload["hang"]).write_text(str(os.getpid()))  # the pid of the stuck worker
        while True:
            time.sleep(1.0)
    return write_random(unit, cfg, rng)


def sigkilled(unit, cfg, rng):
    """SIGKILLs its own worker process (as the OOM killer would) the first ``kills`` times it
    runs (counted in files under ``count_dir``), then writes; ``kills`` < 0: every time."""
    kills = int(unit.payload.get("kills", 0))
    if kills:
        d = Path(unit.payload["count_dir"])
        d.mkdir(parents=True, exist_ok=True)
        done = len(list(d.glob(f"{unit.id}.*")))
        if kills < 0 or done < kills:
            (d / f"{unit.id}.{done}").write_text(str(os.getpid()))
            if unit.payload.get("mid_write"):  # killed with its temporary half written
                from datagen.fileio import atomic_output

                with atomic_output(unit.output) as tmp:
                    Path(tmp).write_text("half")
                    os.kill(os.getpid(), signal.SIGKILL)
            os.kill(os.getpid(), signal.SIGKILL)
    return write_random(unit, cfg, rng)
