"""Local worker processes that the driver can stop one at a time.

A pool of spawned processes, each holding one unit at a time over its own pipe, so the driver
knows which process runs which unit and since when. That gives two things a shared-queue pool
cannot: a unit over ``executor.unit_timeout_s`` is stopped by killing exactly its worker (which
is replaced at once; the other units run on), and a worker that dies (the kernel's OOM killer
sends SIGKILL) fails exactly its own unit, with the signal that ended it.

Imports nothing beyond the standard library at module level: a worker process imports this
module first, and :func:`datagen.workerprocess.init` must set its thread limits before numpy loads.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import signal
import time
from collections import deque
from typing import Any


def _serve(conn, parent: int) -> None:
    """A worker's loop: receive ``(fn_ref, unit, cfg_dict, stage)``, send back its result."""
    from datagen import workerprocess

    workerprocess.init(parent)
    from datagen.workunit import execute_unit

    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return
        if job is None:
            return
        fn_ref, unit, cfg_dict, stage = job
        result = execute_unit(fn_ref, unit, cfg_dict, stage)
        try:
            conn.send(result)
        except (TypeError, AttributeError, ValueError) as e:  # a result that cannot be pickled
            conn.send(
                {
                    "unit": unit.id,
                    "status": "failed",
                    "seed": None,
                    "seconds": 0.0,
                    "counts": {},
                    "error": f"{type(e).__name__}: the unit's result cannot be sent back ({e})",
                }
            )
        except (BrokenPipeError, OSError):
            return


def exit_cause(exitcode: int | None) -> str:
    """How a worker process ended, in words: the signal by name when one killed it."""
    if exitcode is None:
        return "it is gone"
    if exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        hint = " (as the kernel's OOM killer does when memory runs out)" if -exitcode == signal.SIGKILL else ""
        return f"it was killed by {name}{hint}"
    return f"it exited with status {exitcode}"


class _Slot:
    def __init__(self, ctx):
        parent_conn, child_conn = ctx.Pipe(duplex=True)
        self.conn = parent_conn
        self.proc = ctx.Process(target=_serve, args=(child_conn, os.getpid()), daemon=True)
        self.proc.start()
        child_conn.close()
        self.job: Any = None  # (handle, unit) being run
        self.started = 0.0

    def kill(self) -> None:
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join(timeout=5)
        self.conn.close()


class WorkerPool:
    """``workers`` spawned processes. :meth:`submit` queues a unit and returns its handle;
    :meth:`finished` waits until at least one unit is over and returns
    ``[(handle, result or None, why)]``: the result, or None with why its worker returned none
    (it died, or ran past ``timeout_s`` and was killed)."""

    def __init__(self, workers: int, timeout_s: float = 0.0):
        import multiprocessing as mp

        self._ctx = mp.get_context("spawn")
        self.workers = int(workers)
        self.timeout_s = float(timeout_s)
        self._slots: list[_Slot] = []
        self._queue: deque = deque()
        self._ids = itertools.count()

    def submit(self, fn_ref: str, unit, cfg_dict: dict, stage: str) -> int:
        handle = next(self._ids)
        self._queue.append((handle, unit, (fn_ref, unit, cfg_dict, stage)))
        return handle

    def _dispatch(self) -> None:
        while self._queue:
            idle = next((s for s in self._slots if s.job is None), None)
            if idle is None:
                if len(self._slots) >= self.workers:
                    return
                idle = _Slot(self._ctx)
                self._slots.append(idle)
            handle, unit, job = self._queue.popleft()
            idle.job, idle.started = (handle, unit), time.monotonic()
            with contextlib.suppress(BrokenPipeError, OSError):  # a dead worker: its sentinel says so in finished()
                idle.conn.send(job)

    def _replace(self, slot: _Slot) -> None:
        slot.kill()
        self._slots.remove(slot)

    def finished(self) -> list[tuple[int, dict | None, str]]:
        from multiprocessing.connection import wait

        out: list[tuple[int, dict | None, str]] = []
        while not out:
            self._dispatch()
            busy = [s for s in self._slots if s.job is not None]
            if not busy:
                return out
            timeout = None
            if self.timeout_s > 0:
                now = time.monotonic()
                timeout = max(0.0, min(s.started + self.timeout_s - now for s in busy))
            ready = set(wait([s.conn for s in busy] + [s.proc.sentinel for s in busy], timeout))
            for s in busy:
                handle, unit = s.job
                if s.conn in ready:
                    try:
                        result = s.conn.recv()
                    except (EOFError, OSError):
                        result = None
                    if result is not None:
                        s.job = None
                        out.append((handle, result, ""))
                        continue
                if s.proc.sentinel in ready or not s.proc.is_alive():
                    s.proc.join(timeout=5)
                    why = (
                        f"WorkerDied: the worker process (pid {s.proc.pid}) running unit {unit.id} ended: "
                        f"{exit_cause(s.proc.exitcode)}"
                    )
                    self._replace(s)
                    out.append((handle, None, why))
                    continue
                if self.timeout_s > 0 and time.monotonic() - s.started >= self.timeout_s:
                    pid = s.proc.pid
                    self._replace(s)
                    out.append(
                        (
                            handle,
                            None,
                            f"UnitTimeout: unit {unit.id} ran past executor.unit_timeout_s="
                            f"{self.timeout_s:g} s; its worker (pid {pid}) was killed",
                        )
                    )
        return out

    def pids(self) -> list[int]:
        return [s.proc.pid for s in self._slots if s.proc.pid is not None]

    def close(self, abort: bool = False) -> None:
        for s in self._slots:
            if abort or s.job is not None:
                s.kill()
                continue
            with contextlib.suppress(BrokenPipeError, OSError):
                s.conn.send(None)
        for s in self._slots:
            s.proc.join(timeout=5)
            if s.proc.is_alive():
                s.proc.kill()
                s.proc.join(timeout=5)
            s.conn.close()
        self._slots.clear()
        self._queue.clear()
