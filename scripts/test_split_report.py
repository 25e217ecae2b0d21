"""(Re)write a training run's test-split figures, ``test_metrics.json``, from its own split.

    .venv/bin/python scripts/test_split_report.py OUT/train/NAME [--device cpu]

For a run trained before its kind had test figures, or to recompute them: the run's best
checkpoint on every labelled item of its test scenes (``data.json`` ``test_scenes``, scenes it
was neither trained nor selected on) once, at the natural prevalence, as the trainer writes them
(:func:`training.checkpointreport.test_split_report`). Prints the file's JSON on one line.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    from datagen.fileio import write_json_atomic
    from training.checkpointreport import test_split_report
    from training.dataset import find_shards, index_shards

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="a training run folder (out/train/<name>)")
    ap.add_argument("--device", default="cpu")
    a = ap.parse_args(argv)
    data_file, best = a.run / "data.json", a.run / "checkpoints" / "best.pt"
    for p in (data_file, best):
        if not p.is_file():
            print(f"error: {p} does not exist: not a training run folder", file=sys.stderr)
            return 2
    data = json.loads(data_file.read_text())
    scenes = list(data.get("test_scenes") or [])
    if not scenes:
        print(f"error: {data_file} has no test scenes (train.test_fraction was 0)", file=sys.stderr)
        return 2
    index = index_shards(find_shards(Path(data["data_dir"])), log=lambda *x: None)
    records = index.select(scenes)
    report = test_split_report(best, index, records, a.device)
    if report is None:
        print(f"error: {best} is of a model kind without test figures", file=sys.stderr)
        return 2
    write_json_atomic(a.run / "test_metrics.json", report)
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
