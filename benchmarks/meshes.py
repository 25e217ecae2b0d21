"""Throughput of stage=meshes: primitive objects per second, CoACD seconds per non-convex object,
and the cost of a CoACD cache hit.

* ``primitive_objects_per_s``: ``run(cfg)`` of the meshes stage on ``--count`` primitives
  (serial executor, one core), wall time including the files and catalog.json.
* ``coacd_s_per_object``: non-convex meshes (an L-shape and an arch of the primitive set, and
  the first procedural objects) forced through CoACD at the default ``objects.coacd_*``
  settings on an empty cache (every call decomposes); per mesh and the mean.
* ``cache_hit_s_per_object``: the same meshes again with a warm cache.
* The limit measured in the same run is CoACD at the library's own defaults (threshold 0.05,
  150 MCTS iterations) on the L-shape and the arch: ``speedup_vs_library_defaults`` is the
  ratio of its time to ours on those two meshes; ``cache_hit_over_miss`` compares a hit with
  a decomposition.

    .venv/bin/python benchmarks/meshes.py [--count 40] [--procedural 2]

Prints one JSON line.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _non_convex_meshes(n_procedural: int) -> dict:
    from datagen.units import unit_rng
    from meshes import primitives as P
    from meshes import procedural
    from meshes.process import repair, union

    out = {}
    for i in (4, 10):                                   # l_shape, arch in the kind cycle
        uid = f"primitive-{i:04d}-{P.kind_of(i)}"
        out[uid] = union(P.generate(i, unit_rng(0, "meshes", uid)).parts)
    for i in range(n_procedural):
        uid = f"procedural-{i:04d}"
        out[uid] = union(procedural.generate(i, unit_rng(0, "meshes", uid)).parts)
    meshes = {}
    for uid, m in out.items():
        m = repair(m)
        m.apply_translation(-m.center_mass)             # as build_object hands it to CoACD
        meshes[uid] = m
    return meshes


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--count", type=int, default=40, help="primitives built for the throughput figure")
    ap.add_argument("--procedural", type=int, default=2, help="procedural meshes forced through CoACD")
    args = ap.parse_args()

    from datagen.config import Config, ObjectsConfig
    from datagen.stages import meshes as stage
    from meshes.process import CoacdSettings, coacd_hulls

    with tempfile.TemporaryDirectory() as tmp:
        cfg = Config()
        cfg.out, cfg.progress = tmp, False
        cfg.executor.name = "serial"
        cfg.objects = ObjectsConfig(name="bench", kind="primitive", count=args.count)
        t0 = time.perf_counter()
        summary = stage.run(cfg)
        prim_s = time.perf_counter() - t0
        assert summary.ok == args.count, summary.lines()

        ocfg = ObjectsConfig()
        ours = CoacdSettings.from_config(ocfg)
        meshes = _non_convex_meshes(args.procedural)
        miss, hulls, faces = {}, {}, {}
        cache = Path(tmp) / "cache"                          # empty: every first call decomposes
        for uid, m in meshes.items():
            t0 = time.perf_counter()
            hs, hit = coacd_hulls(m, ours, cache)
            miss[uid] = time.perf_counter() - t0
            assert not hit, uid
            hulls[uid], faces[uid] = len(hs), len(m.faces)
        hit_s = {}
        for uid, m in meshes.items():
            t0 = time.perf_counter()
            _, hit = coacd_hulls(m, ours, cache)
            hit_s[uid] = time.perf_counter() - t0
            assert hit, uid
        lib = CoacdSettings(threshold=0.05, max_hulls=ocfg.coacd_max_hulls, mcts_iterations=150)
        lib_s = {}
        for uid in list(meshes)[:2]:
            t0 = time.perf_counter()
            coacd_hulls(meshes[uid], lib, None)
            lib_s[uid] = time.perf_counter() - t0

    mean_miss = sum(miss.values()) / len(miss)
    mean_hit = sum(hit_s.values()) / len(hit_s)
    result = {
        "benchmark": "meshes",
        "primitive_objects": args.count,
        "primitive_objects_per_s": round(args.count / prim_s, 2),
        "primitive_s_total": round(prim_s, 2),
        "coacd_settings": {"threshold": ours.threshold, "mcts_iterations": ours.mcts_iterations,
                           "max_hulls": ours.max_hulls, "resolution": ours.resolution},
        "coacd_s_per_object": {k: round(v, 3) for k, v in miss.items()},
        "coacd_s_per_object_mean": round(mean_miss, 3),
        "coacd_hulls": hulls,
        "coacd_input_faces": faces,
        "cache_hit_s_per_object": round(mean_hit, 5),
        "cache_hit_over_miss": round(mean_hit / mean_miss, 6),
        "library_defaults_s": {k: round(v, 3) for k, v in lib_s.items()},
        "speedup_vs_library_defaults": round(sum(lib_s.values()) / sum(miss[k] for k in lib_s), 2),
        "executor": "serial, 1 process",
        "cpus": os.cpu_count(),
        "machine": platform.machine(),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
