"""Executors: run work units serially, in local processes, or on Ray. Units never know which.

Every executor yields one result dict per attempt as units finish (see
:func:`datagen.workunit.execute_unit`), keeps a bounded number of units in flight, and re-runs a
unit whose worker died or that raised, up to ``executor.retries`` times; an attempt that is
run again is yielded with ``retry: True`` (the manifest keeps a line per attempt). The loop
that does this is written once (:meth:`Executor._schedule`); an executor supplies only how to
submit a unit, wait for finished ones and read a result (:func:`failure` for a unit whose
worker never returned one).

A unit running past ``executor.unit_timeout_s`` (0: no limit) is stopped: locally its worker
process is killed and replaced (:mod:`datagen.procpool`: one unit per process over its own
pipe, so exactly that unit's worker), on Ray its task is cancelled with ``force=True`` (which
kills its worker; the limit counts from submission, so no more tasks are kept in flight than
the cluster's unit slots). It is recorded as failed (``UnitTimeout: ...``) and never retried:
it would only run past its limit again. A local worker that dies fails only its own unit,
with the signal that ended it (SIGKILL: as the kernel's OOM killer kills).

Local worker processes never outlive the driver: each asks the kernel for SIGKILL when its
parent dies (Linux ``prctl(PR_SET_PDEATHSIG)``) and watches its parent's pid from a thread (any
platform), so a driver killed by SIGKILL, SIGTERM or a lost session takes its workers with it;
a driver leaving with an exception terminates its workers instead of waiting for their units.
A local Ray instance started by the driver is watched by a reaper process (``datagen.workerprocess``)
that kills what is left of it when the driver dies.
"""

from __future__ import annotations

import os
import time
from collections import deque
from collections.abc import Callable, Hashable, Iterable, Iterator
from typing import Any

from datagen.runtime import SINGLE_THREAD_ENV, cpu_count, local_workers
from datagen.workunit import Unit, execute_unit

__all__ = [
    "Executor",
    "ProcessExecutor",
    "RayExecutor",
    "SerialExecutor",
    "cpu_count",
    "failure",
    "local_workers",
    "make_executor",
]


TIMEOUT = "UnitTimeout"  # the error of a unit stopped at executor.unit_timeout_s (never retried)


def failure(unit: Unit, error: str) -> dict:
    """The result of an attempt whose worker returned none (it died, or its result was lost)."""
    return {"unit": unit.id, "status": "failed", "seed": None, "seconds": 0.0, "counts": {}, "error": error}


class Executor:
    def __init__(self, cfg, units: int | None = None):
        self.cfg = cfg
        self.workers = local_workers(cfg.workers, units)
        self.max_in_flight = cfg.max_in_flight or 2 * self.workers
        self.retries = cfg.retries
        self.timeout_s = float(getattr(cfg, "unit_timeout_s", 0.0) or 0.0)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc):
        self.close(abort=exc_type is not None)

    def close(self, abort: bool = False) -> None:
        pass

    def run(self, fn_ref: str, units: list[Unit], cfg_dict: dict, stage: str) -> Iterator[dict]:
        raise NotImplementedError

    def _final(self, result: dict, attempt: int) -> bool:
        """Whether a result is final (else the unit is run again)."""
        if result["status"] == "failed" and str(result.get("error", "")).startswith(TIMEOUT):
            return True  # a unit over its time limit would only run past it again
        return result["status"] != "failed" or attempt > self.retries

    # a retried unit runs again at once (serial) or after the units already waiting
    retry_first = False

    def _schedule(
        self,
        units: list[Unit],
        submit: Callable[[Unit], Hashable],
        finished: Callable[[list], Iterable],
        outcome: Callable[[Any, Unit], dict],
    ) -> Iterator[dict]:
        """The one retry loop of every executor: at most ``max_in_flight`` units submitted, each
        finished one's result (``outcome(handle, unit)``) yielded with its attempt number, a
        failed attempt re-queued while retries are left (yielded with ``retry: True``)."""
        queue = deque((u, 1) for u in units)
        in_flight: dict = {}
        while queue or in_flight:
            while queue and len(in_flight) < self.max_in_flight:
                u, attempt = queue.popleft()
                in_flight[submit(u)] = (u, attempt)
            for handle in finished(list(in_flight)):
                u, attempt = in_flight.pop(handle)
                r = outcome(handle, u)
                r["attempt"] = attempt
                if self._final(r, attempt):
                    yield r
                else:
                    yield {**r, "retry": True}
                    if self.retry_first:
                        queue.appendleft((u, attempt + 1))
                    else:
                        queue.append((u, attempt + 1))


class SerialExecutor(Executor):
    """In this process, one unit after another (for debugging: breakpoints work)."""

    retry_first = True

    def __init__(self, cfg, units: int | None = None):
        super().__init__(cfg, units)
        self.max_in_flight = 1

    def run(self, fn_ref, units, cfg_dict, stage):
        results: dict = {}

        def submit(u):
            handle = object()
            results[handle] = execute_unit(fn_ref, u, cfg_dict, stage)
            return handle

        yield from self._schedule(units, submit, lambda handles: handles, lambda h, u: results.pop(h))


class ProcessExecutor(Executor):
    """Local worker processes (spawned, so MuJoCo/EGL/torch state is never forked), one unit at a
    time each (:class:`datagen.procpool.WorkerPool`): a unit over ``executor.unit_timeout_s`` has
    its worker killed and replaced, a worker that dies fails only its own unit."""

    def __init__(self, cfg, units: int | None = None):
        super().__init__(cfg, units)
        self._pool = None

    def _new_pool(self):
        from datagen.procpool import WorkerPool

        return WorkerPool(self.workers, self.timeout_s)

    def close(self, abort: bool = False):
        if self._pool is not None:
            # interrupted or failing driver: the units in flight are not waited for (their
            # temporaries are swept by the next run)
            self._pool.close(abort=abort)
            self._pool = None

    def run(self, fn_ref, units, cfg_dict, stage):
        self._pool = self._pool or self._new_pool()
        pool = self._pool
        done: dict = {}

        def finished(handles):
            for handle, result, why in pool.finished():
                done[handle] = (result, why)
                yield handle

        def outcome(handle, u):
            result, why = done.pop(handle)
            return result if result is not None else failure(u, why)

        yield from self._schedule(units, lambda u: pool.submit(fn_ref, u, cfg_dict, stage), finished, outcome)


class RayExecutor(Executor):
    """Ray tasks, one per unit: a local instance, or the cluster of ``executor.address`` /
    ``RAY_ADDRESS`` (as set by ``ray job submit``)."""

    def __init__(self, cfg, units: int | None = None):
        super().__init__(cfg, units)
        # on Ray, workers are the cluster's: the requested count bounds the tasks in flight
        self.workers = cfg.workers or cpu_count()
        self.max_in_flight = cfg.max_in_flight or 2 * self.workers
        import ray

        self._ray = ray
        self._started = False
        self._reaper = None
        if not ray.is_initialized():
            address = cfg.address or os.environ.get("RAY_ADDRESS")
            kwargs: dict[str, Any] = dict(
                ignore_reinit_error=True, include_dashboard=False, log_to_driver=False, configure_logging=False
            )
            if address:
                ray.init(address=address, **kwargs)
            else:
                # a local instance is ours: a reaper ends its processes if this driver is killed
                from datagen import workerprocess

                self._reaper = workerprocess.start_reaper()
                # "local": a new instance, never whatever cluster another user last started here
                ray.init(address="local", num_cpus=self.workers, **kwargs)
            self._started = True
        if not cfg.workers:
            self.workers = max(1, int(ray.cluster_resources().get("CPU", 1) // cfg.num_cpus_per_unit))
            self.max_in_flight = cfg.max_in_flight or 2 * self.workers

    def close(self, abort: bool = False):
        if self._started:
            self._ray.shutdown()
            self._started = False
        if self._reaper is not None:
            from datagen import workerprocess

            workerprocess.stop_reaper(self._reaper)
            self._reaper = None

    def run(self, fn_ref, units, cfg_dict, stage):
        ray = self._ray
        # Workers import unit functions by module name: give them the driver's import roots
        # (on a multi-node cluster the code reaches the nodes through `ray job submit
        # --working-dir .` or the project's image; these paths are then simply absent).
        from pathlib import Path

        roots = [os.getcwd(), str(Path(__file__).resolve().parents[1])]
        if os.environ.get("PYTHONPATH"):
            roots.append(os.environ["PYTHONPATH"])
        env = {
            "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
            **SINGLE_THREAD_ENV,
            "PYTHONPATH": os.pathsep.join(dict.fromkeys(roots)),
        }
        # Ray itself does not retry (max_retries=0): the driver re-runs a unit whose worker died,
        # counting it against executor.retries like any other failure.
        options = {
            "num_cpus": self.cfg.num_cpus_per_unit,
            "num_gpus": self.cfg.num_gpus_per_unit,
            "max_retries": 0,
            "runtime_env": {"env_vars": env},
        }
        if self.cfg.memory_per_unit_mb:
            options["memory"] = self.cfg.memory_per_unit_mb * 1024 * 1024
        remote = ray.remote(execute_unit).options(**options)
        cfg_ref = ray.put(cfg_dict)

        started: dict = {}
        timed_out: set = set()
        if self.timeout_s > 0:
            # the limit counts from submission: no more tasks in flight than the cluster runs at once
            self.max_in_flight = min(self.max_in_flight, self.workers)

        def submit(u):
            ref = remote.remote(fn_ref, u, cfg_ref, stage)
            started[ref] = time.monotonic()
            return ref

        def finished(refs):
            while True:
                wait_s = None
                if self.timeout_s > 0:
                    wait_s = max(0.0, min(started[r] + self.timeout_s for r in refs) - time.monotonic())
                ready = ray.wait(refs, num_returns=1, timeout=wait_s)[0]
                if ready:
                    return ready
                late = [r for r in refs if time.monotonic() - started[r] >= self.timeout_s]
                for r in late:  # kills the worker process running it; Ray starts another
                    ray.cancel(r, force=True)
                    timed_out.add(r)
                if late:
                    return late

        def outcome(ref, u):
            t0 = started.pop(ref, None)
            if ref in timed_out:
                timed_out.discard(ref)
                return failure(
                    u,
                    f"{TIMEOUT}: unit {u.id} ran past executor.unit_timeout_s={self.timeout_s:g} s "
                    f"({time.monotonic() - (t0 or 0):.0f} s in flight); its task was cancelled and its worker killed",
                )
            try:
                return ray.get(ref)
            except Exception as e:  # noqa: BLE001 - worker died past Ray's own retries
                first = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
                if type(e).__name__ in ("WorkerCrashedError", "NodeDiedError", "LocalRayletDiedError", "OutOfMemoryError"):
                    # Ray does not pass on the signal: a SIGKILL (the OOM killer) or a lost node
                    return failure(
                        u, f"WorkerDied: the Ray worker running unit {u.id} died, killed or with its node lost ({first})"
                    )
                return failure(u, first)

        yield from self._schedule(units, submit, finished, outcome)


def make_executor(cfg, units: int | None = None) -> Executor:
    """The executor of ``executor.name``; ``units``: how many units it will run (caps local workers)."""
    kinds = {"serial": SerialExecutor, "process": ProcessExecutor, "ray": RayExecutor}
    if cfg.name not in kinds:
        raise ValueError(f"executor: unknown executor {cfg.name!r}; choose one of {sorted(kinds)}")
    return kinds[cfg.name](cfg, units)
