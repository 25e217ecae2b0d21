"""Pair classification figures of a CPN checkpoint on a folder of scene shards (one JSON line).

    .venv/bin/python scripts/classification_report.py CHECKPOINT SHARD_DIR [--out FILE.json]

AP and accuracy at the natural prevalence of the observed pairs, per pair kind, with the
trainer's balanced figure beside it (labelled so): see training/classification.py. The shards
should be a test split: scenes (and objects) the checkpoint was neither trained nor selected
on. ``held_out`` says whether the shards' objects are among the checkpoint's training objects
(by content hash, from the object set beside the shards).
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
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("data_dir", type=Path)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    from training.checkpointreport import evaluate_pairs, held_out_status

    try:
        res = evaluate_pairs(a.checkpoint, a.data_dir, a.device, seed=a.seed)
        res["held_out"] = held_out_status(a.checkpoint, a.data_dir)
    except (OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    line = json.dumps(res)
    if a.out is not None:
        a.out.write_text(json.dumps(res, indent=2))
    print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
