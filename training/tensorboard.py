"""Training scalars for TensorBoard: the rows of ``metrics.jsonl`` as event files.

With the ``tensorboard`` extra installed, every epoch the trainer rewrites
``<run>/tensorboard/`` from the whole history it has just written to ``metrics.jsonl``, so the
two always hold the same scalars (one tag per numeric key of a row, the row's ``epoch`` as the
step), a resumed run included; ``tensorboard --logdir OUT/train`` shows every run. Without
tensorboard nothing is written and nothing fails.
"""

from __future__ import annotations

import math
import os
import shutil
from pathlib import Path

DIR_NAME = "tensorboard"


def available() -> bool:
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        return False
    return True


def scalars(history: list) -> list[tuple[str, float, int]]:
    """(tag, value, step) of every finite numeric value of every row (``epoch`` is the step)."""
    out = []
    for row in history:
        step = int(row["epoch"])
        for k, v in row.items():
            if k == "epoch" or isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                continue
            out.append((k, float(v), step))
    return out


def write_history(run_dir: str | Path, history: list) -> Path | None:
    """Rewrite ``run_dir/tensorboard`` from ``history``; its path, or None without tensorboard."""
    if not history or not available():
        return None
    from torch.utils.tensorboard import SummaryWriter

    run_dir = Path(run_dir)
    final = run_dir / DIR_NAME
    tmp = run_dir / f".{DIR_NAME}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    writer = SummaryWriter(log_dir=str(tmp))
    try:
        for tag, value, step in scalars(history):
            writer.add_scalar(tag, value, global_step=step)
    finally:
        writer.close()
    old = run_dir / f".{DIR_NAME}.old-{os.getpid()}"
    if final.exists():
        final.rename(old)
    tmp.rename(final)
    shutil.rmtree(old, ignore_errors=True)
    return final


def read_scalars(run_dir: str | Path) -> dict[str, list[tuple[int, float]]]:
    """``{tag: [(step, value), ...]}`` read back from the event files (for checks and notebooks)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(Path(run_dir) / DIR_NAME))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}
