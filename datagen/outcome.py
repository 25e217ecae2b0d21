"""What a finished or failed run leaves: a stage that had work and made nothing is an error, and a
run that failed before writing anything leaves no folder behind.

:func:`nothing_made` names a stage (or a pipeline step) that listed no unit, or whose units were
all skipped as bad input, so that the command line exits non-zero with one line instead of
``0 ok, 1 skipped`` and rc 0. :func:`new_folders` and :func:`remove_empty_new` take a snapshot
of the output root's folders before a run and, after a run that failed, remove the folders it
created that hold nothing but its own records (``config.json``, ``run.json``, its log file, a
manifest without a finished unit): outputs and anything that existed before are never touched.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

# files a run writes about itself before any unit; a folder holding only these holds nothing
RECORD_FILES = {"config.json", "run.json", ".lock"}
DEPTH = 3  # <out>/<stage>/<set> and export's <out>/export/<format>/<set>


def _one(s: dict) -> str | None:
    stage, total = s.get("stage"), int(s.get("total", 0))
    made = int(s.get("ok", 0)) + int(s.get("done_before", 0))
    counts = s.get("counts") or {}
    if total == 0 and not any(isinstance(v, (int, float)) and v > 0 for v in counts.values()):
        return (
            f"[{stage}] nothing to do: its inputs list no unit (see {s.get('out_dir')}; did the stage before it make anything?)"
        )
    if total > 0 and made == 0 and int(s.get("failed", 0)) == 0:
        skips = s.get("skips") or []
        why = f": {skips[0][0]}: {skips[0][1]}" if skips else ""
        return f"[{stage}] no unit made an output ({int(s.get('skipped', 0))} of {total} skipped as bad input{why})"
    return None


def nothing_made(summary) -> str | None:
    """One line when the run made no output at all, or a pipeline step made none; else None."""
    steps = summary.extra.get("stages") if summary.stage == "pipeline" else None
    if steps:
        for s in steps.values():
            problem = _one(s)
            if problem:
                return problem
        return None
    return _one(summary.to_dict())


def folders(root: str | Path) -> set[str]:
    """Every folder under ``root`` down to :data:`DEPTH` levels (and ``root`` itself)."""
    root = Path(root)
    found: set[str] = set()
    if not root.is_dir():
        return found
    found.add(str(root))
    level = [str(root)]
    for _ in range(DEPTH):
        nxt = []
        for d in level:
            try:
                with os.scandir(d) as it:
                    nxt += [e.path for e in it if e.is_dir(follow_symlinks=False)]
            except OSError:
                continue
        found.update(nxt)
        level = nxt
    return found


def _no_output_recorded(manifest: Path) -> bool:
    """A manifest of a folder this run made, with no unit done (its skips and failures only:
    the error that ended the run says the same)."""
    import json

    try:
        rows = [json.loads(line) for line in manifest.read_text().splitlines() if line.strip()]
    except (OSError, ValueError):
        return False
    return all(r.get("status") in ("skipped", "failed", "retried") for r in rows)


def _only_records(folder: Path) -> bool:
    for p in folder.rglob("*"):
        if not p.is_file() or p.name in RECORD_FILES or (p.name.startswith("run-") and p.suffix == ".log"):
            continue
        if p.name == "manifest.jsonl" and _no_output_recorded(p):
            continue
        return False
    return True


def remove_empty_new(root: str | Path, before: set[str]) -> list[str]:
    """Remove the folders under ``root`` that did not exist in ``before`` and hold only a run's
    own records; the removed paths."""
    removed = []
    for d in sorted(folders(root) - before, key=lambda p: -p.count(os.sep)):
        p = Path(d)
        if p.is_dir() and _only_records(p):
            shutil.rmtree(p, ignore_errors=True)
            removed.append(d)
    return removed
