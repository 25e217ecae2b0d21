"""Cost of a resume that checks what it skips.

Writes N HDF5 unit outputs of about M MB each with ``run_stage`` (serial), then resumes the same
stage: every output is opened, schema-checked and re-hashed against the sha256 its manifest line
recorded. The limit, measured in the same run, is reading the same bytes once with sha256 alone;
the ratio says how much the checks cost beyond that one read. Prints one JSON line.

    .venv/bin/python benchmarks/resume.py [--units 40] [--mb 4]
    .venv/bin/python benchmarks/resume.py --smoke     # 2 units of 0.1 MB: not a measurement
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def write_payload(unit, cfg, rng):
    """A unit output of ``payload['mb']`` MB of random float64 (incompressible), kind ``bench``."""
    import h5py

    from datagen.schema import write_root_attrs
    from datagen.units import atomic_output

    n = int(unit.payload["mb"] * 2**20 / 8)
    with atomic_output(unit.output) as tmp, h5py.File(tmp, "w") as f:
        write_root_attrs(f, "bench", "0" * 16)
        f.create_dataset("values", data=rng.random(n))
    return {"values": n}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--units", type=int, default=40)
    ap.add_argument("--mb", type=float, default=4.0)
    ap.add_argument("--smoke", action="store_true", help="a tiny run through every code path (not a measurement)")
    a = ap.parse_args()
    if a.smoke:
        a.units, a.mb = 2, 0.1

    from datagen.config import Config
    from datagen.shards import sha256_file
    from datagen.units import Unit, run_stage

    # the unit function by its module name (a unit function may not live in __main__)
    from benchmarks.resume import write_payload as fn

    base = Path(tempfile.mkdtemp(prefix="resume-"))
    try:
        cfg = Config()
        cfg.executor.name, cfg.progress = "serial", False
        units = [Unit(id=f"u{i:04d}", output=str(base / f"u{i:04d}.h5"), payload={"mb": a.mb}) for i in range(a.units)]
        t = time.perf_counter()
        first = run_stage("bench", cfg, units, fn, base)
        write_s = time.perf_counter() - t
        assert first.ok == a.units
        t = time.perf_counter()
        for u in units:
            sha256_file(u.output)
        hash_s = time.perf_counter() - t
        t = time.perf_counter()
        again = run_stage("bench", cfg, units, fn, base)
        resume_s = time.perf_counter() - t
        assert again.done_before == a.units and again.redone == 0
        total_mb = sum(Path(u.output).stat().st_size for u in units) / 2**20
        print(
            json.dumps(
                {
                    "benchmark": "resume",
                    "smoke": a.smoke,
                    "units": a.units,
                    "mb_total": round(total_mb, 1),
                    "write_s": round(write_s, 3),
                    "resume_s": round(resume_s, 3),
                    "sha256_only_s": round(hash_s, 3),
                    "resume_ms_per_unit": round(1000 * resume_s / a.units, 2),
                    "resume_mb_per_s": round(total_mb / resume_s, 1),
                    "ratio_resume_to_sha256_only": round(resume_s / hash_s, 2) if hash_s > 0 else None,
                    "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
                }
            )
        )
    finally:
        shutil.rmtree(base, ignore_errors=True)


if __name__ == "__main__":
    main()
