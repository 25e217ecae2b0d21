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
* ``watertight``: every broken real-style mesh of ``tests/mesh_fixtures.py`` (and every file of
  ``--folder DIR``, e.g. the household set of ``scripts/household_meshes.py``) made a solid by
  ``meshes.watertight.make_solid`` at the default ``objects.*``: seconds, method, resolution,
  two-sided Hausdorff and mean surface distance (mm and share of the size), or the skip reason.
  The limit measured in the same run is point-cloud-utils' Manifold conversion alone at its own
  default resolution (20000) on the converted meshes: ``convert_s_over_library_default`` (time)
  and ``hausdorff_over_library_default`` (its Hausdorff distance to the input against ours).
* ``dense`` (``--dense-faces N``, 0 to leave out): an icosphere of at least N faces imported by
  the meshes stage (face cap, then the usual chain): seconds, peak resident memory, faces
  after the cap, against the time to read the same PLY file (``import_s_over_read_s``).

    .venv/bin/python benchmarks/meshes.py [--count 40] [--procedural 2] [--folder DIR]
        [--dense-faces 1000000] [--only watertight]
    .venv/bin/python benchmarks/meshes.py --smoke [--only watertight] [--folder DIR]

``--smoke`` (every code path at a tiny size, not a measurement): 2 primitives, the L-shape alone
through CoACD (ours and the library's defaults), two of the broken fixtures (one converted, one
exact; the library's conversion at resolution 2000 instead of its default), and a 5120-face
icosphere imported under a 2000-face cap.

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
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


SMOKE_BROKEN = ("open_bottle", "sliver_box")  # one converted shell, one exact solid


def _non_convex_meshes(n_procedural: int, primitives=(4, 10)) -> dict:
    from datagen.units import unit_rng
    from meshes import primitives as P
    from meshes import procedural
    from meshes.repair import repair, union

    out = {}
    for i in primitives:  # 4, 10: l_shape, arch in the kind cycle
        uid = f"primitive-{i:04d}-{P.kind_of(i)}"
        out[uid] = union(P.generate(i, unit_rng(0, "meshes", uid)).parts)
    for i in range(n_procedural):
        uid = f"procedural-{i:04d}"
        out[uid] = union(procedural.generate(i, unit_rng(0, "meshes", uid)).parts)
    meshes = {}
    for uid, m in out.items():
        m = repair(m)
        m.apply_translation(-m.center_mass)  # as build_object hands it to CoACD
        meshes[uid] = m
    return meshes


def _watertight(folder_dir: str | None, names=None, library_resolution: float = 20000.0) -> dict:
    """make_solid on the broken fixtures (+ a folder's files), and the library alone as the limit."""
    import numpy as np
    import point_cloud_utils as pcu
    import trimesh

    from datagen.config import ObjectsConfig
    from meshes import folder
    from meshes.repair import MeshError, repair
    from meshes.watertight import make_solid, scale_pieces, surface_distance
    from tests.mesh_fixtures import BROKEN

    ocfg = ObjectsConfig()
    inputs = {f"fixture:{k}": (lambda make=make: [make()]) for k, (make, _) in BROKEN.items() if names is None or k in names}
    if folder_dir:
        for f in folder.find_files(folder_dir):
            inputs[f"file:{Path(f).relative_to(folder_dir).as_posix()}"] = lambda f=f: folder.load(f)
    rows, ours_s, lib_s, ours_h, lib_h = {}, 0.0, 0.0, [], []
    for name, load in inputs.items():
        try:
            pieces = load()
        except folder.BadFile as e:
            rows[name] = {"skipped": str(e)}
            continue
        scale_pieces(pieces)
        t0 = time.perf_counter()
        try:
            mesh, info = make_solid(pieces, ocfg)
        except MeshError as e:
            rows[name] = {"skipped": str(e), "s": round(time.perf_counter() - t0, 3)}
            continue
        dt = time.perf_counter() - t0
        row = {"s": round(dt, 3), "method": info["method"], "faces_in": info["input_faces"]}
        if info["method"] == "convert":
            size = float(np.max(mesh.extents))
            row.update(
                {
                    "resolution": info["resolution"],
                    "hausdorff_mm": round(info["hausdorff_m"] * 1000, 3),
                    "mean_mm": round(info["mean_distance_m"] * 1000, 4),
                    "hausdorff_share": round(info["hausdorff_share"], 4),
                }
            )
            whole = trimesh.util.concatenate([repair(p, fill_holes=False) for p in pieces])
            t0 = time.perf_counter()
            vw, fw = pcu.make_mesh_watertight(
                np.ascontiguousarray(whole.vertices, dtype=np.float64),
                np.ascontiguousarray(whole.faces, dtype=np.int32),
                library_resolution,
                seed=0,
            )
            lt = time.perf_counter() - t0
            raw = trimesh.Trimesh(vw, fw, process=False)
            lh, lm = surface_distance(whole, raw)
            row["library_default"] = {
                "s": round(lt, 3),
                "hausdorff_mm": round(lh * 1000, 3),
                "mean_mm": round(lm * 1000, 4),
                "hausdorff_share": round(lh / size, 4),
            }
            ours_s += dt
            lib_s += lt
            ours_h.append(info["hausdorff_m"])
            lib_h.append(lh)
        rows[name] = row
    skipped = [k for k, r in rows.items() if "skipped" in r]
    return {
        "objects": rows,
        "count": len(rows),
        "skipped": len(skipped),
        "converted": sum(r.get("method") == "convert" for r in rows.values()),
        "convert_s_total": round(ours_s, 3),
        "convert_s_over_library_default": round(ours_s / lib_s, 3) if lib_s else None,
        "hausdorff_over_library_default": round(float(np.mean(np.array(ours_h) / np.array(lib_h))), 3) if lib_h else None,
    }


def _dense(faces: int, max_faces: int | None = None) -> dict:
    """A dense icosphere imported by the meshes stage in this process: time, peak memory, faces."""
    import resource

    import trimesh

    from datagen.config import Config, ObjectsConfig
    from datagen.stages import meshes as stage
    from datagen.catalog import load_catalog

    sub = 0
    while 20 * 4**sub < faces:
        sub += 1
    dense = trimesh.creation.icosphere(subdivisions=sub, radius=0.04)
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "scan"
        src.mkdir()
        dense.export(src / "scan.ply")
        t0 = time.perf_counter()
        trimesh.load(src / "scan.ply", force="mesh", process=False)
        read_s = time.perf_counter() - t0
        rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        cfg = Config()
        cfg.out, cfg.progress = str(Path(tmp) / "out"), False
        cfg.executor.name = "serial"
        cfg.objects = ObjectsConfig(name="dense", kind="folder", path=str(src))
        if max_faces is not None:
            cfg.objects.max_faces = max_faces
        t0 = time.perf_counter()
        summary = stage.run(cfg)
        import_s = time.perf_counter() - t0
        assert summary.ok == 1, summary.lines()
        rec = load_catalog(Path(cfg.out) / "meshes" / "dense")[0]
    return {
        "faces": int(len(dense.faces)),
        "import_s": round(import_s, 2),
        "read_s": round(read_s, 2),
        "import_s_over_read_s": round(import_s / read_s, 2),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "rss_before_mb": round(rss0, 1),
        "decimated_to": rec.watertight.get("decimated_to"),
        "max_faces": cfg.objects.max_faces,
        "visual_faces": rec.num_faces,
        "volume_rel_error": round(abs(rec.volume_m3 - dense.volume) / dense.volume, 6),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--count", type=int, default=40, help="primitives built for the throughput figure")
    ap.add_argument("--procedural", type=int, default=2, help="procedural meshes forced through CoACD")
    ap.add_argument("--folder", default=None, help="also make solids of every file in this folder")
    ap.add_argument("--dense-faces", type=int, default=0, help="import an icosphere of at least this many faces")
    ap.add_argument("--only", choices=["watertight"], default=None, help="only the watertight (and dense) figures")
    ap.add_argument("--smoke", action="store_true", help="a tiny run through every code path (not a measurement)")
    args = ap.parse_args()
    broken, primitives, max_faces, lib_res = None, (4, 10), None, 20000.0
    if args.smoke:
        args.count, args.procedural, args.dense_faces = 2, 0, args.dense_faces or 5000
        broken, primitives, max_faces, lib_res = SMOKE_BROKEN, (4,), 2000, 2000.0
    if args.only == "watertight":
        result = {"benchmark": "meshes.watertight", "smoke": args.smoke, "watertight": _watertight(args.folder, broken, lib_res)}
        if args.dense_faces:
            result["dense"] = _dense(args.dense_faces, max_faces)
        result.update({"cpus": os.cpu_count(), "machine": platform.machine()})
        print(json.dumps(result))
        return

    from datagen.config import Config, ObjectsConfig
    from datagen.stages import meshes as stage
    from meshes.process import coacd_hulls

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
        ours = ocfg
        meshes = _non_convex_meshes(args.procedural, primitives)
        miss, hulls, faces = {}, {}, {}
        cache = Path(tmp) / "cache"  # empty: every first call decomposes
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
        lib = replace(
            ocfg, coacd_threshold=0.05, coacd_mcts_iterations=150, coacd_preprocess_resolution=50, coacd_resolution=2000
        )
        lib_s = {}
        for uid in list(meshes)[:2]:
            t0 = time.perf_counter()
            coacd_hulls(meshes[uid], lib, None)
            lib_s[uid] = time.perf_counter() - t0

    mean_miss = sum(miss.values()) / len(miss)
    mean_hit = sum(hit_s.values()) / len(hit_s)
    result = {
        "benchmark": "meshes",
        "smoke": args.smoke,
        "primitive_objects": args.count,
        "primitive_objects_per_s": round(args.count / prim_s, 2),
        "primitive_s_total": round(prim_s, 2),
        "coacd_settings": {
            "threshold": ours.coacd_threshold,
            "mcts_iterations": ours.coacd_mcts_iterations,
            "max_hulls": ours.coacd_max_hulls,
            "resolution": ours.coacd_resolution,
        },
        "coacd_s_per_object": {k: round(v, 3) for k, v in miss.items()},
        "coacd_s_per_object_mean": round(mean_miss, 3),
        "coacd_hulls": hulls,
        "coacd_input_faces": faces,
        "cache_hit_s_per_object": round(mean_hit, 5),
        "cache_hit_over_miss": round(mean_hit / mean_miss, 6),
        "library_defaults_s": {k: round(v, 3) for k, v in lib_s.items()},
        "speedup_vs_library_defaults": round(sum(lib_s.values()) / sum(miss[k] for k in lib_s), 2),
        "watertight": _watertight(args.folder, broken, lib_res),
        **({"dense": _dense(args.dense_faces, max_faces)} if args.dense_faces else {}),
        "executor": "serial, 1 process",
        "cpus": os.cpu_count(),
        "machine": platform.machine(),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
