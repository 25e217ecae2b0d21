"""Projected core-hours of a data recipe from the rates a small run of it measured (one JSON line).

    .venv/bin/python -m datagen recipe=paper objects.count=4 scenes.num_scenes=4 out=OUT   # tiny run
    .venv/bin/python scripts/project_cost.py OUT [--set primitive] [--objects 191] [--scenes 8000]
        [--train-json BENCH.json --epochs 20]

Per-unit seconds come from each stage's ``manifest.jsonl`` (units run on one core each):
meshes, analyze and label cost per object, scenes per scene (a shard's seconds / its scenes;
run at least one scene per clutter level, as scenes cycle through ``scenes.object_counts``).
A unit's CPU seconds (``cpu_seconds``: every thread of its worker, the core-seconds it used)
are taken where every counted unit of a stage recorded them, its wall-clock seconds otherwise
(a machine running more work than cores stretches those); ``clock`` says which. ``--since
TIME`` counts only the units finished at or after an ISO time (e.g. those of the current code
in a long run that began under older code); ``--since STAGE=TIME`` (repeatable) does so for one
stage (``meshes``, ``analyze``, ``label``, ``scenes``).
The projection multiplies the mean per object / per scene by the target counts. Training is
projected from the volumes per second of ``benchmarks/train.py --preset paper --volume paper``
(its JSON line in ``--train-json``) times 4 volumes per scene and ``--epochs``. The measured
rates and the machine they came from are part of the output: the projection holds for cores
like those.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from pathlib import Path

STAGES = (
    ("meshes", "meshes", "object"),
    ("analyze", "analysis", "object"),
    ("label", "labels", "object"),
    ("scenes", "scenes", "scene"),
)


def unit_rows(folder: Path, since: str = "") -> list[dict]:
    path = folder / "manifest.jsonl"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no manifest (run the tiny recipe first)")
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [r for r in rows if r.get("status") == "ok" and r.get("seconds") and str(r.get("time", "")) >= since]


def measure(out: Path, set_name: str, since: str | dict = "") -> dict:
    """{stage: {"per": object|scene, "measured": n, "seconds_per": s, "clock": cpu|wall}} from
    the manifests (the units finished at or after ``since``, an ISO time, when given; a dict
    {stage: time} for some stages only)."""
    rates = {}
    for stage, folder, per in STAGES:
        t = since.get(stage, "") if isinstance(since, dict) else since
        rows = unit_rows(out / folder / set_name, t)
        if not rows:
            after = f" finished at or after {t}" if t else ""
            raise ValueError(f"{out / folder / set_name}: no finished units{after} in the manifest")
        clock = "cpu" if all(r.get("cpu_seconds") is not None for r in rows) else "wall"
        seconds = sum(float(r["cpu_seconds" if clock == "cpu" else "seconds"]) for r in rows)
        count = sum(int(r.get("counts", {}).get("scenes", 1)) for r in rows) if per == "scene" else len(rows)
        rates[stage] = {"per": per, "measured": count, "seconds_per": seconds / max(1, count), "clock": clock}
    return rates


def project(rates: dict, objects: int, scenes: int, train: dict | None = None, epochs: int = 0) -> dict:
    out: dict = {}
    for stage, r in rates.items():
        n = objects if r["per"] == "object" else scenes
        out[stage] = round(r["seconds_per"] * n / 3600.0, 2)
    if train and epochs:
        vps = float(train["train_volumes_per_s"])
        cores = int(train.get("torch_threads") or os.cpu_count() or 1)  # the threads it trained with
        out["train"] = round(4 * scenes * epochs / vps / 3600.0 * cores, 2)
    out["total"] = round(sum(out.values()), 2)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--set", default="primitive")
    ap.add_argument("--objects", type=int, default=191)
    ap.add_argument("--scenes", type=int, default=8000)
    ap.add_argument("--train-json", type=Path, default=None)
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument(
        "--since",
        action="append",
        default=[],
        metavar="[STAGE=]TIME",
        help="count only the units finished at or after this ISO time (of one stage with STAGE=; repeatable)",
    )
    a = ap.parse_args(argv)
    since: dict = {}
    for item in a.since:
        stage, sep, when = item.partition("=")
        if not sep:
            since.update({s: item for s, _, _ in STAGES})
        elif stage in {s for s, _, _ in STAGES}:
            since[stage] = when
        else:
            print(f"error: --since {item!r}: the stage must be one of {[s for s, _, _ in STAGES]}", file=sys.stderr)
            return 2
    try:
        rates = measure(a.out, a.set, since)
        train = json.loads(a.train_json.read_text().strip().splitlines()[-1]) if a.train_json else None
    except (OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    cfg = json.loads((a.out / "scenes" / a.set / "config.json").read_text())["config"]
    print(
        json.dumps(
            {
                "recipe": {
                    "objects": a.objects,
                    "scenes": a.scenes,
                    "epochs": a.epochs if train else None,
                    "voxel_size_m": cfg["volume"]["voxel_size_m"],
                    "camera": [cfg["camera"]["width"], cfg["camera"]["height"], cfg["camera"]["frames"]],
                },
                "measured": {k: {**v, "seconds_per": round(v["seconds_per"], 2)} for k, v in rates.items()},
                "core_hours": project(rates, a.objects, a.scenes, train, a.epochs),
                "machine": {"cpus": os.cpu_count(), "processor": platform.processor() or platform.machine()},
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
