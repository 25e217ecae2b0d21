"""What the colliding grasps of an eval hit: the floor, the targeted object, or something else.

    .venv/bin/python scripts/collision_causes.py OUT/eval/NAME [--objects OUT/meshes/SET]

For every single-grasp attempt of ``OUT/eval/NAME/results.json`` that was not collision free
(the hand at the chosen pose and opening against the true scene, ``collision_free`` false),
the pose is checked again, on the settled scene the attempt saw, against the floor plane and
against the targeted object alone (the one the closing line meets on the true meshes). A hit on
neither was against another object or a tray wall. The CFR of a pair method is bounded by what
its detector sees: a hand that hits its own target closes through a surface the 4-view TSDF
misplaced or left unobserved; one that hits a neighbour approached through unobserved space.

Prints one JSON line: per method, the colliding attempts, their causes and their share of all
attempts.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def causes(eval_dir: Path, objects_dir: Path | None = None) -> dict:
    from datagen.catalog import load_catalog
    from datagen.collision import HandCollisionChecker
    from datagen.gripper import Gripper
    from datagen.pairs import below_floor

    res = json.loads((eval_dir / "results.json").read_text())
    objects_dir = objects_dir or eval_dir.parents[1] / "meshes" / res["object_set"]
    records = {r.id: r for r in load_catalog(objects_dir)}
    gripper = Gripper()
    checker = HandCollisionChecker(gripper)
    meshes: dict = {}
    out = {}
    for rnd in res["rounds"]:
        if "single_grasp" not in rnd.get("protocols", []):
            continue
        for method, slot in rnd["single_grasp"].items():
            row = out.setdefault(method, {"attempts": 0, "colliding": 0, "floor": 0, "target": 0, "other": 0, "scenes": {}})
            a = slot.get("attempt")
            if a is None:
                continue
            row["attempts"] += 1
            if a["collision_free"]:
                continue
            row["colliding"] += 1
            T = np.asarray(a["T_world_grasp"], dtype=np.float64)
            w = float(a["width_m"])
            if bool(below_floor(gripper, T[None], np.zeros(1), np.array([w]))[0, 0]):
                cause = "floor"
            else:
                k = int(a["target_object"])
                oid = rnd["objects"][k]
                if oid not in meshes:
                    meshes[oid] = records[oid].load_mesh()
                checker.set_environment([meshes[oid]], [np.asarray(rnd["T_world_object"][k], dtype=np.float64)])
                hit = bool(checker.in_collision(gripper.hand_poses(T)[None], np.array([w]))[0])
                cause = "target" if hit else "other"
            row[cause] += 1
            row["scenes"][rnd["round"]] = cause
    for row in out.values():
        row["colliding_share"] = round(row["colliding"] / row["attempts"], 4) if row["attempts"] else None
    return {"eval": eval_dir.name, "object_set": res["object_set"], "methods": out}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("eval_dir", type=Path)
    ap.add_argument("--objects", type=Path, default=None, help="the object set folder (default OUT/meshes/<set>)")
    a = ap.parse_args(argv)
    if not (a.eval_dir / "results.json").is_file():
        raise SystemExit(f"{a.eval_dir}: no results.json (run stage=eval first)")
    print(json.dumps(causes(a.eval_dir, a.objects)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
