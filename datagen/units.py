"""Work units: seeds, atomic outputs, the manifest, and running a stage's units on an executor.

A stage lists its units and hands them to :func:`run_stage` with a module-level function
``process(unit, cfg, rng) -> dict`` that does the work of one unit and returns counts for the
manifest. The function knows nothing of the executor that runs it.

* Seeds: ``SeedSequence(global seed, spawn_key=hash(stage, unit id))``: independent of the
  order, the executor and the number of workers.
* Outputs: a unit writes through :func:`atomic_output` (temporary path + rename), so a unit
  whose ``output`` exists is complete and is skipped on a re-run.
* Manifest: the driver (only the driver) appends one JSON line per unit and attempt to
  ``<stage dir>/manifest.jsonl``.
* Bad input: a unit raises :class:`SkipUnit` to be recorded as ``skipped`` with its reason
  (not retried, not a failure). Any other exception is retried up to ``executor.retries``
  times and then recorded as ``failed``; the stage goes on and exits non-zero at the end.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import time
import traceback
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import numpy as np


class SkipUnit(Exception):
    """Raised by a unit for bad input: recorded as skipped with the message, never retried."""


@dataclass(frozen=True)
class Unit:
    id: str                       # stable and filename-safe
    output: str                   # final output path; its existence means the unit is done
    payload: dict = field(default_factory=dict)  # plain JSON-able data for the unit


def seed_sequence(seed: int, stage: str, unit_id: str) -> np.random.SeedSequence:
    digest = hashlib.sha256(f"{stage}/{unit_id}".encode()).digest()
    key = tuple(int.from_bytes(digest[i:i + 4], "little") for i in range(0, 16, 4))
    return np.random.SeedSequence(entropy=int(seed), spawn_key=key)


def unit_seed(seed: int, stage: str, unit_id: str) -> int:
    """A 63-bit integer seed for a unit (stored in outputs and the manifest)."""
    return int(seed_sequence(seed, stage, unit_id).generate_state(2, dtype=np.uint32).view(np.uint64)[0] >> 1)


def unit_rng(seed: int, stage: str, unit_id: str) -> np.random.Generator:
    """The unit's generator: ``default_rng(unit_seed(...))``, so the seed stored in a unit's
    outputs and manifest line recreates its random stream on its own."""
    return np.random.default_rng(unit_seed(seed, stage, unit_id))


@contextlib.contextmanager
def atomic_output(final: str | Path):
    """Yield a temporary path beside ``final``; rename it to ``final`` when the block succeeds.

    Works for a file or a folder. On an exception the temporary path is removed and ``final``
    is untouched, so a reader never sees half an output."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".{final.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    try:
        yield tmp
        if final.is_dir() and tmp.is_dir():
            shutil.rmtree(final)
        os.replace(tmp, final)
    finally:
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        elif tmp.exists():
            tmp.unlink()


def write_json_atomic(path: str | Path, data) -> Path:
    with atomic_output(path) as tmp:
        Path(tmp).write_text(json.dumps(data, indent=2, default=_json_default))
    return Path(path)


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def resolve_function(ref: str) -> Callable:
    module, _, name = ref.partition(":")
    import importlib

    fn = importlib.import_module(module)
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
    from datagen.config import Config

    cfg = Config.from_dict(cfg_dict)
    seed = unit_seed(cfg.seed, stage, unit.id)
    t0 = time.perf_counter()
    try:
        counts = resolve_function(fn_ref)(unit, cfg, unit_rng(cfg.seed, stage, unit.id)) or {}
        status, error = "ok", ""
    except SkipUnit as e:
        counts, status, error = {}, "skipped", str(e)
    except Exception as e:  # noqa: BLE001 - recorded in the manifest, the stage goes on
        counts, status = {}, "failed"
        error = f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=8)}"
    return {"unit": unit.id, "status": status, "error": error, "seed": seed,
            "seconds": round(time.perf_counter() - t0, 4), "counts": counts, "pid": os.getpid()}


@dataclass
class Summary:
    stage: str
    out_dir: str
    total: int = 0
    ok: int = 0
    failed: int = 0
    skipped: int = 0            # bad input (SkipUnit)
    done_before: int = 0        # complete from an earlier run
    seconds: float = 0.0
    unit_seconds: float = 0.0   # summed time of the completed units (this run and earlier ones)
    counts: dict = field(default_factory=dict)
    failures: list = field(default_factory=list)   # [(unit id, first line of the error)]
    skips: list = field(default_factory=list)      # [(unit id, reason)] for bad input
    extra: dict = field(default_factory=dict)

    @property
    def success(self) -> bool:
        return self.failed == 0

    def add_counts(self, counts: dict) -> None:
        for k, v in counts.items():
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                self.counts[k] = self.counts.get(k, 0) + v

    def to_dict(self) -> dict:
        return {"stage": self.stage, "out_dir": self.out_dir, "total": self.total, "ok": self.ok,
                "failed": self.failed, "skipped": self.skipped, "done_before": self.done_before,
                "seconds": round(self.seconds, 3), "unit_seconds": round(self.unit_seconds, 3), "counts": self.counts, "failures": self.failures,
                "skips": self.skips,
                **self.extra}

    def lines(self) -> list[str]:
        out = [f"[{self.stage}] {self.ok} ok, {self.done_before} already done, {self.skipped} skipped, "
               f"{self.failed} failed of {self.total} units in {self.seconds:.1f} s -> {self.out_dir}"]
        if self.counts:
            out.append("  " + ", ".join(f"{k}={_fmt(v)}" for k, v in sorted(self.counts.items())))
        for uid, why in self.skips[:10]:
            out.append(f"  skipped {uid}: {why}")
        for uid, err in self.failures[:10]:
            out.append(f"  FAILED {uid}: {err}")
        if len(self.failures) > 10:
            out.append(f"  ... and {len(self.failures) - 10} more failures (see manifest.jsonl)")
        return out


def _fmt(v):
    return f"{v:.4g}" if isinstance(v, float) else str(v)


class Manifest:
    """Append-only JSON lines, written by the driver process only."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)

    def append(self, record: dict) -> None:
        record = {"time": time.strftime("%Y-%m-%dT%H:%M:%S"), **record}
        with open(self.path, "a") as f:
            f.write(json.dumps(record, default=_json_default) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def read(self) -> list[dict]:
        if not self.path.is_file():
            return []
        rows = []
        for line in self.path.read_text().splitlines():
            line = line.strip()
            if line:
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError:
                    continue  # a line cut by a crash of the driver; the unit's output decides
        return rows


# Config sections whose values shape a stage's outputs (executor, progress and later stages'
# sections do not). Keys that only add units (a larger set, more scenes) are left out.
OUTPUT_SECTIONS = {
    "meshes": ("seed", "objects"),
    "analyze": ("seed", "objects", "gripper", "analyze"),
    "label": ("seed", "objects", "gripper", "analyze", "label"),
    "scenes": ("seed", "objects", "gripper", "analyze", "label", "volume", "camera", "scenes"),
    "eval": ("seed", "objects", "gripper", "volume", "camera", "scenes", "eval"),
}
ADDS_UNITS_ONLY = {"objects.count", "scenes.num_scenes", "eval.rounds", "eval.checkpoint", "eval.scenes",
                   "eval.allow_seen_objects"}


def _flatten(d, prefix=""):
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def config_changes(stage: str, old: dict, new: dict) -> list[str]:
    """``key: old -> new`` for every value of the stage's output sections that differs."""
    sections = OUTPUT_SECTIONS.get(stage)
    if not sections:
        return []
    a = {k: v for k, v in _flatten(old).items() if k.split(".")[0] in sections and k not in ADDS_UNITS_ONLY}
    b = {k: v for k, v in _flatten(new).items() if k.split(".")[0] in sections and k not in ADDS_UNITS_ONLY}
    return [f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def check_same_config(stage: str, cfg, out_dir: Path, units: list[Unit]) -> None:
    """Refuse to add to outputs that another config made (they would be skipped as done and
    ``config.json`` would no longer describe them)."""
    path = Path(out_dir) / "config.json"
    if not path.is_file() or not any(Path(u.output).exists() for u in units):
        return
    try:
        old = json.loads(path.read_text())["config"]
    except (ValueError, KeyError):
        return
    changes = config_changes(stage, old, cfg.to_dict())
    if changes:
        more = f" (and {len(changes) - 3} more)" if len(changes) > 3 else ""
        raise ValueError(f"{out_dir} holds {stage} outputs made with another config ({'; '.join(changes[:3])}{more}); "
                         f"use another out= or objects.name=, or delete that folder to rebuild")


def save_resolved_config(cfg, out_dir: str | Path) -> None:
    """The resolved config beside a stage's outputs (config.json, with its hash)."""
    write_json_atomic(Path(out_dir) / "config.json", {"config_hash": cfg.hash(), "config": cfg.to_dict()})


def _sweep_temporaries(units: list[Unit]) -> None:
    """Remove temporaries of this stage's outputs left by a killed run (never a final output)."""
    seen = set()
    for u in units:
        final = Path(u.output)
        if final.parent in seen or not final.parent.is_dir():
            continue
        seen.add(final.parent)
        for tmp in final.parent.glob(".*.tmp-*"):
            if tmp.is_dir():
                shutil.rmtree(tmp, ignore_errors=True)
            else:
                tmp.unlink(missing_ok=True)


def run_stage(stage: str, cfg, units: Iterable[Unit], fn: Callable, out_dir: str | Path,
              desc: str | None = None) -> Summary:
    """Run ``fn`` over the units not yet complete, recording every result in the manifest."""
    from datagen.executors import make_executor
    from datagen.progress import progress

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    units = list(units)
    check_same_config(stage, cfg, out_dir, units)
    save_resolved_config(cfg, out_dir)
    ids = [u.id for u in units]
    if len(set(ids)) != len(ids):
        raise ValueError(f"stage {stage}: duplicate unit ids")
    manifest = Manifest(out_dir / "manifest.jsonl")
    summary = Summary(stage=stage, out_dir=str(out_dir), total=len(units))
    _sweep_temporaries(units)
    t0 = time.perf_counter()
    # Counts of units finished by an earlier run come from their manifest lines, so the summary
    # of a resumed stage describes the whole output, not only what this run added.
    earlier = {r["unit"]: r for r in manifest.read() if r.get("status") == "ok"}
    pending = []
    for u in units:
        if Path(u.output).exists():
            summary.done_before += 1
            counts = earlier.get(u.id, {}).get("counts", {})
            summary.add_counts(counts)
            summary.unit_seconds += float(earlier.get(u.id, {}).get("seconds", 0.0))
            manifest.append({"unit": u.id, "status": "done", "error": "", "seed": unit_seed(cfg.seed, stage, u.id),
                             "seconds": 0.0, "counts": counts})
        else:
            pending.append(u)
    fn_ref = function_ref(fn)
    cfg_dict = cfg.to_dict()
    if pending:
        bar = progress(total=len(pending), desc=desc or stage, enabled=cfg.progress)
        with make_executor(cfg.executor) as ex:
            for result in ex.run(fn_ref, pending, cfg_dict, stage):
                manifest.append(result)
                status = result["status"]
                if status == "ok":
                    summary.ok += 1
                    summary.add_counts(result["counts"])
                    summary.unit_seconds += float(result["seconds"])
                elif status == "skipped":
                    summary.skipped += 1
                    summary.skips.append((result["unit"], result["error"]))
                else:
                    summary.failed += 1
                    summary.failures.append((result["unit"], result["error"].splitlines()[0] if result["error"] else "?"))
                bar.update(1)
                bar.set_postfix_str(f"failed={summary.failed}" if summary.failed else "")
        bar.close()
    summary.seconds = time.perf_counter() - t0
    return summary
