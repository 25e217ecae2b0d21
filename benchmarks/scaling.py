"""Scaling of stage=label and stage=scenes with 1 and 2 local workers, and memory per worker.

Builds a small object set once (meshes + analyze), then times each stage from scratch with
executor=process and executor.workers = 1 and 2 (and optionally ray). Efficiency per added worker
is rate(2) / (2 * rate(1)). Memory per worker is the peak resident set of the worker processes.
Prints one JSON line.

    .venv/bin/python benchmarks/scaling.py [--objects 4] [--scenes 12] [--executor process|ray]
    .venv/bin/python benchmarks/scaling.py --smoke    # 2 objects, 2 scenes, a small budget: not a measurement
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _run(args: list[str]) -> tuple[float, dict]:
    from datagen.__main__ import compose
    from datagen.stages import get_stage

    cfg = compose(args)
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(sys.stderr):  # the stages' own report lines: stdout holds the JSON line
        summary = get_stage(cfg.stage.name).run(cfg)
    wall = time.perf_counter() - t0
    if not summary.success:
        raise SystemExit(f"stage {cfg.stage.name} failed: {summary.failures[:3]}")
    return wall, summary.counts


def _child_peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--objects", type=int, default=4)
    ap.add_argument("--scenes", type=int, default=12)
    ap.add_argument("--executor", default="process", choices=["process", "ray"])
    ap.add_argument("--smoke", action="store_true", help="a tiny run through every code path (not a measurement)")
    a = ap.parse_args()
    if a.smoke:
        a.objects, a.scenes = 2, 2

    base = Path(tempfile.mkdtemp(prefix="scaling-"))
    common = [
        f"objects.count={a.objects}",
        "progress=false",
        "seed=0",
        *(["analyze.contacts=300", "analyze.approach_angles=8"] if a.smoke else []),
    ]
    label_args = (
        ["label.pairs_per_object=4", "label.angles_per_pair=1", "label.trials=2"]
        if a.smoke
        else ["label.pairs_per_object=16", "label.angles_per_pair=2", "label.trials=4"]
    )
    scene_args = [
        f"scenes.num_scenes={a.scenes}",
        "scenes.scenes_per_shard=1",
        *(
            ["scenes.object_counts=[2]", "camera=small", "camera.frames=2", "volume.keep_after=[2]"]
            if a.smoke
            else ["scenes.object_counts=[5]", "camera=small", "volume.keep_after=[6]"]
        ),
    ]
    try:
        prep = base / "prep"  # not timed (serial at smoke size: no worker start-up)
        prep_executor = "executor=serial" if a.smoke else "executor=process"
        for stage in ("meshes", "analyze"):
            _run([f"stage={stage}", f"out={prep}", prep_executor, *common])

        result = {"benchmark": "scaling", "smoke": a.smoke, "executor": a.executor, "objects": a.objects, "scenes": a.scenes}
        for stage, extra, unit_key in (("label", label_args, "trials_run"), ("scenes", scene_args, "scenes")):
            rates = {}
            for workers in (1, 2):
                out = base / f"{stage}-{workers}"
                shutil.copytree(prep / "meshes", out / "meshes")
                shutil.copytree(prep / "analysis", out / "analysis")
                if stage == "scenes":  # the labels of the 1-worker label run (the same bytes as 2's)
                    shutil.copytree(base / "label-1" / "labels", out / "labels")
                wall, counts = _run(
                    [f"stage={stage}", f"out={out}", f"executor={a.executor}", f"executor.workers={workers}", *common, *extra]
                )
                rates[workers] = counts.get(unit_key, 0) / wall
                result[f"{stage}_{unit_key}"] = counts.get(unit_key, 0)
                result[f"{stage}_wall_s_{workers}w"] = round(wall, 2)
            result[f"{stage}_per_s_1w"] = round(rates[1], 3)
            result[f"{stage}_per_s_2w"] = round(rates[2], 3)
            result[f"{stage}_efficiency_2w"] = round(rates[2] / (2 * rates[1]), 3) if rates[1] else None
        result["worker_peak_rss_mb"] = round(_child_peak_rss_mb(), 1)
        result["cpus"] = os.cpu_count()
        result["load_average_1min"] = round(os.getloadavg()[0], 2)
        result["machine"] = platform.machine()
        print(json.dumps(result))
    finally:
        shutil.rmtree(base, ignore_errors=True)


if __name__ == "__main__":
    main()
